// Backward passes of the action expert's elementwise steps, the weights and
// the modulation fixed (real-time chunking's vector–Jacobian product, SPEC §10).
//
//   geglu_backward   a = gelu_tanh(gate) · up, from the GEMM's pre-activation
//                    pre [R, 2F] with (gate, up) of unit j at columns (2j, 2j + 1)
//                    (the interleaved GeGLU weight's order), da [R, F]:
//                    dpre[2j] = da · up · gelu_tanh′(gate),  dpre[2j + 1] = da · gelu_tanh(gate)
//   gate_rows        the gated residual h + gate ⊙ f: df = dh ⊙ gate, dh [R, W],
//                    row i's gate at m[cond_offset + (i / rows_per_cond)·cond_stride + j]
//
// Bindings: 0 params   1 input (pre | dh)   2 da (geglu) or m (gate_rows)
//           3 out (dpre | df, written). All f32, dense.
//
// One invocation per output unit (a GeGLU unit j, or one value); no
// subgroups, no f16. More than one grid dimension of workgroups folds onto
// the second.

struct Params {
    n: u32,
    width: u32,
    rows_per_cond: u32,
    cond_stride: u32,
    cond_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> aux: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid;
}

// tanh through exp, clamped so large |u| cannot overflow (as gemm.wgsl's gelu_tanh).
fn tanh_clamped(u: f32) -> f32 {
    let e = exp(-2.0 * abs(clamp(u, -15.0, 15.0)));
    return sign(u) * (1.0 - e) / (1.0 + e);
}

@compute @workgroup_size(WG)
fn geglu_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // n: GeGLU units R·F.
    let i = index(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let c = 0.7978845608028654; // sqrt(2/pi)
    let g = src[2u * i];
    let up = src[2u * i + 1u];
    let u = c * (g + 0.044715 * g * g * g);
    let t = tanh_clamped(u);
    let gelu = 0.5 * g * (1.0 + t);
    let dgelu = 0.5 * (1.0 + t) + 0.5 * g * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * g * g);
    let d = aux[i];
    out[2u * i] = d * up * dgelu;
    out[2u * i + 1u] = d * gelu;
}

@compute @workgroup_size(WG)
fn gate_rows(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // n: values R·W.
    let i = index(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let row = i / p.width;
    let j = i % p.width;
    out[i] = src[i] * aux[p.cond_offset + (row / p.rows_per_cond) * p.cond_stride + j];
}
