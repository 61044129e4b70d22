// GEMM with fused epilogues:  Y = epilogue(X · Wᵀ + bias)
//
//   X  [M, K]  f32, rows of `x_stride` words                (binding 1,
//              and binding 6 as vec4s when X_VEC4)
//   W  [N, K]  f32, bf16 (two per u32), int8 or int4 with f32
//              group scales (W_QUANT, below), one part of the
//              weight's rows [n0, n0 + n_part), rows padded
//              to 16 bytes and read as vec4<u32>             (binding 2)
//   bias [N]   f32 (read when has_bias())                    (binding 3)
//   gate       f32, gate[g_offset + m·g_stride + n] (epilogue 4) (binding 4)
//   Y  [M, N]  f32, row m at y_off + m·y_stride, read-write  (binding 5)
//   valid [M]  u32 slot validity (epilogue 6)                (binding 7)
//   slot_table u32 (read when SLOTTED, see slot.wgsl)       (binding 8)
//   y2         f32, the K/V destination of a split output   (binding 9;
//              Y itself when not SPLIT)
// y_off and the KV residual's offsets are SlotRefs (slot.wgsl): fixed, or a
// ring slot read from slot_table per call. Accumulation is f32 in every version.
//
// Epilogues (the override EPILOGUE: the code, or EPI_UNIFORM to read it
// from the uniform p.epilogue, | EPI_BIAS with a bias; the codes are the
// host's, generated as EPI_* constants ahead of this file), with
// a = X·Wᵀ + bias. The subgroup versions read the uniform: one pipeline
// serves every epilogue but the two that change what a lane stores, GeGLU
// and the KV residual (overrides GEGLU and KV_RESIDUAL), and lavapipe,
// which compiles each pipeline at its first dispatch, builds fewer (the
// branch is taken once per output, outside the K loop). The others take
// the code as a constant: their many inlined stores (64 a lane in gemm_rb)
// made llvmpipe's compile slower with the branch than the pipelines saved.
//   0  y = a
//   1  y = gelu_tanh(a)
//   2  y = silu(a)
//   3  y = y + a                 (residual add, in place)
//   4  y = y + g·a               (gated residual, in place; g from `gate`)
//   5  y[m, j] = gelu_tanh(a[m, 2j]) · a[m, 2j+1]   (GeGLU; W rows interleave
//      gate and up projections, so one lane holds both halves of an output)
//   6  gated KV residual (SPEC §6 step 4), a = [ΔK | ΔV] with N = 2·kv:
//        y[kd_off + m·kv + n] = K[m][n] + tanh(gk)·a[m][n]       (n < kv)
//        y[vd_off + m·kv + n] = V[m][n] + tanh(gv)·a[m][kv + n]
//      with the anchor K, V read from `gate` at ak_off, av_off, and the
//      residual zero where valid[m] == 0 (binding 7).
//   7  y = a, except row 0:  y[0][n] = gate[g_offset + n]   (a copy, the
//      product dropped: the expert's state token over the suffix's row 0)
//
// SPLIT (any version): a joined Q|K|V projection, N = split_q + 2·kv. Columns
// n < split_q are stored through Y as above; the others go to y2:
//   y2[kd_off + m·kv + j]      = a[m][split_q + j]        (j < kv, K)
//   y2[vd_off + m·kv + j]      = a[m][split_q + kv + j]   (V)
// (epilogue 0 only; the host checks). Only the address changes, not the value.
//
// NORM (any version): an RMSNorm of X's rows fused on the way in (the norm
// whose output only this GEMM reads), with its gain from `aux` (binding 7):
//   a[m][n] = r_m · Σ_k X[m][k]·(1 + gain[gain_off + k])·W[n][k] + bias[b_off + n]
//   r_m     = 1 / sqrt(Σ_k X[m][k]² / K + eps)
// Σ X² is summed in the same loop that feeds the products, from the X values
// each lane loads anyway. The adaptive norm's shift reaches the output
// through W, so the host passes `shift·Wᵀ (+ bias)` as the bias, one row per
// Euler step at b_off. (Not with epilogue 6, which binds `aux` as validity.)
//
// kv_residual.wgsl (joined after this file in every GEMM module) holds the
// epilogue 6 store; slot.wgsl (joined last) resolves SlotRef offsets.
//
// Versions (the host picks one per adapter when it builds the pipelines):
//   gemm_sg4,   (gemm_sg.wgsl, appended to this file) CPU adapters with
//   gemm_sg8    8-lane subgroups (lavapipe). A subgroup owns 32 rows × 32
//               (or 64) columns; for each group of 8 rows every lane loads
//               one X row as vec4 and the subgroup shares the 8 by broadcast,
//               so a lane gets 8 rows' values for one load; 32 × 4 (or 32 × 8)
//               accumulators per lane. The host takes gemm_sg8 for wide
//               weight parts.
//   gemm_rb,    CPU adapters without subgroups (llvmpipe on GL). Each lane owns
//   gemm_rb16   8 rows × 8 columns (gemm_rb16: 16 × 16, for wide f32 weight
//               parts), every operand loaded as vec4, no workgroup memory
//               (which is plain memory there and only costs).
//   gemm_tiled  hardware GPUs: 64×64 output tiles staged through workgroup
//               memory in K slices of 16, 4×4 outputs per invocation.

struct Params {
    m: u32,
    n: u32,          // all rows of W (2N' for GeGLU)
    k: u32,
    x_stride: u32,   // words per X row
    w_stride4: u32,  // vec4<u32> per W row
    n0: u32,         // first W row of this part
    n_part: u32,     // W rows in this part
    y_stride: u32,   // words per Y row
    g_stride: u32,
    g_offset: u32,
    // epilogue 6 (gated KV residual): the split of N, raw gates.
    kv: u32,
    gk: f32,
    gv: f32,
    split_q: u32,    // SPLIT: the Q columns (stored through Y); the rest are K then V
    qs: u32,         // W_QUANT: the vec4<u32> loads of a row's values (its scales follow)
    gl: u32,         // W_QUANT: loads per group of a scale
    y_off: SlotRef,  // first Y word of row 0 (write into a slice of a larger tensor)
    // epilogue 6: the anchor's K and V in `gate`, the refined K and V in Y.
    ak_off: SlotRef,
    av_off: SlotRef,
    kd_off: SlotRef,
    vd_off: SlotRef,
    b_off: u32,      // first bias word (a row of a per-step table)
    // NORM: the gain's first word in `aux`, and the norm's eps.
    gain_off: u32,
    eps: f32,
    epilogue: u32,   // the EPI_* code, | EPI_BIAS when a bias is added
}

override W_BF16: bool = false;
// Quantized W (W_Q_INT8 / W_Q_INT4; 0: f32 or bf16), see the QUANT section.
override W_QUANT: u32 = 0u;
override EPILOGUE: u32 = 0u;
override HAS_BIAS: bool = false;
// Epilogue 5 (GeGLU: a lane's outputs come in gate/up pairs) and 6 (the
// gated KV residual), set with either kind of EPILOGUE.
override GEGLU: bool = false;
override KV_RESIDUAL: bool = false;

fn epilogue() -> u32 {
    if (EPILOGUE == EPI_UNIFORM) { return p.epilogue & EPI_CODE; }
    return EPILOGUE;
}

fn has_bias() -> bool {
    if (EPILOGUE == EPI_UNIFORM) { return (p.epilogue & EPI_BIAS) != 0u; }
    return HAS_BIAS;
}
override NORM: bool = false;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gate: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
// The same buffer as `x`, read four at a time when X_VEC4 (rows of a multiple
// of 4 words): one vector load instead of four scalar ones.
@group(0) @binding(6) var<storage, read> x4: array<vec4<f32>>;
override X_VEC4: bool = false;
// Slot validity (epilogue 6), or the norm's gain as f32 bits (NORM).
@group(0) @binding(7) var<storage, read> valid: array<u32>;
@group(0) @binding(8) var<storage, read> slot_table: array<u32>;
// Binding 9 (y2, the K/V destination) and `store_split` are in
// gemm_split.wgsl, built into the SPLIT modules only: without it the GEMM
// binds 8 storage buffers, WebGPU's default limit (gemm_nosplit.wgsl stubs it).
override SPLIT: bool = false;

// The SlotRef offsets, resolved once per invocation when SLOTTED (so the
// stores do not read the table each): Y's, then the KV residual's ak, av, kd, vd.
var<private> y_base: u32;
var<private> kv_base: vec4<u32>;

fn resolve_offsets() {
    if (SLOTTED) {
        y_base = slot_at(p.y_off);
        kv_base = vec4<u32>(slot_at(p.ak_off), slot_at(p.av_off), slot_at(p.kd_off), slot_at(p.vd_off));
    }
}

// First Y word of row 0.
fn y0() -> u32 {
    if (SLOTTED) { return y_base; }
    return p.y_off.base;
}

fn gelu_tanh(v: f32) -> f32 {
    let c = 0.7978845608028654; // sqrt(2/pi)
    let u = c * (v + 0.044715 * v * v * v);
    // tanh through exp, clamped so large |u| cannot overflow.
    let e = exp(-2.0 * abs(clamp(u, -15.0, 15.0)));
    let t = sign(u) * (1.0 - e) / (1.0 + e);
    return 0.5 * v * (1.0 + t);
}

fn silu(v: f32) -> f32 {
    return v / (1.0 + exp(-v));
}

// K values one vec4<u32> of W holds.
fn k_per_load() -> u32 {
    if (W_QUANT == W_Q_INT8) { return 16u; }
    if (W_QUANT == W_Q_INT4) { return 32u; }
    return select(4u, 8u, W_BF16);
}

// ---------------------------------------------------------------- QUANT
// Quantized W (SPEC §11): w[n][k] = q[n][k] · scale[n][k / G]. A row is
// p.qs vec4<u32> loads of values — 16 int8 (two's complement, k in order
// from each word's low byte) or 32 int4 (nibble − 8, from the low nibble)
// — then its ⌈K/G⌉ scales as f32 words; G is a multiple of the values a
// load holds (p.gl loads a group), so a load takes one scale. Every
// version dequantizes as it loads its W operand: one load, one scale,
// k_per_load()/4 vec4<f32> chunks of q · scale, each fed to the same
// products as an f32 vec4 of W (so the sums are those of an f32 W holding
// q · scale, term for term).

// vec4<f32> chunks one quantized load gives.
fn q_chunks() -> u32 {
    return k_per_load() / 4u;
}

// The scale of load s of the row whose first vec4 is row4.
fn q_scale(row4: u32, s: u32) -> f32 {
    let i = p.qs * 4u + s / p.gl;
    return bitcast<f32>(w[row4 + i / 4u][i % 4u]);
}

// Chunk c (four values) of the quantized load v, times its scale.
fn q_chunk(v: vec4<u32>, c: u32, scale: f32) -> vec4<f32> {
    if (W_QUANT == W_Q_INT8) {
        let b = bitcast<vec4<i32>>(vec4<u32>(v[c]) << vec4<u32>(24u, 16u, 8u, 0u)) >> vec4<u32>(24u);
        return vec4<f32>(b) * scale;
    }
    let u = v[c / 2u] >> (16u * (c % 2u));
    let n = (vec4<u32>(u) >> vec4<u32>(0u, 4u, 8u, 12u)) & vec4<u32>(15u);
    return (vec4<f32>(n) - vec4<f32>(8.0)) * scale;
}

fn bf16_lo(u: u32) -> f32 { return bitcast<f32>(u << 16u); }
fn bf16_hi(u: u32) -> f32 { return bitcast<f32>(u & 0xffff0000u); }

// Four X values of row `row` from column `k`; zero past K (W rows are zero-padded).
fn load_x4(row: u32, k: u32) -> vec4<f32> {
    let base = row * p.x_stride + k;
    if (X_VEC4) {
        // Rows are whole vec4s and W is zero past K, so the tail needs no mask
        // when X's own padding is zero; mask anyway: X may be a view of a wider row.
        let v = x4[base / 4u];
        if (k + 4u <= p.k) { return v; }
        return select(vec4<f32>(0.0), v, vec4<u32>(k) + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(p.k));
    }
    if (k + 4u <= p.k) {
        return vec4<f32>(x[base], x[base + 1u], x[base + 2u], x[base + 3u]);
    }
    var v = vec4<f32>(0.0);
    for (var i = 0u; i < 4u; i++) {
        if (k + i < p.k) { v[i] = x[base + i]; }
    }
    return v;
}

// NORM: the gain `1 + g` for columns k..k+3 (1 without NORM, which folds
// away); `masked` for the last, partial step, whose X is zero past K.
fn gain4(k: u32, masked: bool) -> vec4<f32> {
    if (!NORM) { return vec4<f32>(1.0); }
    let i = vec4<u32>(k) + vec4<u32>(0u, 1u, 2u, 3u);
    let j = min(i, vec4<u32>(p.k - 1u)) + vec4<u32>(p.gain_off);
    let g = vec4<f32>(bitcast<f32>(valid[j.x]), bitcast<f32>(valid[j.y]),
                      bitcast<f32>(valid[j.z]), bitcast<f32>(valid[j.w]));
    if (masked) { return select(vec4<f32>(1.0), vec4<f32>(1.0) + g, i < vec4<u32>(p.k)); }
    return vec4<f32>(1.0) + g;
}

// Σ v² of four X values (what NORM sums per row).
fn sq(v: vec4<f32>) -> f32 {
    return dot(v, v);
}

// NORM: r_m from a row's Σ X²; 1 without NORM.
fn row_scale(ss: f32) -> f32 {
    if (!NORM) { return 1.0; }
    return inverseSqrt(ss / f32(p.k) + p.eps);
}

// Partial dot product of one W load (4 or 8 K values) with the matching X values.
fn dot_w(wv: vec4<u32>, xa: vec4<f32>, xb: vec4<f32>) -> f32 {
    if (W_BF16) {
        let lo = vec4<f32>(bf16_lo(wv.x), bf16_hi(wv.x), bf16_lo(wv.y), bf16_hi(wv.y));
        let hi = vec4<f32>(bf16_lo(wv.z), bf16_hi(wv.z), bf16_lo(wv.w), bf16_hi(wv.w));
        return dot(lo, xa) + dot(hi, xb);
    }
    return dot(bitcast<vec4<f32>>(wv), xa);
}

// Writes one output (or, for GeGLU, one pair) of row m, global W row n (even for GeGLU).
fn store(m: u32, n: u32, a0: f32, a1: f32) {
    if (m >= p.m) { return; }
    let op = epilogue();
    if (op == EPI_FIRST_ROW && m == 0u) {
        y[y0() + n] = gate[p.g_offset + n];
        return;
    }
    var v0 = a0;
    var v1 = a1;
    if (has_bias()) {
        v0 += bias[p.b_off + n];
        if (GEGLU) { v1 += bias[p.b_off + n + 1u]; }
    }
    if (SPLIT && n >= p.split_q) {
        store_split(m, n, v0);   // gemm_split.wgsl
        return;
    }
    if (GEGLU) {
        y[y0() + m * p.y_stride + n / 2u] = gelu_tanh(v0) * v1;
        return;
    }
    if (KV_RESIDUAL) {
        store_kv_residual(m, n, v0);   // kv_residual.wgsl
        return;
    }
    let i = y0() + m * p.y_stride + n;
    switch op {
        case EPI_GELU_TANH: { y[i] = gelu_tanh(v0); }
        case EPI_SILU: { y[i] = silu(v0); }
        case EPI_RESIDUAL: { y[i] = y[i] + v0; }
        case EPI_GATED_RESIDUAL: { y[i] = y[i] + gate[p.g_offset + m * p.g_stride + n] * v0; }
        default: { y[i] = v0; }
    }
}

// X values for columns k..k+3 of a row; `masked` for the last, partial step.
fn x_vec(row: u32, k: u32, masked: bool) -> vec4<f32> {
    if (masked || !X_VEC4) { return load_x4(row, k); }
    return x4[(row * p.x_stride + k) / 4u];
}

fn bf16x4_lo(v: vec4<u32>) -> vec4<f32> {
    return vec4(bf16_lo(v.x), bf16_hi(v.x), bf16_lo(v.y), bf16_hi(v.y));
}
fn bf16x4_hi(v: vec4<u32>) -> vec4<f32> {
    return vec4(bf16_lo(v.z), bf16_hi(v.z), bf16_lo(v.w), bf16_hi(v.w));
}

// ---------------------------------------------------------------- gemm_rb
// Each lane: 8 rows × 8 columns, written out by hand so every accumulator is
// a register (a loop over an array would leave them in memory on llvmpipe).
// Lanes along N and M (set by the host from its RegisterBlocked tile).
override RB_WG_X: u32 = 8u;
override RB_WG_Y: u32 = 8u;

struct W8 { c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32>,
            c4: vec4<f32>, c5: vec4<f32>, c6: vec4<f32>, c7: vec4<f32> }
struct Row8 { lo: vec4<f32>, hi: vec4<f32> }
// `ss`: the eight rows' Σ X² (NORM).
struct Acc88 { r0: Row8, r1: Row8, r2: Row8, r3: Row8, r4: Row8, r5: Row8, r6: Row8, r7: Row8, ss: Row8 }

fn fma_row(a: Row8, x: vec4<f32>, w: W8) -> Row8 {
    return Row8(a.lo + vec4(dot(x, w.c0), dot(x, w.c1), dot(x, w.c2), dot(x, w.c3)),
                a.hi + vec4(dot(x, w.c4), dot(x, w.c5), dot(x, w.c6), dot(x, w.c7)));
}

// Eight rows' X vec4s at k (times the norm's gain), and their Σ X².
struct X8 { r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, r3: vec4<f32>,
            r4: vec4<f32>, r5: vec4<f32>, r6: vec4<f32>, r7: vec4<f32>, ss: Row8 }

fn x8_at(m0: u32, k: u32, masked: bool) -> X8 {
    let last = p.m - 1u;
    let g = gain4(k, masked);
    let x0 = x_vec(min(m0, last), k, masked);
    let x1 = x_vec(min(m0 + 1u, last), k, masked);
    let x2 = x_vec(min(m0 + 2u, last), k, masked);
    let x3 = x_vec(min(m0 + 3u, last), k, masked);
    let x4v = x_vec(min(m0 + 4u, last), k, masked);
    let x5 = x_vec(min(m0 + 5u, last), k, masked);
    let x6 = x_vec(min(m0 + 6u, last), k, masked);
    let x7 = x_vec(min(m0 + 7u, last), k, masked);
    var ss = Row8(vec4(0.0), vec4(0.0));
    if (NORM) {
        ss = Row8(vec4(sq(x0), sq(x1), sq(x2), sq(x3)), vec4(sq(x4v), sq(x5), sq(x6), sq(x7)));
    }
    return X8(x0 * g, x1 * g, x2 * g, x3 * g, x4v * g, x5 * g, x6 * g, x7 * g, ss);
}

fn fma_x8(a: Acc88, x: X8, w: W8) -> Acc88 {
    return Acc88(fma_row(a.r0, x.r0, w), fma_row(a.r1, x.r1, w), fma_row(a.r2, x.r2, w),
                 fma_row(a.r3, x.r3, w), fma_row(a.r4, x.r4, w), fma_row(a.r5, x.r5, w),
                 fma_row(a.r6, x.r6, w), fma_row(a.r7, x.r7, w), a.ss);
}

// The rows' Σ X² of this step added (NORM).
fn with_ss(a: Acc88, x: X8) -> Acc88 {
    var r = a;
    if (NORM) { r.ss = Row8(a.ss.lo + x.ss.lo, a.ss.hi + x.ss.hi); }
    return r;
}

// W rows wrow0…wrow0+7's vec4 at s (clamped to the part), raw, and as
// f32 (for bf16: the first and second four values of each).
fn w8_at(wrow0: u32, s: u32) -> array<vec4<u32>, 8> {
    let last = p.n_part - 1u;
    let st = p.w_stride4;
    return array<vec4<u32>, 8>(
        w[min(wrow0, last) * st + s], w[min(wrow0 + 1u, last) * st + s],
        w[min(wrow0 + 2u, last) * st + s], w[min(wrow0 + 3u, last) * st + s],
        w[min(wrow0 + 4u, last) * st + s], w[min(wrow0 + 5u, last) * st + s],
        w[min(wrow0 + 6u, last) * st + s], w[min(wrow0 + 7u, last) * st + s]);
}

fn w8_lo(v: array<vec4<u32>, 8>) -> W8 {
    if (W_BF16) {
        return W8(bf16x4_lo(v[0]), bf16x4_lo(v[1]), bf16x4_lo(v[2]), bf16x4_lo(v[3]),
                  bf16x4_lo(v[4]), bf16x4_lo(v[5]), bf16x4_lo(v[6]), bf16x4_lo(v[7]));
    }
    return W8(bitcast<vec4<f32>>(v[0]), bitcast<vec4<f32>>(v[1]), bitcast<vec4<f32>>(v[2]),
              bitcast<vec4<f32>>(v[3]), bitcast<vec4<f32>>(v[4]), bitcast<vec4<f32>>(v[5]),
              bitcast<vec4<f32>>(v[6]), bitcast<vec4<f32>>(v[7]));
}

fn w8_hi(v: array<vec4<u32>, 8>) -> W8 {
    return W8(bf16x4_hi(v[0]), bf16x4_hi(v[1]), bf16x4_hi(v[2]), bf16x4_hi(v[3]),
              bf16x4_hi(v[4]), bf16x4_hi(v[5]), bf16x4_hi(v[6]), bf16x4_hi(v[7]));
}

// Eight rows from m0 against w at k, their Σ X² added (NORM).
fn fma_rows(a: Acc88, m0: u32, k: u32, masked: bool, w: W8) -> Acc88 {
    let x = x8_at(m0, k, masked);
    return with_ss(fma_x8(a, x, w), x);
}

// A row's outputs times its r_m (NORM).
fn scaled8(r: Row8, ss: f32) -> Row8 {
    let s = row_scale(ss);
    return Row8(r.lo * s, r.hi * s);
}

// W_QUANT: the scales of rows wrow0…wrow0+7 (clamped as w8_at) for load s.
fn w8_scales(wrow0: u32, s: u32) -> array<f32, 8> {
    let last = p.n_part - 1u;
    let st = p.w_stride4;
    return array<f32, 8>(
        q_scale(min(wrow0, last) * st, s), q_scale(min(wrow0 + 1u, last) * st, s),
        q_scale(min(wrow0 + 2u, last) * st, s), q_scale(min(wrow0 + 3u, last) * st, s),
        q_scale(min(wrow0 + 4u, last) * st, s), q_scale(min(wrow0 + 5u, last) * st, s),
        q_scale(min(wrow0 + 6u, last) * st, s), q_scale(min(wrow0 + 7u, last) * st, s));
}

// W_QUANT: chunk c of eight rows' loads, dequantized.
fn w8_q(v: array<vec4<u32>, 8>, c: u32, sc: array<f32, 8>) -> W8 {
    return W8(q_chunk(v[0], c, sc[0]), q_chunk(v[1], c, sc[1]), q_chunk(v[2], c, sc[2]),
              q_chunk(v[3], c, sc[3]), q_chunk(v[4], c, sc[4]), q_chunk(v[5], c, sc[5]),
              q_chunk(v[6], c, sc[6]), q_chunk(v[7], c, sc[7]));
}

fn step_rb(a: Acc88, m0: u32, wrow0: u32, s: u32, k: u32, masked: bool) -> Acc88 {
    let v = w8_at(wrow0, s);
    if (W_QUANT != 0u) {
        let sc = w8_scales(wrow0, s);
        var r = a;
        for (var c = 0u; c < q_chunks(); c++) {
            r = fma_rows(r, m0, k + 4u * c, masked, w8_q(v, c, sc));
        }
        return r;
    }
    if (W_BF16) {
        return fma_rows(fma_rows(a, m0, k, masked, w8_lo(v)), m0, k + 4u, masked, w8_hi(v));
    }
    return fma_rows(a, m0, k, masked, w8_lo(v));
}

fn store_row8(m: u32, col0: u32, r: Row8) {
    if (GEGLU) {
        if (col0 < p.n_part) { store(m, p.n0 + col0, r.lo.x, r.lo.y); }
        if (col0 + 2u < p.n_part) { store(m, p.n0 + col0 + 2u, r.lo.z, r.lo.w); }
        if (col0 + 4u < p.n_part) { store(m, p.n0 + col0 + 4u, r.hi.x, r.hi.y); }
        if (col0 + 6u < p.n_part) { store(m, p.n0 + col0 + 6u, r.hi.z, r.hi.w); }
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if (col0 + j < p.n_part) { store(m, p.n0 + col0 + j, r.lo[j], 0.0); }
        if (col0 + 4u + j < p.n_part) { store(m, p.n0 + col0 + 4u + j, r.hi[j], 0.0); }
    }
}

// The 8 rows of a block from m0, columns from col0; `ss` the rows' Σ X².
fn store_block8(m0: u32, col0: u32, a: Acc88, ss: Row8) {
    let t = array<Row8, 8>(a.r0, a.r1, a.r2, a.r3, a.r4, a.r5, a.r6, a.r7);
    let sv = array<f32, 8>(ss.lo.x, ss.lo.y, ss.lo.z, ss.lo.w, ss.hi.x, ss.hi.y, ss.hi.z, ss.hi.w);
    for (var r = 0u; r < 8u; r++) {
        if (m0 + r < p.m) { store_row8(m0 + r, col0, scaled8(t[r], sv[r])); }
    }
}

@compute @workgroup_size(RB_WG_X, RB_WG_Y)
fn gemm_rb(
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let m0 = (wg.y * RB_WG_Y + li.y) * 8u;
    let col0 = (wg.x * RB_WG_X + li.x) * 8u;
    if (m0 >= p.m || col0 >= p.n_part) { return; }
    resolve_offsets();
    let z = Row8(vec4(0.0), vec4(0.0));
    var acc = Acc88(z, z, z, z, z, z, z, z, z);
    let kl = k_per_load();
    let full = p.k / kl;
    let steps = (p.k + kl - 1u) / kl;
    for (var s = 0u; s < full; s++) {
        acc = step_rb(acc, m0, col0, s, s * kl, false);
    }
    if (full < steps) {
        acc = step_rb(acc, m0, col0, full, full * kl, true);
    }
    store_block8(m0, col0, acc, acc.ss);
}

// ---------------------------------------------------------------- gemm_rb16
// As gemm_rb with 16 rows × 16 columns a lane, in four 8 × 8 blocks: per
// step 16 X and 16 W vec4 loads for 1024 multiply-adds, against gemm_rb's
// 16 for 256 (on llvmpipe every load is a loop over the lanes, so loads per
// FMA set the speed). The host runs it on wide weight parts.

// Rows 0–7 and 8–15 × columns 0–7 and 8–15 of the lane's block; the Σ X²
// of each row group is summed in its first column block only.
struct Acc16 { a00: Acc88, a01: Acc88, a10: Acc88, a11: Acc88 }

// One K chunk (4 values of x, bf16: 8 over two halves) into the four blocks.
fn half16(a: Acc16, m0: u32, k: u32, masked: bool, w0: W8, w1: W8) -> Acc16 {
    let xa = x8_at(m0, k, masked);
    let xb = x8_at(m0 + 8u, k, masked);
    return Acc16(with_ss(fma_x8(a.a00, xa, w0), xa), fma_x8(a.a01, xa, w1),
                 with_ss(fma_x8(a.a10, xb, w0), xb), fma_x8(a.a11, xb, w1));
}

fn step_rb16(a: Acc16, m0: u32, col0: u32, s: u32, k: u32, masked: bool) -> Acc16 {
    let v0 = w8_at(col0, s);
    let v1 = w8_at(col0 + 8u, s);
    if (W_QUANT != 0u) {
        let s0 = w8_scales(col0, s);
        let s1 = w8_scales(col0 + 8u, s);
        var r = a;
        for (var c = 0u; c < q_chunks(); c++) {
            r = half16(r, m0, k + 4u * c, masked, w8_q(v0, c, s0), w8_q(v1, c, s1));
        }
        return r;
    }
    if (W_BF16) {
        let lo = half16(a, m0, k, masked, w8_lo(v0), w8_lo(v1));
        return half16(lo, m0, k + 4u, masked, w8_hi(v0), w8_hi(v1));
    }
    return half16(a, m0, k, masked, w8_lo(v0), w8_lo(v1));
}

@compute @workgroup_size(RB_WG_X, RB_WG_Y)
fn gemm_rb16(
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let m0 = (wg.y * RB_WG_Y + li.y) * 16u;
    let col0 = (wg.x * RB_WG_X + li.x) * 16u;
    if (m0 >= p.m || col0 >= p.n_part) { return; }
    resolve_offsets();
    let z = Row8(vec4(0.0), vec4(0.0));
    let zero = Acc88(z, z, z, z, z, z, z, z, z);
    var acc = Acc16(zero, zero, zero, zero);
    let kl = k_per_load();
    let full = p.k / kl;
    let steps = (p.k + kl - 1u) / kl;
    for (var s = 0u; s < full; s++) {
        acc = step_rb16(acc, m0, col0, s, s * kl, false);
    }
    if (full < steps) {
        acc = step_rb16(acc, m0, col0, full, full * kl, true);
    }
    store_block8(m0, col0, acc.a00, acc.a00.ss);
    store_block8(m0, col0 + 8u, acc.a01, acc.a00.ss);
    store_block8(m0 + 8u, col0, acc.a10, acc.a10.ss);
    store_block8(m0 + 8u, col0 + 8u, acc.a11, acc.a10.ss);
}

// ---------------------------------------------------------------- gemm_tiled
// TM × TN output tiles (the host's GemmVariant::Tiled tile), K slices of TK:
// generated constants. The 16 × 16 invocations own 4 × 4 outputs each.
var<workgroup> xs: array<array<f32, TK>, TM>;
var<workgroup> ws: array<array<f32, TK>, TN>;
var<workgroup> gs: array<f32, TK>; // NORM: the slice's gains

fn w_value(row: u32, kk: u32) -> f32 {
    // One element of W row `row` (within the part), column kk < padded K.
    let kl = k_per_load();
    let v = w[row * p.w_stride4 + kk / kl];
    let e = kk % kl;
    if (W_QUANT != 0u) {
        return q_chunk(v, e / 4u, q_scale(row * p.w_stride4, kk / kl))[e % 4u];
    }
    if (W_BF16) {
        let word = v[e / 2u];
        return select(bf16_lo(word), bf16_hi(word), (e % 2u) == 1u);
    }
    return bitcast<f32>(v[e]);
}

@compute @workgroup_size(16, 16)
fn gemm_tiled(
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let m_base = wg.y * TM;
    let n_base = wg.x * TN;
    // A quantized row's scales follow its values: read values below K only.
    let k_padded = select(p.w_stride4 * k_per_load(), p.k, W_QUANT != 0u);
    var acc: array<array<f32, 4>, 4>;
    var ss = vec4<f32>(0.0); // NORM: this lane's four rows' Σ X²
    for (var k0 = 0u; k0 < p.k; k0 += TK) {
        if (NORM && lid < TK) {
            let kk = min(k0 + lid, p.k - 1u);
            gs[lid] = 1.0 + bitcast<f32>(valid[p.gain_off + kk]);
        }
        // 256 invocations load 64×16 values of each operand, 4 each.
        for (var t = 0u; t < 4u; t++) {
            let e = lid + t * 256u;
            let r = e / TK;
            let c = e % TK;
            let kk = k0 + c;
            let xm = m_base + r;
            var xv = 0.0;
            if (xm < p.m && kk < p.k) { xv = x[xm * p.x_stride + kk]; }
            xs[r][c] = xv;
            let wn = n_base + r;
            var wvv = 0.0;
            if (wn < p.n_part && kk < k_padded) { wvv = w_value(wn, kk); }
            ws[r][c] = wvv;
        }
        workgroupBarrier();
        for (var c = 0u; c < TK; c++) {
            var xr: array<f32, 4>;
            var wr: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) { xr[i] = xs[li.y * 4u + i][c]; }
            if (NORM) {
                for (var i = 0u; i < 4u; i++) { ss[i] += xr[i] * xr[i]; xr[i] *= gs[c]; }
            }
            for (var j = 0u; j < 4u; j++) { wr[j] = ws[li.x * 4u + j][c]; }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) { acc[i][j] += xr[i] * wr[j]; }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m_base + li.y * 4u + i;
        let s = row_scale(ss[i]);
        if (GEGLU) {
            for (var j = 0u; j < 4u; j += 2u) {
                let n = n_base + li.x * 4u + j;
                if (n < p.n_part) { store(m, p.n0 + n, acc[i][j] * s, acc[i][j + 1u] * s); }
            }
        } else {
            for (var j = 0u; j < 4u; j++) {
                let n = n_base + li.x * 4u + j;
                if (n < p.n_part) { store(m, p.n0 + n, acc[i][j] * s, 0.0); }
            }
        }
    }
}
