// The `mha_lane` entry without subgroups (CPU adapters that have none:
// llvmpipe through GL): appended to mha_vec4.wgsl, mha.wgsl,
// lane_softmax.wgsl and mha_lane.wgsl. Every lane loads every key of a tile
// itself instead of receiving it by broadcast; the addresses are the same in
// every lane (a CPU adapter runs the lanes as one SIMD program).

// The tile of keys j0…j0+7 of segment s (`lane` unused: the signature is
// mha_lane_sg.wgsl's).
fn mha_tile(j0: u32, st: MhaLane, q8: Q8, lane: u32, s: u32, hd: u32) -> MhaLane {
    let k0 = key_val(j0, s, hd);
    let k1 = key_val(j0 + 1u, s, hd);
    let k2 = key_val(j0 + 2u, s, hd);
    let k3 = key_val(j0 + 3u, s, hd);
    let k4 = key_val(j0 + 4u, s, hd);
    let k5 = key_val(j0 + 5u, s, hd);
    let k6 = key_val(j0 + 6u, s, hd);
    let k7 = key_val(j0 + 7u, s, hd);
    let sm = lane_softmax(st.m, st.l, Tile8(
        scores_of(q8, k0.key, k0.ok != 0u), scores_of(q8, k1.key, k1.ok != 0u),
        scores_of(q8, k2.key, k2.ok != 0u), scores_of(q8, k3.key, k3.ok != 0u),
        scores_of(q8, k4.key, k4.ok != 0u), scores_of(q8, k5.key, k5.ok != 0u),
        scores_of(q8, k6.key, k6.ok != 0u), scores_of(q8, k7.key, k7.ok != 0u)));
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = pv_of(st.o, sm.alpha, sm.p.s0, k0.val);
    o = pv_of(o, one, sm.p.s1, k1.val);
    o = pv_of(o, one, sm.p.s2, k2.val);
    o = pv_of(o, one, sm.p.s3, k3.val);
    o = pv_of(o, one, sm.p.s4, k4.val);
    o = pv_of(o, one, sm.p.s5, k5.val);
    o = pv_of(o, one, sm.p.s6, k6.val);
    o = pv_of(o, one, sm.p.s7, k7.val);
    return MhaLane(sm.m, sm.l, o);
}

@compute @workgroup_size(8)
fn mha_lane(
    @builtin(local_invocation_index) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    mha_lane_body(lane, wg);
}
