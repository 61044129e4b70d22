// The input gradient of the GEMM y = x · Wᵀ with the weights fixed (real-time
// chunking's vector–Jacobian product, SPEC §10): dX = dY · W.
//
//   dy [M, N] f32 (dense)   w [N, K] f32 or bf16 (rows of w_row_words words)
//   dx [M, K] f32 (dense, written):
//   dx[m, k] = (accumulate ? dx[m, k] : 0) + Σ_{o < n_rows} dy[m, n_first + o] · c[n_first + o] · w[w_first + o, k]
//   with c = scale[scale_off + column] where `scaled` (a gated residual's gate:
//   the branch's gradient dh ⊙ gate folded in), else 1
//
// A weight stored in several parts (rows past one binding) is one dispatch
// per part, the later parts accumulating; a row range of the weight (one
// member of a joined projection) starts at w_first of the part.
//
// Bindings: 0 params   1 dy   2 w (this part)   3 dx (read_write)   4 scale
//
// One invocation per column k and ROWS rows m: the weight row o is read once
// for ROWS rows of dY (the solve's M is the horizon, tens of rows); lanes of
// a workgroup take consecutive columns, so their loads of one weight row are
// contiguous. No subgroups, no f16: every adapter (GL too) runs it.
//
// Versions (the host picks one per weight dtype), a file prepended to this one
// that binds w and defines weight(o, k):
//   gemm_backward_f32.wgsl    w array<f32>
//   gemm_backward_bf16.wgsl   w array<u32>, two bf16 a word, the even k low
//   gemm_backward_int8.wgsl   w array<u32>, int8 values and f32 group scales
//   gemm_backward_int4.wgsl   w array<u32>, int4 values and f32 group scales

struct Params {
    m: u32,
    n: u32,
    k: u32,
    w_row_words: u32,
    n_first: u32,
    n_rows: u32,
    w_first: u32,
    accumulate: u32,
    scaled: u32,
    scale_off: u32,
    // Quantized W: the word of a row where its scales start, values a scale.
    q_scales: u32,
    q_group: u32,
}

override WG: u32 = 64u;
// ROWS (rows of dX per invocation) is generated from the host's constant.

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
@group(0) @binding(4) var<storage, read> scale: array<f32>;

@compute @workgroup_size(WG)
fn gemm_input_grad(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    let m0 = gid.y * ROWS;
    if (col >= p.k || m0 >= p.m) {
        return;
    }
    var acc: array<f32, ROWS>;
    for (var r = 0u; r < ROWS; r++) {
        acc[r] = 0.0;
    }
    for (var o = 0u; o < p.n_rows; o++) {
        var wv = weight(p.w_first + o, col);
        if (p.scaled != 0u) {
            wv *= scale[p.scale_off + p.n_first + o];
        }
        for (var r = 0u; r < ROWS; r++) {
            // Rows past M read the last row (in bounds) and are not written.
            let m = min(m0 + r, p.m - 1u);
            acc[r] += dy[m * p.n + p.n_first + o] * wv;
        }
    }
    for (var r = 0u; r < ROWS; r++) {
        let m = m0 + r;
        if (m < p.m) {
            let i = m * p.k + col;
            var v = acc[r];
            if (p.accumulate != 0u) {
                v += dx[i];
            }
            dx[i] = v;
        }
    }
}
