// The input gradient of the GEMM y = x · Wᵀ with the weights fixed (real-time
// chunking's vector–Jacobian product, SPEC §10): dX = dY · W.
//
//   dy [M, N] f32 (dense)   w [N, K] f32, bf16, int8 or int4 (rows of w_row_words words)
//   dx [M, K] f32 (dense, written):
//   dx[m, k] = (accumulate ? dx[m, k] : 0) + Σ_{o < n_rows} dy[m, n_first + o] · c[n_first + o] · w[w_first + o, k]
//   with c = scale[scale_off + column] where `scaled` (a gated residual's gate:
//   the branch's gradient dh ⊙ gate folded in), else 1; then the members that
//   follow in w's rows (a joined projection's K and V after its Q):
//   + Σ_{o < n2} dy2[m, o] · w[w_first + n_rows + o, k]
//   + Σ_{o < n3} dy3[m, o] · w[w_first + n_rows + n2 + o, k]
//   (dy2 [M, n2], dy3 [M, n3] dense; n2 = n3 = 0 but for those).
// out_mode 0 writes dx. Modes 1 and 2 do not write the sum d = dx[m, k]:
// 1 (GeGLU) takes d as the gradient of a
// GeGLU unit whose pre-activation pre [M, 2K] holds (gate, up) at (2k, 2k + 1),
// and dx [M, 2K] gets that pre-activation's gradient, as
// elementwise_backward.wgsl's geglu_backward:
//   dx[m, 2k] = d · up · gelu_tanh′(gate),  dx[m, 2k + 1] = d · gelu_tanh(gate)
// 2 (the guided solve's Euler step after action_in_proj's gradient, as
// rtc_update.wgsl) updates x in dx's place from v (binding 5) and r (6):
//   x[m, k] = (x[m, k] − dt·v[m, k]) + dt·wg·(r[m, k] − t·d)
//
// A weight stored in several parts (rows past one binding) is one dispatch
// per part, the later parts accumulating; a row range of the weight (one
// member of a joined projection) starts at w_first of the part.
//
// Bindings: 0 params   1 dy   2 w (this part)   3 dx (read_write)   4 scale
//           5 dy2   6 dy3   7 pre
//
// One invocation per 4 columns k0…k0+3 and ROWS rows m (the host splits M
// evenly into blocks of at most MAX_ROWS): per weight row o it takes the 4
// weights once and the ROWS values of dY, and does 4·ROWS multiply-adds.
// Lanes of a workgroup take consecutive columns, so their loads of one
// weight row are contiguous. The row block comes from the workgroup id, so
// every dY address is uniform in the workgroup. CPU adapters load per lane
// all the same, so loads, not arithmetic, set the speed there: one column a
// lane did 16 multiply-adds per 17 loads, this does 64 per 20.
//
// This file is the part every version shares (the parameters, bindings and
// the store); a dtype file before it binds w and defines weight4(o, k0),
// w[o, k0…k0+3] (k0 a multiple of 4; columns past K read an in-bounds value,
// never stored):
//   gemm_backward_f32.wgsl    w array<f32>
//   gemm_backward_bf16.wgsl   w array<u32>, two bf16 a word, the even k low
//   gemm_backward_int8.wgsl   w array<u32>, int8 values and f32 group scales
//   gemm_backward_int4.wgsl   w array<u32>, int4 values and f32 group scales
// and an entry file after it:
//   gemm_backward_main.wgsl   portable: every lane loads every dY value
//                             (no subgroups, no f16: every adapter, GL too)
//   gemm_backward_sg.wgsl     8-lane subgroups (lavapipe): lane i loads dY of
//                             weight row o0 + i, the others get it by broadcast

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
    n2: u32,
    n3: u32,
    out_mode: u32,
    t: f32,
    dt: f32,
    wg: f32,
    // Quantized W: the word of a row where its scales start, values a scale.
    q_scales: u32,
    q_group: u32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;
// Rows of dX per invocation, at most MAX_ROWS (generated from the host's constant).
override ROWS: u32 = 16u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
@group(0) @binding(4) var<storage, read> scale: array<f32>;
@group(0) @binding(5) var<storage, read> dy2: array<f32>;
@group(0) @binding(6) var<storage, read> dy3: array<f32>;
@group(0) @binding(7) var<storage, read> pre: array<f32>;

// tanh through exp, clamped so large |u| cannot overflow (as gemm.wgsl's gelu_tanh).
fn tanh_clamped(u: f32) -> f32 {
    let e = exp(-2.0 * abs(clamp(u, -15.0, 15.0)));
    return sign(u) * (1.0 - e) / (1.0 + e);
}

// The GeGLU unit (m, col)'s pre-activation gradient from its output's d.
fn geglu_out(m: u32, col: u32, d: f32) {
    let c = 0.7978845608028654; // sqrt(2/pi)
    let i = m * 2u * p.k + 2u * col;
    let g = pre[i];
    let up = pre[i + 1u];
    let u = c * (g + 0.044715 * g * g * g);
    let t = tanh_clamped(u);
    let gelu = 0.5 * g * (1.0 + t);
    let dgelu = 0.5 * (1.0 + t) + 0.5 * g * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * g * g);
    dx[i] = d * up * dgelu;
    dx[i + 1u] = d * gelu;
}

// Row r of the block from m0's start in a dense [M, stride] gradient, clamped
// to the last row (rows past M read it, in bounds, and are not written).
fn row_at(m0: u32, r: u32, stride: u32) -> u32 { return min(m0 + r, p.m - 1u) * stride; }

// The value for dX[m, col] from its sum d, by out_mode.
fn put(m: u32, col: u32, d: f32) {
    if (p.out_mode == 1u) {
        geglu_out(m, col, d);
    } else if (p.out_mode == 2u) {
        let i = m * p.k + col;
        let plain = dx[i] - p.dt * dy2[i];
        dx[i] = plain + p.dt * p.wg * (dy3[i] - p.t * d);
    } else {
        let i = m * p.k + col;
        var v = d;
        if (p.accumulate != 0u) {
            v += dx[i];
        }
        dx[i] = v;
    }
}
