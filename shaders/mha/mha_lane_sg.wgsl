// The `mha_lane` entry where subgroups are exactly 8 lanes (lavapipe):
// appended to mha_vec4.wgsl, mha.wgsl, lane.wgsl, lane_softmax.wgsl and
// mha_lane.wgsl. Per tile of 8 keys lane i loads key j0 + i, and every lane
// receives the tile by subgroupBroadcast.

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

// The tile of keys j0…j0+7 of segment s (lane i loads key j0 + i).
fn mha_tile(j0: u32, st: MhaLane, q8: Q8, lane: u32, s: u32, hd: u32) -> MhaLane {
    let kv = key_val(j0 + lane, s, hd);
    var t = Tile8();
    t.s0 = scores_of(q8, h8_bcast(kv.key, 0u), b1(kv.ok, 0u) != 0u);
    t.s1 = scores_of(q8, h8_bcast(kv.key, 1u), b1(kv.ok, 1u) != 0u);
    t.s2 = scores_of(q8, h8_bcast(kv.key, 2u), b1(kv.ok, 2u) != 0u);
    t.s3 = scores_of(q8, h8_bcast(kv.key, 3u), b1(kv.ok, 3u) != 0u);
    t.s4 = scores_of(q8, h8_bcast(kv.key, 4u), b1(kv.ok, 4u) != 0u);
    t.s5 = scores_of(q8, h8_bcast(kv.key, 5u), b1(kv.ok, 5u) != 0u);
    t.s6 = scores_of(q8, h8_bcast(kv.key, 6u), b1(kv.ok, 6u) != 0u);
    t.s7 = scores_of(q8, h8_bcast(kv.key, 7u), b1(kv.ok, 7u) != 0u);
    let sm = lane_softmax(st.m, st.l, t);
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = pv_of(st.o, sm.alpha, sm.p.s0, h8_bcast(kv.val, 0u));
    o = pv_of(o, one, sm.p.s1, h8_bcast(kv.val, 1u));
    o = pv_of(o, one, sm.p.s2, h8_bcast(kv.val, 2u));
    o = pv_of(o, one, sm.p.s3, h8_bcast(kv.val, 3u));
    o = pv_of(o, one, sm.p.s4, h8_bcast(kv.val, 4u));
    o = pv_of(o, one, sm.p.s5, h8_bcast(kv.val, 5u));
    o = pv_of(o, one, sm.p.s6, h8_bcast(kv.val, 6u));
    o = pv_of(o, one, sm.p.s7, h8_bcast(kv.val, 7u));
    return MhaLane(sm.m, sm.l, o);
}

@compute @workgroup_size(8)
fn mha_lane(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    mha_lane_body(lane, wg);
}
