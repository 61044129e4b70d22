// Attention over a read view, subgroup version with one softmax per lane:
// the `attention_sg_lane` entry, appended to attention_common.wgsl (what it
// computes, the bindings), attention_sg.wgsl (why lavapipe wants this shape),
// lane.wgsl, lane_softmax.wgsl, attention_lane_key.wgsl,
// attention_lane_core.wgsl (head dims up to 64; the host sends it those up to
// 32), attention_lane_bcast.wgsl and attention_lane_rows.wgsl (the rows a
// lane owns), and followed by attention_lane_core_out.wgsl (the pass, the
// outputs, head_store). attention_sg_lane_wide.wgsl runs larger head dims.
//
// One workgroup of 8 invocations — one subgroup — per (64 query rows, KV
// head): lane i owns rows 8i…8i+7, their roped queries, their running max,
// sum and output, all in registers. Per tile of 8 keys lane i loads key
// j0 + i (K roped, V) — the only loads in the key loop, each value loaded by
// one lane and feeding 64 rows — and the tile's 8 keys reach every lane by
// subgroupBroadcast, so each lane runs a plain online softmax over its rows:
// no barrier, no workgroup memory, no cross-lane reduction (llvmpipe runs
// those as per-lane loops). Per tile a row takes one max over the tile's 8
// scores, one rescale and 8 exps.

// The eight rows' scores against lane i's key (see scores_at).
fn lane_scores(q: Lane8, k: Head, i: u32, flags: u32, rf: RowFlags) -> Val8 {
    return scores_at(q, b_head(k, i), b1(flags, i), rf);
}

// o·a + p·(lane i's V), per row.
fn lane_pv(o: Lane8, a: Val8, p: Val8, v: Head, i: u32) -> Lane8 {
    return pv_at(o, a, p, b_head(v, i));
}

// The tile's 8 keys from j0 (lane i loads key j0 + i) folded into the lane's rows.
fn key_tile(own: bool, j0: u32, st: Lane, q: Lane8, rf: RowFlags, lane: u32, kvh: u32, n_view: u32) -> Lane {
    let key = key_row(own, j0 + lane, kvh, n_view);
    let k = key.k;
    let v = key.v;
    let s0 = lane_scores(q, k, 0u, key.f, rf);
    let s1 = lane_scores(q, k, 1u, key.f, rf);
    let s2 = lane_scores(q, k, 2u, key.f, rf);
    let s3 = lane_scores(q, k, 3u, key.f, rf);
    let s4 = lane_scores(q, k, 4u, key.f, rf);
    let s5 = lane_scores(q, k, 5u, key.f, rf);
    let s6 = lane_scores(q, k, 6u, key.f, rf);
    let s7 = lane_scores(q, k, 7u, key.f, rf);
    let sm = lane_softmax(st.m, st.l, Tile8(s0, s1, s2, s3, s4, s5, s6, s7));
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = lane_pv(st.o, sm.alpha, sm.p.s0, v, 0u);
    o = lane_pv(o, one, sm.p.s1, v, 1u);
    o = lane_pv(o, one, sm.p.s2, v, 2u);
    o = lane_pv(o, one, sm.p.s3, v, 3u);
    o = lane_pv(o, one, sm.p.s4, v, 4u);
    o = lane_pv(o, one, sm.p.s5, v, 5u);
    o = lane_pv(o, one, sm.p.s6, v, 6u);
    o = lane_pv(o, one, sm.p.s7, v, 7u);
    return Lane(sm.m, sm.l, o);
}

@compute @workgroup_size(8)
fn attention_sg_lane(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    lane_attention(lane, wg);
}
