// The input gradient of the adaptive RMSNorm (SPEC §1) with the modulation
// fixed (real-time chunking's vector–Jacobian product, SPEC §10):
//
//   y  = x · r · (1 + scale) + shift,   r = (mean(x²) + eps)^(−1/2)
//   dx = (accumulate ? dx : 0) + r · (g − x · r · mean(g ⊙ x · r)),   g = dy ⊙ (1 + scale)
//
// over rows of x [R, W] (the norm's saved input), dy [R, W]; the condition
// m as the forward reads it: x row i takes scale at cond_offset +
// (i / rows_per_cond)·cond_stride + j (cond_stride 0 broadcasts one row).
//
// Bindings: 0 params   1 x   2 dy   3 m   4 dx (read_write), all f32, dense.
//
// One invocation per row, three passes over it (Σx², Σ g·x, the output): no
// workgroup memory, no barriers, no subgroups, no f16 — every adapter runs it,
// and on CPU adapters a row per lane costs less than a reduction tree.
// Rows past one grid dimension fold onto the second.

struct Params {
    rows: u32,
    width: u32,
    eps: f32,
    rows_per_cond: u32,
    cond_stride: u32,
    cond_offset: u32,
    accumulate: u32,
    _pad0: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size(WG)
fn ada_rms_norm_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let row = (wid.y * nwg.x + wid.x) * WG + lid;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    let scale = p.cond_offset + (row / p.rows_per_cond) * p.cond_stride;
    var ss = 0.0;
    for (var j = 0u; j < p.width; j++) {
        let v = x[base + j];
        ss += v * v;
    }
    let r = inverseSqrt(ss / f32(p.width) + p.eps);
    var gx = 0.0;
    for (var j = 0u; j < p.width; j++) {
        gx += dy[base + j] * (1.0 + m[scale + j]) * x[base + j];
    }
    let mean = gx * r / f32(p.width);
    for (var j = 0u; j < p.width; j++) {
        let g = dy[base + j] * (1.0 + m[scale + j]);
        var v = r * (g - x[base + j] * r * mean);
        if (p.accumulate != 0u) {
            v += dx[base + j];
        }
        dx[base + j] = v;
    }
}
