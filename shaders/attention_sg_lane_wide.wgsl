// Attention over a read view, one softmax per lane, for head dims over 64
// (up to 256): the `attention_sg_lane_wide` entry, appended to
// attention_common.wgsl, attention_sg.wgsl, lane.wgsl and
// attention_lane_key.wgsl.
//
// The shape of attention_sg_lane.wgsl — one subgroup per (64 query rows, KV
// head), lane i owning rows 8i…8i+7 and their online softmax, the tile's 8
// keys reaching every lane by subgroupBroadcast — except that nothing of a
// row's head vector stays in registers: the head is walked a vec4 at a time
// in a loop, the query read from q and roped as it is read, the running
// output kept in the row's own place in `out`. Held whole in registers (8
// rows × 64 vec4s of query and output at dh 256) it leaves LLVM minutes of
// compiling for a body that spills anyway, and private arrays indexed in a
// loop are worse. Per vec4 of the head a lane loads one vec4 of its key
// (roped there), broadcasts it 8 times and feeds 64 dot products from it.

// Vec4s in half a head vector (dh/8), 1…32: set by the host.
override HC: u32 = 16u;

// Query rows per workgroup: 8 lanes × 8 rows.
const LANE_ROWS: u32 = 64u;

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

// Which of a lane's rows are valid, which are the state token.
struct RowFlags { ok_a: vec4<bool>, ok_b: vec4<bool>, st_a: vec4<bool>, st_b: vec4<bool> }

// A lane's 8 rows: where each one's query and output start in q and out
// (vec4s), its rope row, whether it exists (writes go only there).
struct Rows { base_a: vec4<u32>, base_b: vec4<u32>, rope_a: vec4<u32>, rope_b: vec4<u32>,
              live_a: vec4<bool>, live_b: vec4<bool> }

// Row r of the workgroup's KV head: (q/out base, rope row base, exists,
// valid, the state token).
struct WideRow { base: u32, pr: u32, live: bool, ok: bool, state: bool }

fn wide_row(r: u32, kvh: u32, n_view: u32) -> WideRow {
    let g = group_size();
    if (r >= p.nq * g) { return WideRow(0u, 0u, false, false, false); }
    let qi = r / g;
    let rank = own_rank[qi];
    let base = (qi * p.nh + kvh * g + r % g) * chunks();
    if (rank == INVALID) { return WideRow(base, 0u, true, false, false); }
    let pr = min(n_view + rank, p.rope_rows - 1u) * chunks();
    return WideRow(base, pr, true, true, qi == 0u && p.state_first != 0u);
}

// A row's query at vec4 c of both halves, roped: (half a, half b).
struct QPair { a: vec4<f32>, b: vec4<f32> }

fn q_at(base: u32, pr: u32, c: u32) -> QPair {
    let x = q[base + c];
    let y = q[base + HC + c];
    let cs = rope[pr + c];
    let sn = rope[pr + HC + c];
    return QPair(x * cs - y * sn, y * cs + x * sn);
}

// Four rows' queries at vec4 c.
struct Q4 { r0: QPair, r1: QPair, r2: QPair, r3: QPair }

fn q4_at(base: vec4<u32>, pr: vec4<u32>, c: u32) -> Q4 {
    return Q4(q_at(base.x, pr.x, c), q_at(base.y, pr.y, c), q_at(base.z, pr.z, c), q_at(base.w, pr.w, c));
}

fn qdot(x: QPair, ka: vec4<f32>, kb: vec4<f32>) -> f32 { return dot(x.a, ka) + dot(x.b, kb); }

// The 8 rows' partial scores against lane i's key vec4s c.
fn key_dot(qa: Q4, qb: Q4, ka: vec4<f32>, kb: vec4<f32>, i: u32) -> Val8 {
    let a = b4(ka, i);
    let b = b4(kb, i);
    return Val8(vec4(qdot(qa.r0, a, b), qdot(qa.r1, a, b), qdot(qa.r2, a, b), qdot(qa.r3, a, b)),
                vec4(qdot(qb.r0, a, b), qdot(qb.r1, a, b), qdot(qb.r2, a, b), qdot(qb.r3, a, b)));
}

// Scores NEG_INF where a row may not see lane i's key (flags as in
// lane_key: bit 0 the key exists, bit 1 it is an own token the state token
// may not see).
fn key_mask(s: Val8, flags: u32, i: u32, rf: RowFlags) -> Val8 {
    let f = b1(flags, i);
    let exists = vec4<bool>((f & 1u) != 0u);
    let hidden = vec4<bool>((f & 2u) != 0u);
    let n = vec4<f32>(NEG_INF);
    return Val8(select(n, s.a, rf.ok_a & exists & !(hidden & rf.st_a)),
                select(n, s.b, rf.ok_b & exists & !(hidden & rf.st_b)));
}

// The tile's 8 V vec4s (at one index of the head), broadcast.
struct V8 { v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>,
            v4: vec4<f32>, v5: vec4<f32>, v6: vec4<f32>, v7: vec4<f32> }

// Four rows' probabilities for the tile's 8 keys: p0…p7 per key, a row per component.
struct P4 { p0: vec4<f32>, p1: vec4<f32>, p2: vec4<f32>, p3: vec4<f32>,
            p4: vec4<f32>, p5: vec4<f32>, p6: vec4<f32>, p7: vec4<f32> }

fn pv_row(live: bool, at: u32, a: f32, p0: f32, p1: f32, p2: f32, p3: f32, p4: f32, p5: f32, p6: f32, p7: f32, v: V8) {
    if (!live) { return; }
    out[at] = out[at] * a + p0 * v.v0 + p1 * v.v1 + p2 * v.v2 + p3 * v.v3
                          + p4 * v.v4 + p5 * v.v5 + p6 * v.v6 + p7 * v.v7;
}

// Four rows (their out bases, which exist) at vec4 c: o·alpha + Σ p·v.
fn pv4(base: vec4<u32>, live: vec4<bool>, c: u32, a: vec4<f32>, p: P4, v: V8) {
    pv_row(live.x, base.x + c, a.x, p.p0.x, p.p1.x, p.p2.x, p.p3.x, p.p4.x, p.p5.x, p.p6.x, p.p7.x, v);
    pv_row(live.y, base.y + c, a.y, p.p0.y, p.p1.y, p.p2.y, p.p3.y, p.p4.y, p.p5.y, p.p6.y, p.p7.y, v);
    pv_row(live.z, base.z + c, a.z, p.p0.z, p.p1.z, p.p2.z, p.p3.z, p.p4.z, p.p5.z, p.p6.z, p.p7.z, v);
    pv_row(live.w, base.w + c, a.w, p.p0.w, p.p1.w, p.p2.w, p.p3.w, p.p4.w, p.p5.w, p.p6.w, p.p7.w, v);
}

// A lane's running max and sum per row.
struct Run { m: Val8, l: Val8 }

// The tile's 8 keys from j0 (lane i loads key j0 + i) folded into the lane's rows.
fn wide_tile(own: bool, j0: u32, st: Run, rw: Rows, rf: RowFlags, lane: u32, kvh: u32, n_view: u32) -> Run {
    let key = lane_key(own, j0 + lane, kvh, n_view);
    let koff = select(p.k_off, own_k_off(), own) + key.x;
    let voff = select(p.v_off, own_v_off(), own) + key.x;
    let pr = min(key.y, p.rope_rows - 1u) * chunks();
    var s = Tile8();
    for (var c = 0u; c < HC; c++) {
        let x = lane_load(own, true, koff + c);
        let y = lane_load(own, true, koff + HC + c);
        let cs = rope[pr + c];
        let sn = rope[pr + HC + c];
        let ka = x * cs - y * sn;
        let kb = y * cs + x * sn;
        let qa = q4_at(rw.base_a, rw.rope_a, c);
        let qb = q4_at(rw.base_b, rw.rope_b, c);
        s.s0 = val8_add(s.s0, key_dot(qa, qb, ka, kb, 0u));
        s.s1 = val8_add(s.s1, key_dot(qa, qb, ka, kb, 1u));
        s.s2 = val8_add(s.s2, key_dot(qa, qb, ka, kb, 2u));
        s.s3 = val8_add(s.s3, key_dot(qa, qb, ka, kb, 3u));
        s.s4 = val8_add(s.s4, key_dot(qa, qb, ka, kb, 4u));
        s.s5 = val8_add(s.s5, key_dot(qa, qb, ka, kb, 5u));
        s.s6 = val8_add(s.s6, key_dot(qa, qb, ka, kb, 6u));
        s.s7 = val8_add(s.s7, key_dot(qa, qb, ka, kb, 7u));
    }
    let sc = vec4<f32>(inverseSqrt(f32(p.dh)));
    s = Tile8(Val8(s.s0.a * sc, s.s0.b * sc), Val8(s.s1.a * sc, s.s1.b * sc),
              Val8(s.s2.a * sc, s.s2.b * sc), Val8(s.s3.a * sc, s.s3.b * sc),
              Val8(s.s4.a * sc, s.s4.b * sc), Val8(s.s5.a * sc, s.s5.b * sc),
              Val8(s.s6.a * sc, s.s6.b * sc), Val8(s.s7.a * sc, s.s7.b * sc));
    s = Tile8(key_mask(s.s0, key.z, 0u, rf), key_mask(s.s1, key.z, 1u, rf),
              key_mask(s.s2, key.z, 2u, rf), key_mask(s.s3, key.z, 3u, rf),
              key_mask(s.s4, key.z, 4u, rf), key_mask(s.s5, key.z, 5u, rf),
              key_mask(s.s6, key.z, 6u, rf), key_mask(s.s7, key.z, 7u, rf));
    let sm = lane_softmax(st.m, st.l, s);
    let pa = P4(sm.p.s0.a, sm.p.s1.a, sm.p.s2.a, sm.p.s3.a, sm.p.s4.a, sm.p.s5.a, sm.p.s6.a, sm.p.s7.a);
    let pb = P4(sm.p.s0.b, sm.p.s1.b, sm.p.s2.b, sm.p.s3.b, sm.p.s4.b, sm.p.s5.b, sm.p.s6.b, sm.p.s7.b);
    for (var c = 0u; c < 2u * HC; c++) {
        let x = lane_load(own, true, voff + c);
        let v = V8(b4(x, 0u), b4(x, 1u), b4(x, 2u), b4(x, 3u), b4(x, 4u), b4(x, 5u), b4(x, 6u), b4(x, 7u));
        pv4(rw.base_a, rw.live_a, c, sm.alpha.a, pa, v);
        pv4(rw.base_b, rw.live_b, c, sm.alpha.b, pb, v);
    }
    return Run(sm.m, sm.l);
}

// Row r of the KV head: its output over its sum, its log-sum-exp (NEG_INF
// for an invalid query, whose output is zeros).
fn wide_put(w: WideRow, r: u32, kvh: u32, m: f32, l: f32) {
    if (!w.live) { return; }
    let g = group_size();
    let inv = select(0.0, 1.0 / l, w.ok && l > 0.0);
    for (var c = 0u; c < 2u * HC; c++) { out[w.base + c] *= inv; }
    lse[(r / g) * p.nh + kvh * g + r % g] = select(NEG_INF, m + log(l), w.ok);
}

fn wide_zero(w: WideRow) {
    if (!w.live) { return; }
    for (var c = 0u; c < 2u * HC; c++) { out[w.base + c] = vec4<f32>(0.0); }
}

@compute @workgroup_size(8)
fn attention_sg_lane_wide(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let kvh = wg.y;
    let n_view = view_len[0];
    let r0 = wg.x * LANE_ROWS + 8u * lane;
    let w0 = wide_row(r0, kvh, n_view);
    let w1 = wide_row(r0 + 1u, kvh, n_view);
    let w2 = wide_row(r0 + 2u, kvh, n_view);
    let w3 = wide_row(r0 + 3u, kvh, n_view);
    let w4 = wide_row(r0 + 4u, kvh, n_view);
    let w5 = wide_row(r0 + 5u, kvh, n_view);
    let w6 = wide_row(r0 + 6u, kvh, n_view);
    let w7 = wide_row(r0 + 7u, kvh, n_view);
    let rw = Rows(vec4(w0.base, w1.base, w2.base, w3.base), vec4(w4.base, w5.base, w6.base, w7.base),
                  vec4(w0.pr, w1.pr, w2.pr, w3.pr), vec4(w4.pr, w5.pr, w6.pr, w7.pr),
                  vec4(w0.live, w1.live, w2.live, w3.live), vec4(w4.live, w5.live, w6.live, w7.live));
    let rf = RowFlags(vec4(w0.ok, w1.ok, w2.ok, w3.ok), vec4(w4.ok, w5.ok, w6.ok, w7.ok),
                      vec4(w0.state, w1.state, w2.state, w3.state),
                      vec4(w4.state, w5.state, w6.state, w7.state));
    wide_zero(w0); wide_zero(w1); wide_zero(w2); wide_zero(w3);
    wide_zero(w4); wide_zero(w5); wide_zero(w6); wide_zero(w7);
    let n = Val8(vec4<f32>(NEG_INF), vec4<f32>(NEG_INF));
    var st = Run(n, Val8(vec4<f32>(0.0), vec4<f32>(0.0)));
    for (var j0 = 0u; j0 < n_view; j0 += 8u) {
        st = wide_tile(false, j0, st, rw, rf, lane, kvh, n_view);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += 8u) {
        st = wide_tile(true, j0, st, rw, rf, lane, kvh, n_view);
    }
    wide_put(w0, r0, kvh, st.m.a.x, st.l.a.x);
    wide_put(w1, r0 + 1u, kvh, st.m.a.y, st.l.a.y);
    wide_put(w2, r0 + 2u, kvh, st.m.a.z, st.l.a.z);
    wide_put(w3, r0 + 3u, kvh, st.m.a.w, st.l.a.w);
    wide_put(w4, r0 + 4u, kvh, st.m.b.x, st.l.b.x);
    wide_put(w5, r0 + 5u, kvh, st.m.b.y, st.l.b.y);
    wide_put(w6, r0 + 6u, kvh, st.m.b.z, st.l.b.z);
    wide_put(w7, r0 + 7u, kvh, st.m.b.w, st.l.b.w);
}
