// Dense multi-head attention, one softmax per lane: what the `mha_lane`
// entries share, appended to mha_vec4.wgsl + mha.wgsl (what it computes, the
// bindings) and followed by mha_lane_sg.wgsl (after lane.wgsl: the keys by
// subgroupBroadcast, where subgroups are exactly 8 lanes — lavapipe) or
// mha_lane_free.wgsl (every lane loads every key: CPU adapters without them,
// llvmpipe through GL). For vec4 layouts with head dims up to 32 (DC = dh/4
// ≤ 8 vec4s, set by the host).
//
// One workgroup of 8 invocations per (64 queries, head, segment): lane i
// owns queries 8i…8i+7, their scaled queries, running max, sum and outputs,
// all in registers. Per tile of 8 keys each key (K, V and its mask bit) is
// loaded once per workgroup (by broadcast) or once per lane at an address
// every lane shares, and feeds 64 queries: no barrier, no workgroup memory,
// no cross-lane reduction (mha.wgsl says why loads decide speed on
// llvmpipe).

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

// A lane's eight queries (or outputs).
struct Q8 { r0: H8, r1: H8, r2: H8, r3: H8, r4: H8, r5: H8, r6: H8, r7: H8 }

// The eight queries' scores against a key (LANE_NEG where it may not be
// seen: masked or past the end).
fn scores_of(q8: Q8, kk: H8, seen: bool) -> Val8 {
    let n = vec4<f32>(LANE_NEG);
    let sv = vec4<bool>(seen);
    return Val8(select(n, vec4(h8_dot(q8.r0, kk), h8_dot(q8.r1, kk), h8_dot(q8.r2, kk), h8_dot(q8.r3, kk)), sv),
                select(n, vec4(h8_dot(q8.r4, kk), h8_dot(q8.r5, kk), h8_dot(q8.r6, kk), h8_dot(q8.r7, kk)), sv));
}

// The eight outputs rescaled by a and the value w added at probabilities pr.
fn pv_of(o: Q8, a: Val8, pr: Val8, w: H8) -> Q8 {
    return Q8(h8_fma(o.r0, a.a.x, pr.a.x, w), h8_fma(o.r1, a.a.y, pr.a.y, w),
              h8_fma(o.r2, a.a.z, pr.a.z, w), h8_fma(o.r3, a.a.w, pr.a.w, w),
              h8_fma(o.r4, a.b.x, pr.b.x, w), h8_fma(o.r5, a.b.y, pr.b.y, w),
              h8_fma(o.r6, a.b.z, pr.b.z, w), h8_fma(o.r7, a.b.w, pr.b.w, w));
}

// Key j of segment s: K, V (zeros where masked: a masked key's row may hold
// anything, NaN included, and must not reach the P·V even at probability 0)
// and whether it may be seen.
struct KeyVal { key: H8, val: H8, ok: u32 }

fn key_val(j: u32, s: u32, hd: u32) -> KeyVal {
    let jj = min(j, p.nk - 1u);
    var ok = u32(j < p.nk);
    if (HAS_MASK) { ok &= u32(key_valid[s * p.nk + jj] != 0u); }
    let row = s * p.nk + jj;
    return KeyVal(h8_load(1u, offs.y + row * p.k_stride + hd),
                  h8_keep(h8_load(2u, offs.z + row * p.v_stride + hd), ok != 0u), ok);
}

struct MhaLane { m: Val8, l: Val8, o: Q8 }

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

// The entry's body: mha_tile is the broadcast or the every-lane version's.
fn mha_lane_body(lane: u32, wg: vec3<u32>) {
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
