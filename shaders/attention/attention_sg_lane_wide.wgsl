// Attention over a read view, one softmax per lane, for head dims over 32
// (up to 256): the `attention_sg_lane_wide` entry, appended to
// attention_common.wgsl, attention_sg.wgsl, lane.wgsl, attention_lane_key.wgsl,
// attention_lane_wide_core.wgsl and lane_wide.wgsl (the P·V).
//
// The shape of attention_sg_lane.wgsl — one subgroup per (64 query rows, KV
// head), lane i owning rows 8i…8i+7 and their online softmax, the keys
// reaching every lane by subgroupBroadcast — except that nothing of a row's
// head vector stays in registers. The head is walked a vec4 at a time in a
// loop, the query read from q and roped as it is read, the running output
// kept in the row's own place in `out`; tiles are 32 keys (lane i loads keys
// j0 + i, + 8, + 16 and + 24), so each query vec4 read and each output vec4
// written serves 32 keys. Held whole in registers (8 rows × 64 vec4s of
// query and output at dh 256) the head leaves LLVM minutes of compiling for
// a body that spills anyway, and private arrays indexed in a loop are worse.

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;
// The scores s/sqrt(dh) (NEG_INF where masked) for the statistics pass
// (attention_stats_stored.wgsl), when p.s_rows > 0: column col (view entry
// i at col i, own token j at s_own + j) from col·s_rows on, a row (query,
// head) at its lse's index; after the last column (at s_lse) the rows' lse.
// A tiny dummy when nothing is stored.
@group(0) @binding(11) var<storage, read_write> s_out: array<f32>;

// A lane's 8 rows: where each one's query and output start in q and out
// (vec4s), its rope row, whether it exists (writes go only there).
// Its lse's index (the q/out base over the vec4s of a head): where the
// stored scores keep its row.
struct Rows { base_a: vec4<u32>, base_b: vec4<u32>, rope_a: vec4<u32>, rope_b: vec4<u32>,
              live_a: vec4<bool>, live_b: vec4<bool>, li_a: vec4<u32>, li_b: vec4<u32> }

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

// Scores scaled by 1/sqrt(dh), masked where a row may not see the key.
fn tile_fix(s: Tile8, flags: u32, rf: RowFlags) -> Tile8 {
    let c = vec4<f32>(inverseSqrt(f32(p.dh)));
    let sc = Val8(c, c);
    return Tile8(key_mask(val8_mul(s.s0, sc), flags, 0u, rf), key_mask(val8_mul(s.s1, sc), flags, 1u, rf),
                 key_mask(val8_mul(s.s2, sc), flags, 2u, rf), key_mask(val8_mul(s.s3, sc), flags, 3u, rf),
                 key_mask(val8_mul(s.s4, sc), flags, 4u, rf), key_mask(val8_mul(s.s5, sc), flags, 5u, rf),
                 key_mask(val8_mul(s.s6, sc), flags, 6u, rf), key_mask(val8_mul(s.s7, sc), flags, 7u, rf));
}

// The lane's live rows' scores against key col, each at col·s_rows plus
// its lse's index: column-major, so that the statistics pass streams a
// column against lse.
fn store_key(x: Val8, rw: Rows, col: u32) {
    let at = col * p.s_rows;
    if (rw.live_a.x) { s_out[at + rw.li_a.x] = x.a.x; }
    if (rw.live_a.y) { s_out[at + rw.li_a.y] = x.a.y; }
    if (rw.live_a.z) { s_out[at + rw.li_a.z] = x.a.z; }
    if (rw.live_a.w) { s_out[at + rw.li_a.w] = x.a.w; }
    if (rw.live_b.x) { s_out[at + rw.li_b.x] = x.b.x; }
    if (rw.live_b.y) { s_out[at + rw.li_b.y] = x.b.y; }
    if (rw.live_b.z) { s_out[at + rw.li_b.z] = x.b.z; }
    if (rw.live_b.w) { s_out[at + rw.li_b.w] = x.b.w; }
}

// The lane's rows' scores against the tile's 8 keys (columns col…col+7),
// when p.s_rows asks for them.
fn store_tile(s: Tile8, rw: Rows, col: u32) {
    if (p.s_rows == 0u) { return; }
    store_key(s.s0, rw, col);
    store_key(s.s1, rw, col + 1u);
    store_key(s.s2, rw, col + 2u);
    store_key(s.s3, rw, col + 3u);
    store_key(s.s4, rw, col + 4u);
    store_key(s.s5, rw, col + 5u);
    store_key(s.s6, rw, col + 6u);
    store_key(s.s7, rw, col + 7u);
}

// The 32 keys from j0 (lane i loads keys j0 + i, + 8, + 16 and + 24)
// folded into the lane's rows: each query vec4 read serves 32 keys, each
// output vec4 is read and written once a tile (at the π0.5 prefill on
// lavapipe, alternating runs: 856 / 1218 ms, against 1890 / 1421 ms with
// 16-key tiles).
fn wide_tile(own: bool, j0: u32, st: Run, rw: Rows, rf: RowFlags, lane: u32, kvh: u32, n_view: u32) -> Run {
    let k0 = key_ref(own, j0 + lane, kvh, n_view);
    let k1 = key_ref(own, j0 + 8u + lane, kvh, n_view);
    let k2 = key_ref(own, j0 + 16u + lane, kvh, n_view);
    let k3 = key_ref(own, j0 + 24u + lane, kvh, n_view);
    var s0 = Tile8();
    var s1 = Tile8();
    var s2 = Tile8();
    var s3 = Tile8();
    for (var c = 0u; c < HC; c++) {
        let qa = q4_at(rw.base_a, rw.rope_a, c);
        let qb = q4_at(rw.base_b, rw.rope_b, c);
        s0 = tile_add(s0, qa, qb, k_at(own, k0, c));
        s1 = tile_add(s1, qa, qb, k_at(own, k1, c));
        s2 = tile_add(s2, qa, qb, k_at(own, k2, c));
        s3 = tile_add(s3, qa, qb, k_at(own, k3, c));
    }
    let t0 = tile_fix(s0, k0.flags, rf);
    let t1 = tile_fix(s1, k1.flags, rf);
    let t2 = tile_fix(s2, k2.flags, rf);
    let t3 = tile_fix(s3, k3.flags, rf);
    let col = select(0u, p.s_own, own) + j0;
    store_tile(t0, rw, col);
    store_tile(t1, rw, col + 8u);
    store_tile(t2, rw, col + 16u);
    store_tile(t3, rw, col + 24u);
    let f0 = lane_softmax(st.m, st.l, t0);
    let f1 = lane_softmax(f0.m, f0.l, t1);
    let f2 = lane_softmax(f1.m, f1.l, t2);
    let f3 = lane_softmax(f2.m, f2.l, t3);
    // Every group's probabilities (and the outputs so far) rescaled to the last max.
    let a2 = val8_mul(f2.alpha, f3.alpha);
    let a1 = val8_mul(f1.alpha, a2);
    let alpha = val8_mul(f0.alpha, a1);
    let p0 = p_rows(tile_mul(f0.p, a1));
    let p1 = p_rows(tile_mul(f1.p, a2));
    let p2 = p_rows(tile_mul(f2.p, f3.alpha));
    let p3 = p_rows(f3.p);
    for (var c = 0u; c < 2u * HC; c++) {
        pv_fold(rw.base_a, rw.base_b, rw.live_a, rw.live_b, c, alpha, v_cast(lane_load(own, true, k0.v + c)), v_cast(lane_load(own, true, k1.v + c)),
                v_cast(lane_load(own, true, k2.v + c)), v_cast(lane_load(own, true, k3.v + c)), p0, p1, p2, p3);
    }
    return Run(f3.m, f3.l);
}

// Row r of the KV head: its output over its sum, its log-sum-exp (NEG_INF
// for an invalid query, whose output is zeros).
fn wide_put(w: WideRow, r: u32, kvh: u32, m: f32, l: f32) {
    if (!w.live) { return; }
    let g = group_size();
    let inv = select(0.0, 1.0 / l, w.ok && l > 0.0);
    for (var c = 0u; c < 2u * HC; c++) { out[w.base + c] *= inv; }
    let li = (r / g) * p.nh + kvh * g + r % g;
    let v = select(NEG_INF, m + log(l), w.ok);
    lse[li] = v;
    // The stored scores' last column: the lse, beside the rows it divides.
    if (p.s_rows > 0u) { s_out[p.s_lse + li] = v; }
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
                  vec4(w0.live, w1.live, w2.live, w3.live), vec4(w4.live, w5.live, w6.live, w7.live),
                  vec4(w0.base, w1.base, w2.base, w3.base) / chunks(),
                  vec4(w4.base, w5.base, w6.base, w7.base) / chunks());
    let rf = RowFlags(vec4(w0.ok, w1.ok, w2.ok, w3.ok), vec4(w4.ok, w5.ok, w6.ok, w7.ok),
                      vec4(w0.state, w1.state, w2.state, w3.state),
                      vec4(w4.state, w5.state, w6.state, w7.state));
    wide_zero(w0); wide_zero(w1); wide_zero(w2); wide_zero(w3);
    wide_zero(w4); wide_zero(w5); wide_zero(w6); wide_zero(w7);
    let n = Val8(vec4<f32>(NEG_INF), vec4<f32>(NEG_INF));
    var st = Run(n, Val8(vec4<f32>(0.0), vec4<f32>(0.0)));
    for (var j0 = 0u; j0 < n_view; j0 += 32u) {
        st = wide_tile(false, j0, st, rw, rf, lane, kvh, n_view);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += 32u) {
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
