// GEMM, subgroup version (see gemm.wgsl for what it computes and its bindings).
// This file is appended to gemm.wgsl to form a module of its own, built only on
// adapters with the SUBGROUP feature: naga rejects subgroup builtins elsewhere.
// Two entries: gemm_sg4 (four W rows a lane) and gemm_sg8 (eight); the host
// picks per weight part. (The first version, two W rows a lane, lost to
// gemm_sg4 and is gone.)
//
// Invocations per workgroup, SG_WG / 8 subgroups (set by the host from its
// Subgroup tile: 8·SG_GROUPS rows (at most SG_ROWS) × 4·SG_WG columns, or
// 8·SG_WG for gemm_sg8).
override SG_WG: u32 = 64u;
// Groups of eight rows per subgroup tile (1…4), so that a call of few rows
// (the expert's 10 action tokens) computes no more than it stores.
override SG_GROUPS: u32 = 4u;

// Eight rows' X values for this step, shared across the subgroup: lane r
// loaded row m0 + r, and every lane receives all eight.
struct Rows8 { r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, r3: vec4<f32>,
               r4: vec4<f32>, r5: vec4<f32>, r6: vec4<f32>, r7: vec4<f32> }

fn share8(v: vec4<f32>) -> Rows8 {
    return Rows8(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                 subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u),
                 subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                 subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u));
}

// The norm's gains for one step's X values (the second half for bf16 W).
struct Gain { lo: vec4<f32>, hi: vec4<f32> }

fn step_gain(k: u32, masked: bool) -> Gain {
    if (W_BF16) { return Gain(gain4(k, masked), gain4(k + 4u, masked)); }
    return Gain(gain4(k, masked), vec4<f32>(1.0));
}

// Two adjacent outputs of row m (a GeGLU pair: gate and up, one output).
fn store_pair(m: u32, col: u32, a: vec2<f32>) {
    if (GEGLU) {
        if (col < p.n_part) { store(m, p.n0 + col, a.x, a.y); }
    } else {
        if (col < p.n_part) { store(m, p.n0 + col, a.x, 0.0); }
        if (col + 1u < p.n_part) { store(m, p.n0 + col + 1u, a.y, 0.0); }
    }
}

// NORM: r_m of tile row r (0…31), from the lane that summed it: row 8g + j
// of the tile was lane j's in group g. (A shuffle, not an array of the 32
// scales built before the loop: with that array each dispatch of the
// openpi-tiny solve took ~1.7 ms instead of ~0.1 ms on lavapipe, the time
// in malloc, memset and page faults.) Called in the uniform loop over the
// tile's rows.
fn tile_scale(r: u32, s0: f32, s1: f32, s2: f32, s3: f32) -> f32 {
    let g = r / 8u;
    let v = select(select(s0, s1, g == 1u), select(s2, s3, g == 3u), g >= 2u);
    return row_scale(subgroupShuffle(v, r % 8u));
}

// The stores run in a loop over the tile's rows, accumulators indexed from
// an array: one inlined `store` per column instead of one per output. (The
// code lavapipe optimizes grows with every inlined store: 128 of them made a
// pipeline take ~0.9 s to build, every time a process builds it.) Rows past
// M are not visited.
fn tile_rows(m0: u32) -> u32 {
    return min(8u * SG_GROUPS, max(p.m, m0) - m0);
}

// ---------------------------------------------------------------- gemm_sg4
// Four W rows per lane: 32 rows × 4 columns per lane, so each X vec4 a lane
// receives feeds 4 dot products and each W vec4 it loads 32. (Against the
// first version's two rows a lane, loads per FMA fell by a third: on
// llvmpipe a load in a loop costs far more than the FMAs it feeds.)

struct Acc4 { a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>,
              a4: vec4<f32>, a5: vec4<f32>, a6: vec4<f32>, a7: vec4<f32>, ss: f32 }

struct W4 { w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32> }

fn dot4(x: vec4<f32>, w: W4) -> vec4<f32> {
    return vec4(dot(x, w.w0), dot(x, w.w1), dot(x, w.w2), dot(x, w.w3));
}

fn fma8x4(acc: Acc4, x: Rows8, w: W4) -> Acc4 {
    return Acc4(acc.a0 + dot4(x.r0, w), acc.a1 + dot4(x.r1, w), acc.a2 + dot4(x.r2, w),
                acc.a3 + dot4(x.r3, w), acc.a4 + dot4(x.r4, w), acc.a5 + dot4(x.r5, w),
                acc.a6 + dot4(x.r6, w), acc.a7 + dot4(x.r7, w), acc.ss);
}

struct Acc4R { g0: Acc4, g1: Acc4, g2: Acc4, g3: Acc4 }

fn w4_lo(w: array<vec4<u32>, 4>) -> W4 {
    if (W_BF16) { return W4(bf16x4_lo(w[0]), bf16x4_lo(w[1]), bf16x4_lo(w[2]), bf16x4_lo(w[3])); }
    return W4(bitcast<vec4<f32>>(w[0]), bitcast<vec4<f32>>(w[1]), bitcast<vec4<f32>>(w[2]), bitcast<vec4<f32>>(w[3]));
}

fn w4_hi(w: array<vec4<u32>, 4>) -> W4 {
    return W4(bf16x4_hi(w[0]), bf16x4_hi(w[1]), bf16x4_hi(w[2]), bf16x4_hi(w[3]));
}

fn step_group4(acc: Acc4, xrow: u32, k: u32, masked: bool, w: array<vec4<u32>, 4>, g: Gain) -> Acc4 {
    let xa = x_vec(xrow, k, masked);
    if (W_BF16) {
        let xb = x_vec(xrow, k + 4u, masked);
        let lo = fma8x4(acc, share8(xa * g.lo), w4_lo(w));
        var r = fma8x4(lo, share8(xb * g.hi), w4_hi(w));
        if (NORM) { r.ss = acc.ss + sq(xa) + sq(xb); }
        return r;
    }
    var r = fma8x4(acc, share8(xa * g.lo), w4_lo(w));
    if (NORM) { r.ss = acc.ss + sq(xa); }
    return r;
}

// W_QUANT: one chunk (four K values) of a group of eight rows against four
// W rows' dequantized values.
fn chunk_group4(acc: Acc4, xrow: u32, k: u32, masked: bool, w: W4, g: vec4<f32>) -> Acc4 {
    let xa = x_vec(xrow, k, masked);
    var r = fma8x4(acc, share8(xa * g), w);
    if (NORM) { r.ss = acc.ss + sq(xa); }
    return r;
}

// W_QUANT: chunk c of four rows' loads (at row starts wr), dequantized.
fn w4_q(wv: array<vec4<u32>, 4>, c: u32, sc: vec4<f32>) -> W4 {
    return W4(q_chunk(wv[0], c, sc.x), q_chunk(wv[1], c, sc.y),
              q_chunk(wv[2], c, sc.z), q_chunk(wv[3], c, sc.w));
}

fn w4_scales(wr: vec4<u32>, s: u32) -> vec4<f32> {
    return vec4<f32>(q_scale(wr.x, s), q_scale(wr.y, s), q_scale(wr.z, s), q_scale(wr.w, s));
}

fn step_sg4_q(acc: Acc4R, xr: vec4<u32>, wr: vec4<u32>, s: u32, k: u32, masked: bool) -> Acc4R {
    let wv = array<vec4<u32>, 4>(w[wr.x + s], w[wr.y + s], w[wr.z + s], w[wr.w + s]);
    let sc = w4_scales(wr, s);
    var r = acc;
    for (var c = 0u; c < q_chunks(); c++) {
        let kc = k + 4u * c;
        let wc = w4_q(wv, c, sc);
        let g = gain4(kc, masked);
        r.g0 = chunk_group4(r.g0, xr.x, kc, masked, wc, g);
        if (SG_GROUPS > 1u) { r.g1 = chunk_group4(r.g1, xr.y, kc, masked, wc, g); }
        if (SG_GROUPS > 2u) { r.g2 = chunk_group4(r.g2, xr.z, kc, masked, wc, g); }
        if (SG_GROUPS > 3u) { r.g3 = chunk_group4(r.g3, xr.w, kc, masked, wc, g); }
    }
    return r;
}

fn step_sg4(acc: Acc4R, xr: vec4<u32>, wr: vec4<u32>, s: u32, k: u32, masked: bool) -> Acc4R {
    if (W_QUANT != 0u) { return step_sg4_q(acc, xr, wr, s, k, masked); }
    let wv = array<vec4<u32>, 4>(w[wr.x + s], w[wr.y + s], w[wr.z + s], w[wr.w + s]);
    let g = step_gain(k, masked);
    var r = acc;
    r.g0 = step_group4(acc.g0, xr.x, k, masked, wv, g);
    if (SG_GROUPS > 1u) { r.g1 = step_group4(acc.g1, xr.y, k, masked, wv, g); }
    if (SG_GROUPS > 2u) { r.g2 = step_group4(acc.g2, xr.z, k, masked, wv, g); }
    if (SG_GROUPS > 3u) { r.g3 = step_group4(acc.g3, xr.w, k, masked, wv, g); }
    return r;
}

fn store_quad(m: u32, col: u32, a: vec4<f32>) {
    store_pair(m, col, a.xy);
    store_pair(m, col + 2u, a.zw);
}

fn store_tile4(m0: u32, col: u32, acc: Acc4R) {
    var t = array<vec4<f32>, 32>(
        acc.g0.a0, acc.g0.a1, acc.g0.a2, acc.g0.a3, acc.g0.a4, acc.g0.a5, acc.g0.a6, acc.g0.a7,
        acc.g1.a0, acc.g1.a1, acc.g1.a2, acc.g1.a3, acc.g1.a4, acc.g1.a5, acc.g1.a6, acc.g1.a7,
        acc.g2.a0, acc.g2.a1, acc.g2.a2, acc.g2.a3, acc.g2.a4, acc.g2.a5, acc.g2.a6, acc.g2.a7,
        acc.g3.a0, acc.g3.a1, acc.g3.a2, acc.g3.a3, acc.g3.a4, acc.g3.a5, acc.g3.a6, acc.g3.a7);
    for (var r = 0u; r < tile_rows(m0); r++) {
        var a = t[r];
        if (NORM) { a *= tile_scale(r, acc.g0.ss, acc.g1.ss, acc.g2.ss, acc.g3.ss); }
        store_quad(m0 + r, col, a);
    }
}

// The subgroup must be exactly 8 lanes (the host checks) and fully active:
// no lane leaves early; out-of-range rows and columns are clamped on load and
// dropped on store.
@compute @workgroup_size(SG_WG)
fn gemm_sg4(
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let m0 = wg.y * 8u * SG_GROUPS;
    let col = (wg.x * SG_WG + lid) * 4u; // this lane's four W rows, within the part
    let xr = min(vec4<u32>(m0 + lane) + vec4<u32>(0u, 8u, 16u, 24u), vec4<u32>(p.m - 1u));
    let last = vec4<u32>(p.n_part - 1u);
    let wr = min(vec4<u32>(col) + vec4<u32>(0u, 1u, 2u, 3u), last) * p.w_stride4;
    let z = vec4<f32>(0.0);
    let zero = Acc4(z, z, z, z, z, z, z, z, 0.0);
    var acc = Acc4R(zero, zero, zero, zero);
    let kl = k_per_load();
    // Whole steps need no mask on X; the last, partial one does (W is zero-padded).
    let full = p.k / kl;
    let steps = (p.k + kl - 1u) / kl;
    for (var s = 0u; s < full; s++) {
        acc = step_sg4(acc, xr, wr, s, s * kl, false);
    }
    if (full < steps) {
        acc = step_sg4(acc, xr, wr, full, full * kl, true);
    }
    store_tile4(m0, col, acc);
}

// ---------------------------------------------------------------- gemm_sg8
// As gemm_sg4 with eight W rows per lane, in two blocks of four: 32 rows ×
// 8 columns per lane, so each X vec4 a lane receives feeds 8 dot products.
// Loads per step: one X vec4 a group and 8 W vec4s, for twice gemm_sg4's
// multiply-adds (12 loads against its 8); the accumulators double again.

struct Acc8R { lo: Acc4R, hi: Acc4R }

fn step_group8(lo: Acc4, hi: Acc4, xrow: u32, k: u32, masked: bool,
               wl: array<vec4<u32>, 4>, wh: array<vec4<u32>, 4>, g: Gain) -> array<Acc4, 2> {
    let xa = x_vec(xrow, k, masked);
    let sa = share8(xa * g.lo);
    if (W_BF16) {
        let xb = x_vec(xrow, k + 4u, masked);
        let sb = share8(xb * g.hi);
        var l = fma8x4(fma8x4(lo, sa, w4_lo(wl)), sb, w4_hi(wl));
        let h = fma8x4(fma8x4(hi, sa, w4_lo(wh)), sb, w4_hi(wh));
        if (NORM) { l.ss = lo.ss + sq(xa) + sq(xb); }
        return array<Acc4, 2>(l, h);
    }
    var l = fma8x4(lo, sa, w4_lo(wl));
    let h = fma8x4(hi, sa, w4_lo(wh));
    if (NORM) { l.ss = lo.ss + sq(xa); }
    return array<Acc4, 2>(l, h);
}

// W_QUANT: one chunk of a group of eight rows against eight W rows.
fn chunk_group8(lo: Acc4, hi: Acc4, xrow: u32, k: u32, masked: bool,
                wl: W4, wh: W4, g: vec4<f32>) -> array<Acc4, 2> {
    let xa = x_vec(xrow, k, masked);
    let sa = share8(xa * g);
    var l = fma8x4(lo, sa, wl);
    let h = fma8x4(hi, sa, wh);
    if (NORM) { l.ss = lo.ss + sq(xa); }
    return array<Acc4, 2>(l, h);
}

fn step_sg8_q(acc: Acc8R, xr: vec4<u32>, wl: vec4<u32>, wh: vec4<u32>, s: u32, k: u32, masked: bool) -> Acc8R {
    let vl = array<vec4<u32>, 4>(w[wl.x + s], w[wl.y + s], w[wl.z + s], w[wl.w + s]);
    let vh = array<vec4<u32>, 4>(w[wh.x + s], w[wh.y + s], w[wh.z + s], w[wh.w + s]);
    let sl = w4_scales(wl, s);
    let sh = w4_scales(wh, s);
    var r = acc;
    for (var c = 0u; c < q_chunks(); c++) {
        let kc = k + 4u * c;
        let ql = w4_q(vl, c, sl);
        let qh = w4_q(vh, c, sh);
        let g = gain4(kc, masked);
        let a0 = chunk_group8(r.lo.g0, r.hi.g0, xr.x, kc, masked, ql, qh, g);
        r.lo.g0 = a0[0];
        r.hi.g0 = a0[1];
        if (SG_GROUPS > 1u) {
            let a = chunk_group8(r.lo.g1, r.hi.g1, xr.y, kc, masked, ql, qh, g);
            r.lo.g1 = a[0];
            r.hi.g1 = a[1];
        }
        if (SG_GROUPS > 2u) {
            let a = chunk_group8(r.lo.g2, r.hi.g2, xr.z, kc, masked, ql, qh, g);
            r.lo.g2 = a[0];
            r.hi.g2 = a[1];
        }
        if (SG_GROUPS > 3u) {
            let a = chunk_group8(r.lo.g3, r.hi.g3, xr.w, kc, masked, ql, qh, g);
            r.lo.g3 = a[0];
            r.hi.g3 = a[1];
        }
    }
    return r;
}

fn step_sg8(acc: Acc8R, xr: vec4<u32>, wl: vec4<u32>, wh: vec4<u32>, s: u32, k: u32, masked: bool) -> Acc8R {
    if (W_QUANT != 0u) { return step_sg8_q(acc, xr, wl, wh, s, k, masked); }
    let vl = array<vec4<u32>, 4>(w[wl.x + s], w[wl.y + s], w[wl.z + s], w[wl.w + s]);
    let vh = array<vec4<u32>, 4>(w[wh.x + s], w[wh.y + s], w[wh.z + s], w[wh.w + s]);
    let g = step_gain(k, masked);
    var r = acc;
    let a0 = step_group8(acc.lo.g0, acc.hi.g0, xr.x, k, masked, vl, vh, g);
    r.lo.g0 = a0[0];
    r.hi.g0 = a0[1];
    if (SG_GROUPS > 1u) {
        let a = step_group8(acc.lo.g1, acc.hi.g1, xr.y, k, masked, vl, vh, g);
        r.lo.g1 = a[0];
        r.hi.g1 = a[1];
    }
    if (SG_GROUPS > 2u) {
        let a = step_group8(acc.lo.g2, acc.hi.g2, xr.z, k, masked, vl, vh, g);
        r.lo.g2 = a[0];
        r.hi.g2 = a[1];
    }
    if (SG_GROUPS > 3u) {
        let a = step_group8(acc.lo.g3, acc.hi.g3, xr.w, k, masked, vl, vh, g);
        r.lo.g3 = a[0];
        r.hi.g3 = a[1];
    }
    return r;
}

@compute @workgroup_size(SG_WG)
fn gemm_sg8(
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let m0 = wg.y * 8u * SG_GROUPS;
    let col = (wg.x * SG_WG + lid) * 8u; // this lane's eight W rows, within the part
    let xr = min(vec4<u32>(m0 + lane) + vec4<u32>(0u, 8u, 16u, 24u), vec4<u32>(p.m - 1u));
    let last = vec4<u32>(p.n_part - 1u);
    let wl = min(vec4<u32>(col) + vec4<u32>(0u, 1u, 2u, 3u), last) * p.w_stride4;
    let wh = min(vec4<u32>(col) + vec4<u32>(4u, 5u, 6u, 7u), last) * p.w_stride4;
    let z = vec4<f32>(0.0);
    let zero = Acc4(z, z, z, z, z, z, z, z, 0.0);
    var acc = Acc8R(Acc4R(zero, zero, zero, zero), Acc4R(zero, zero, zero, zero));
    let kl = k_per_load();
    let full = p.k / kl;
    let steps = (p.k + kl - 1u) / kl;
    for (var s = 0u; s < full; s++) {
        acc = step_sg8(acc, xr, wl, wh, s, s * kl, false);
    }
    if (full < steps) {
        acc = step_sg8(acc, xr, wl, wh, full, full * kl, true);
    }
    // The norm's Σ X² was summed in the low block only.
    var hi = acc.hi;
    hi.g0.ss = acc.lo.g0.ss;
    hi.g1.ss = acc.lo.g1.ss;
    hi.g2.ss = acc.lo.g2.ss;
    hi.g3.ss = acc.lo.g3.ss;
    store_tile4(m0, col, acc.lo);
    store_tile4(m0, col + 4u, hi);
}
