// Dense multi-head attention, one softmax per lane: the `mha_lane` entry,
// appended to mha_vec4.wgsl + mha.wgsl (what it computes, the bindings) and
// lane.wgsl; built only where subgroups are exactly 8 lanes (lavapipe). For
// vec4 layouts with head dims up to 32 (DC = dh/4 ≤ 8 vec4s, set by the host).
//
// One workgroup of 8 invocations — one subgroup — per (64 queries, head,
// segment): lane i owns queries 8i…8i+7, their scaled queries, running max,
// sum and outputs, all in registers. Per tile of 8 keys lane i loads key
// j0 + i (K, V and its mask bit) — the only loads in the key loop, each value
// loaded once per workgroup and feeding 64 queries — and every lane receives
// the tile by subgroupBroadcast: no barrier, no workgroup memory, no
// cross-lane reduction (mha.wgsl says why loads decide speed on llvmpipe).

// Vec4s per head (1…8): set by the host.
override DC: u32 = 4u;

// A head vector: DC vec4s, the rest zero.
struct H8 { c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32>,
            c4: vec4<f32>, c5: vec4<f32>, c6: vec4<f32>, c7: vec4<f32> }

fn h8_load(which: u32, at: u32) -> H8 {
    var h = H8();
    h.c0 = mha_load(which, at);
    if (DC > 1u) { h.c1 = mha_load(which, at + 1u); }
    if (DC > 2u) { h.c2 = mha_load(which, at + 2u); }
    if (DC > 3u) { h.c3 = mha_load(which, at + 3u); }
    if (DC > 4u) { h.c4 = mha_load(which, at + 4u); }
    if (DC > 5u) { h.c5 = mha_load(which, at + 5u); }
    if (DC > 6u) { h.c6 = mha_load(which, at + 6u); }
    if (DC > 7u) { h.c7 = mha_load(which, at + 7u); }
    return h;
}

// q (0), k (1) or v (2): `which` is a literal once inlined.
fn mha_load(which: u32, at: u32) -> vec4<f32> {
    if (which == 0u) { return q[at]; }
    if (which == 1u) { return k[at]; }
    return v[at];
}

fn h8_dot(x: H8, y: H8) -> f32 {
    var s = dot(x.c0, y.c0);
    if (DC > 1u) { s += dot(x.c1, y.c1); }
    if (DC > 2u) { s += dot(x.c2, y.c2); }
    if (DC > 3u) { s += dot(x.c3, y.c3); }
    if (DC > 4u) { s += dot(x.c4, y.c4); }
    if (DC > 5u) { s += dot(x.c5, y.c5); }
    if (DC > 6u) { s += dot(x.c6, y.c6); }
    if (DC > 7u) { s += dot(x.c7, y.c7); }
    return s;
}

fn h8_keep(x: H8, keep: bool) -> H8 {
    let z = vec4<f32>(0.0);
    return H8(select(z, x.c0, keep), select(z, x.c1, keep), select(z, x.c2, keep), select(z, x.c3, keep),
              select(z, x.c4, keep), select(z, x.c5, keep), select(z, x.c6, keep), select(z, x.c7, keep));
}

fn h8_scale(x: H8, a: f32) -> H8 {
    return H8(x.c0 * a, x.c1 * a, x.c2 * a, x.c3 * a, x.c4 * a, x.c5 * a, x.c6 * a, x.c7 * a);
}

// o·a + p·w.
fn h8_fma(o: H8, a: f32, p: f32, w: H8) -> H8 {
    var r = H8();
    r.c0 = o.c0 * a + p * w.c0;
    if (DC > 1u) { r.c1 = o.c1 * a + p * w.c1; }
    if (DC > 2u) { r.c2 = o.c2 * a + p * w.c2; }
    if (DC > 3u) { r.c3 = o.c3 * a + p * w.c3; }
    if (DC > 4u) { r.c4 = o.c4 * a + p * w.c4; }
    if (DC > 5u) { r.c5 = o.c5 * a + p * w.c5; }
    if (DC > 6u) { r.c6 = o.c6 * a + p * w.c6; }
    if (DC > 7u) { r.c7 = o.c7 * a + p * w.c7; }
    return r;
}

fn h8_bcast(x: H8, i: u32) -> H8 {
    var h = H8();
    h.c0 = b4(x.c0, i);
    if (DC > 1u) { h.c1 = b4(x.c1, i); }
    if (DC > 2u) { h.c2 = b4(x.c2, i); }
    if (DC > 3u) { h.c3 = b4(x.c3, i); }
    if (DC > 4u) { h.c4 = b4(x.c4, i); }
    if (DC > 5u) { h.c5 = b4(x.c5, i); }
    if (DC > 6u) { h.c6 = b4(x.c6, i); }
    if (DC > 7u) { h.c7 = b4(x.c7, i); }
    return h;
}

// A lane's eight queries (or outputs).
struct Q8 { r0: H8, r1: H8, r2: H8, r3: H8, r4: H8, r5: H8, r6: H8, r7: H8 }

// The eight queries' scores against lane i's key (LANE_NEG if it is masked
// or past the end: `ok` nonzero where it may be seen).
fn mha_scores(q8: Q8, key: H8, ok: u32, i: u32) -> Val8 {
    let kk = h8_bcast(key, i);
    let seen = vec4<bool>(b1(ok, i) != 0u);
    let n = vec4<f32>(LANE_NEG);
    return Val8(select(n, vec4(h8_dot(q8.r0, kk), h8_dot(q8.r1, kk), h8_dot(q8.r2, kk), h8_dot(q8.r3, kk)), seen),
                select(n, vec4(h8_dot(q8.r4, kk), h8_dot(q8.r5, kk), h8_dot(q8.r6, kk), h8_dot(q8.r7, kk)), seen));
}

fn mha_pv(o: Q8, a: Val8, pr: Val8, val: H8, i: u32) -> Q8 {
    let w = h8_bcast(val, i);
    return Q8(h8_fma(o.r0, a.a.x, pr.a.x, w), h8_fma(o.r1, a.a.y, pr.a.y, w),
              h8_fma(o.r2, a.a.z, pr.a.z, w), h8_fma(o.r3, a.a.w, pr.a.w, w),
              h8_fma(o.r4, a.b.x, pr.b.x, w), h8_fma(o.r5, a.b.y, pr.b.y, w),
              h8_fma(o.r6, a.b.z, pr.b.z, w), h8_fma(o.r7, a.b.w, pr.b.w, w));
}

struct MhaLane { m: Val8, l: Val8, o: Q8 }

// The tile of keys j0…j0+7 of segment s (lane i loads key j0 + i).
fn mha_tile(j0: u32, st: MhaLane, q8: Q8, lane: u32, s: u32, hd: u32) -> MhaLane {
    let j = min(j0 + lane, p.nk - 1u);
    var ok = u32(j0 + lane < p.nk);
    if (HAS_MASK) { ok &= u32(key_valid[s * p.nk + j] != 0u); }
    let row = s * p.nk + j;
    let key = h8_load(1u, offs.y + row * p.k_stride + hd);
    // A masked key's row may hold anything (NaN): its V must not reach the
    // P·V even at probability 0.
    let val = h8_keep(h8_load(2u, offs.z + row * p.v_stride + hd), ok != 0u);
    let t = Tile8(mha_scores(q8, key, ok, 0u), mha_scores(q8, key, ok, 1u),
                  mha_scores(q8, key, ok, 2u), mha_scores(q8, key, ok, 3u),
                  mha_scores(q8, key, ok, 4u), mha_scores(q8, key, ok, 5u),
                  mha_scores(q8, key, ok, 6u), mha_scores(q8, key, ok, 7u));
    let sm = lane_softmax(st.m, st.l, t);
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = mha_pv(st.o, sm.alpha, sm.p.s0, val, 0u);
    o = mha_pv(o, one, sm.p.s1, val, 1u);
    o = mha_pv(o, one, sm.p.s2, val, 2u);
    o = mha_pv(o, one, sm.p.s3, val, 3u);
    o = mha_pv(o, one, sm.p.s4, val, 4u);
    o = mha_pv(o, one, sm.p.s5, val, 5u);
    o = mha_pv(o, one, sm.p.s6, val, 6u);
    o = mha_pv(o, one, sm.p.s7, val, 7u);
    return MhaLane(sm.m, sm.l, o);
}

// Query i of segment s, scaled (the last query again past nq: computed, never stored).
fn mha_query(s: u32, i: u32, hd: u32) -> H8 {
    let qi = min(i, p.nq - 1u);
    return h8_scale(h8_load(0u, offs.x + (s * p.nq + qi) * p.q_stride + hd), p.scale);
}

fn mha_put(s: u32, i: u32, hd: u32, l: f32, o: H8) {
    if (i >= p.nq) { return; }
    let at = offs.w + (s * p.nq + i) * p.o_stride + hd;
    let r = h8_scale(o, select(0.0, 1.0 / l, l > 0.0));
    out[at] = r.c0;
    if (DC > 1u) { out[at + 1u] = r.c1; }
    if (DC > 2u) { out[at + 2u] = r.c2; }
    if (DC > 3u) { out[at + 3u] = r.c3; }
    if (DC > 4u) { out[at + 4u] = r.c4; }
    if (DC > 5u) { out[at + 5u] = r.c5; }
    if (DC > 6u) { out[at + 6u] = r.c6; }
    if (DC > 7u) { out[at + 7u] = r.c7; }
}

@compute @workgroup_size(8)
fn mha_lane(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let s = wg.z;
    let hd = wg.y * p.dh;
    let i0 = wg.x * 64u + 8u * lane;
    let q8 = Q8(mha_query(s, i0, hd), mha_query(s, i0 + 1u, hd), mha_query(s, i0 + 2u, hd),
                mha_query(s, i0 + 3u, hd), mha_query(s, i0 + 4u, hd), mha_query(s, i0 + 5u, hd),
                mha_query(s, i0 + 6u, hd), mha_query(s, i0 + 7u, hd));
    let z = H8();
    var st = MhaLane(Val8(vec4<f32>(LANE_NEG), vec4<f32>(LANE_NEG)), Val8(vec4<f32>(0.0), vec4<f32>(0.0)),
                     Q8(z, z, z, z, z, z, z, z));
    for (var j0 = 0u; j0 < p.nk; j0 += 8u) {
        st = mha_tile(j0, st, q8, lane, s, hd);
    }
    mha_put(s, i0, hd, st.l.a.x, st.o.r0);
    mha_put(s, i0 + 1u, hd, st.l.a.y, st.o.r1);
    mha_put(s, i0 + 2u, hd, st.l.a.z, st.o.r2);
    mha_put(s, i0 + 3u, hd, st.l.a.w, st.o.r3);
    mha_put(s, i0 + 4u, hd, st.l.b.x, st.o.r4);
    mha_put(s, i0 + 5u, hd, st.l.b.y, st.o.r5);
    mha_put(s, i0 + 6u, hd, st.l.b.z, st.o.r6);
    mha_put(s, i0 + 7u, hd, st.l.b.w, st.o.r7);
}
