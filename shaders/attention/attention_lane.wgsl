// Attention over a read view with one softmax per lane, without subgroups:
// the `attention_lane` entry, for CPU adapters that have none (llvmpipe
// through GL). Appended to attention_common.wgsl (what it computes, the
// bindings), lane_softmax.wgsl, attention_lane_key.wgsl,
// attention_lane_core.wgsl and attention_lane_rows.wgsl, and followed by
// attention_lane_core_out.wgsl (the pass, head_store); head dims up to 32.
//
// The layout of attention_sg_lane.wgsl — a workgroup of 8 invocations per
// (64 query rows, KV head), lane i owning rows 8i…8i+7 in registers, tiles
// of 8 keys folded into each row's online softmax — except that every lane
// loads every key of the tile itself instead of receiving it by broadcast.
// The keys' addresses are the same in every lane, so the loads are of
// uniform addresses (a CPU adapter runs the lanes as one SIMD program).
// No barrier and no workgroup memory: the portable version's three barriers
// a tile, its idle lanes (all but dh/4 of 64 in P·V) and its scores in
// workgroup memory made it ~0.6 GFLOP/s on llvmpipe.

// The tile's 8 keys from j0 folded into the lane's rows (every lane loads
// them all: `lane` is unused, the signature is attention_sg_lane.wgsl's).
fn key_tile(own: bool, j0: u32, st: Lane, q: Lane8, rf: RowFlags, lane: u32, kvh: u32, n_view: u32) -> Lane {
    let k0 = key_row(own, j0, kvh, n_view);
    let k1 = key_row(own, j0 + 1u, kvh, n_view);
    let k2 = key_row(own, j0 + 2u, kvh, n_view);
    let k3 = key_row(own, j0 + 3u, kvh, n_view);
    let k4 = key_row(own, j0 + 4u, kvh, n_view);
    let k5 = key_row(own, j0 + 5u, kvh, n_view);
    let k6 = key_row(own, j0 + 6u, kvh, n_view);
    let k7 = key_row(own, j0 + 7u, kvh, n_view);
    let sm = lane_softmax(st.m, st.l, Tile8(
        scores_at(q, k0.k, k0.f, rf), scores_at(q, k1.k, k1.f, rf),
        scores_at(q, k2.k, k2.f, rf), scores_at(q, k3.k, k3.f, rf),
        scores_at(q, k4.k, k4.f, rf), scores_at(q, k5.k, k5.f, rf),
        scores_at(q, k6.k, k6.f, rf), scores_at(q, k7.k, k7.f, rf)));
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = pv_at(st.o, sm.alpha, sm.p.s0, k0.v);
    o = pv_at(o, one, sm.p.s1, k1.v);
    o = pv_at(o, one, sm.p.s2, k2.v);
    o = pv_at(o, one, sm.p.s3, k3.v);
    o = pv_at(o, one, sm.p.s4, k4.v);
    o = pv_at(o, one, sm.p.s5, k5.v);
    o = pv_at(o, one, sm.p.s6, k6.v);
    o = pv_at(o, one, sm.p.s7, k7.v);
    return Lane(sm.m, sm.l, o);
}

@compute @workgroup_size(8)
fn attention_lane(
    @builtin(local_invocation_index) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    lane_attention(lane, wg);
}
