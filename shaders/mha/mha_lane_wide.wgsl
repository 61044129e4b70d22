// Dense multi-head attention, one softmax per lane, for head dims over 32
// (up to 256; SigLIP's 72 at π0.5): the `mha_lane_wide` entry, appended to
// mha_vec4.wgsl + mha.wgsl (what it computes, the bindings), lane.wgsl and
// lane_wide.wgsl (the P·V); built only where subgroups are exactly 8 lanes
// (lavapipe). For vec4 layouts.
//
// The shape of mha_lane.wgsl — one subgroup per (64 queries, head,
// segment), lane i owning queries 8i…8i+7 and their online softmax, the keys
// reaching every lane by subgroupBroadcast — except that nothing of a head
// vector is held whole (attention_sg_lane_wide.wgsl says why): the head is
// walked a vec4 at a time, the queries read from q, the running outputs kept
// in their own place in `out`. Tiles are 32 keys (lane i loads keys j0 + i,
// + 8, + 16 and + 24), so each query vec4 read and each output vec4 written
// serves 32 keys (twice the 16 of a first version: 21.1 against 14.4
// GFLOP/s at SigLIP's dh 72 on lavapipe). One pipeline for every head dim (the loop bound is p.dh).

// A lane's 8 queries: where each one's q row and out row start (vec4s, at
// the head), and whether it exists (rows past nq repeat the last query:
// computed, never written).
struct MRows { q_a: vec4<u32>, q_b: vec4<u32>, o_a: vec4<u32>, o_b: vec4<u32>,
               live_a: vec4<bool>, live_b: vec4<bool> }

fn mha_rows(s: u32, i0: u32, hd: u32) -> MRows {
    let i_a = vec4<u32>(i0) + vec4<u32>(0u, 1u, 2u, 3u);
    let i_b = i_a + vec4<u32>(4u);
    let last = vec4<u32>(p.nq - 1u);
    let row_a = vec4<u32>(s * p.nq) + min(i_a, last);
    let row_b = vec4<u32>(s * p.nq) + min(i_b, last);
    return MRows(vec4<u32>(offs.x + hd) + row_a * p.q_stride, vec4<u32>(offs.x + hd) + row_b * p.q_stride,
                 vec4<u32>(offs.w + hd) + row_a * p.o_stride, vec4<u32>(offs.w + hd) + row_b * p.o_stride,
                 i_a < vec4<u32>(p.nq), i_b < vec4<u32>(p.nq));
}

// The 8 queries' vec4 c.
struct Q8v { r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, r3: vec4<f32>,
             r4: vec4<f32>, r5: vec4<f32>, r6: vec4<f32>, r7: vec4<f32> }

fn q8_at(r: MRows, c: u32) -> Q8v {
    return Q8v(q[r.q_a.x + c], q[r.q_a.y + c], q[r.q_a.z + c], q[r.q_a.w + c],
               q[r.q_b.x + c], q[r.q_b.y + c], q[r.q_b.z + c], q[r.q_b.w + c]);
}

// The 8 queries' partial scores against lane i's key vec4.
fn mha_key_dot(x: Q8v, kc: vec4<f32>, i: u32) -> Val8 {
    let kk = b4(kc, i);
    return Val8(vec4(dot(x.r0, kk), dot(x.r1, kk), dot(x.r2, kk), dot(x.r3, kk)),
                vec4(dot(x.r4, kk), dot(x.r5, kk), dot(x.r6, kk), dot(x.r7, kk)));
}

fn mha_tile_add(s: Tile8, x: Q8v, kc: vec4<f32>) -> Tile8 {
    return Tile8(val8_add(s.s0, mha_key_dot(x, kc, 0u)), val8_add(s.s1, mha_key_dot(x, kc, 1u)),
                 val8_add(s.s2, mha_key_dot(x, kc, 2u)), val8_add(s.s3, mha_key_dot(x, kc, 3u)),
                 val8_add(s.s4, mha_key_dot(x, kc, 4u)), val8_add(s.s5, mha_key_dot(x, kc, 5u)),
                 val8_add(s.s6, mha_key_dot(x, kc, 6u)), val8_add(s.s7, mha_key_dot(x, kc, 7u)));
}

// A lane's key: where its K and V rows start (at the head), and whether it
// may be seen (it exists and is not masked).
struct MKey { k: u32, v: u32, ok: bool }

fn mha_key(s: u32, j: u32, hd: u32) -> MKey {
    let jj = min(j, p.nk - 1u);
    var ok = j < p.nk;
    if (HAS_MASK) { ok = ok && key_valid[s * p.nk + jj] != 0u; }
    let row = s * p.nk + jj;
    return MKey(offs.y + row * p.k_stride + hd, offs.z + row * p.v_stride + hd, ok);
}

fn mha_seen(s: Val8, ok: u32, i: u32) -> Val8 {
    let seen = vec4<bool>(b1(ok, i) != 0u);
    let n = vec4<f32>(LANE_NEG);
    return Val8(select(n, s.a * p.scale, seen), select(n, s.b * p.scale, seen));
}

// Scores scaled, LANE_NEG where lane i's key may not be seen.
fn mha_fix(s: Tile8, ok: bool) -> Tile8 {
    let o = u32(ok);
    return Tile8(mha_seen(s.s0, o, 0u), mha_seen(s.s1, o, 1u), mha_seen(s.s2, o, 2u), mha_seen(s.s3, o, 3u),
                 mha_seen(s.s4, o, 4u), mha_seen(s.s5, o, 5u), mha_seen(s.s6, o, 6u), mha_seen(s.s7, o, 7u));
}

// A masked key's row may hold anything (NaN): its V must not reach the P·V
// even at probability 0.
fn mha_val(key: MKey, c: u32) -> VM {
    return v_cast(select(vec4<f32>(0.0), v[key.v + c], key.ok));
}

// The 32 keys from j0 of segment s (lane i loads keys j0 + i, + 8, + 16,
// + 24) folded into the lane's queries: each query vec4 read serves 32
// keys, each output vec4 is read and written once.
fn mha_wide_tile(j0: u32, st: Run, r: MRows, lane: u32, s: u32, hd: u32) -> Run {
    let k0 = mha_key(s, j0 + lane, hd);
    let k1 = mha_key(s, j0 + 8u + lane, hd);
    let k2 = mha_key(s, j0 + 16u + lane, hd);
    let k3 = mha_key(s, j0 + 24u + lane, hd);
    var s0 = Tile8();
    var s1 = Tile8();
    var s2 = Tile8();
    var s3 = Tile8();
    for (var c = 0u; c < p.dh; c++) {
        let x = q8_at(r, c);
        s0 = mha_tile_add(s0, x, k[k0.k + c]);
        s1 = mha_tile_add(s1, x, k[k1.k + c]);
        s2 = mha_tile_add(s2, x, k[k2.k + c]);
        s3 = mha_tile_add(s3, x, k[k3.k + c]);
    }
    let f0 = lane_softmax(st.m, st.l, mha_fix(s0, k0.ok));
    let f1 = lane_softmax(f0.m, f0.l, mha_fix(s1, k1.ok));
    let f2 = lane_softmax(f1.m, f1.l, mha_fix(s2, k2.ok));
    let f3 = lane_softmax(f2.m, f2.l, mha_fix(s3, k3.ok));
    // Every group's probabilities (and the outputs so far) rescaled to the last max.
    let a3 = f3.alpha;
    let a2 = val8_mul(f2.alpha, a3);
    let a1 = val8_mul(f1.alpha, a2);
    let alpha = val8_mul(f0.alpha, a1);
    let p0 = p_rows(tile_mul(f0.p, a1));
    let p1 = p_rows(tile_mul(f1.p, a2));
    let p2 = p_rows(tile_mul(f2.p, a3));
    let p3 = p_rows(f3.p);
    for (var c = 0u; c < p.dh; c++) {
        pv_fold(r.o_a, r.o_b, r.live_a, r.live_b, c, alpha, mha_val(k0, c), mha_val(k1, c), mha_val(k2, c), mha_val(k3, c),
                p0, p1, p2, p3);
    }
    return Run(f3.m, f3.l);
}

fn mha_wide_zero(at: u32, live: bool) {
    if (!live) { return; }
    for (var c = 0u; c < p.dh; c++) { out[at + c] = vec4<f32>(0.0); }
}

// A query's output over its sum (zeros where no key was seen).
fn mha_wide_put(at: u32, live: bool, l: f32) {
    if (!live) { return; }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    for (var c = 0u; c < p.dh; c++) { out[at + c] *= inv; }
}

@compute @workgroup_size(8)
fn mha_lane_wide(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let s = wg.z;
    let hd = wg.y * p.dh;
    let r = mha_rows(s, wg.x * 64u + 8u * lane, hd);
    mha_wide_zero(r.o_a.x, r.live_a.x); mha_wide_zero(r.o_a.y, r.live_a.y);
    mha_wide_zero(r.o_a.z, r.live_a.z); mha_wide_zero(r.o_a.w, r.live_a.w);
    mha_wide_zero(r.o_b.x, r.live_b.x); mha_wide_zero(r.o_b.y, r.live_b.y);
    mha_wide_zero(r.o_b.z, r.live_b.z); mha_wide_zero(r.o_b.w, r.live_b.w);
    var st = Run(Val8(vec4<f32>(LANE_NEG), vec4<f32>(LANE_NEG)), Val8(vec4<f32>(0.0), vec4<f32>(0.0)));
    for (var j0 = 0u; j0 < p.nk; j0 += 32u) {
        st = mha_wide_tile(j0, st, r, lane, s, hd);
    }
    mha_wide_put(r.o_a.x, r.live_a.x, st.l.a.x); mha_wide_put(r.o_a.y, r.live_a.y, st.l.a.y);
    mha_wide_put(r.o_a.z, r.live_a.z, st.l.a.z); mha_wide_put(r.o_a.w, r.live_a.w, st.l.a.w);
    mha_wide_put(r.o_b.x, r.live_b.x, st.l.b.x); mha_wide_put(r.o_b.y, r.live_b.y, st.l.b.y);
    mha_wide_put(r.o_b.z, r.live_b.z, st.l.b.z); mha_wide_put(r.o_b.w, r.live_b.w, st.l.b.w);
}
