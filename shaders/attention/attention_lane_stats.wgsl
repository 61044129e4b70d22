// Attention statistics ā, one lane per 8 keys, without subgroups (head dims
// up to 32): the stats_rows8 of attention_sg_lane_stats.wgsl with every lane
// loading every query row of a step itself (their addresses are the same in
// every lane) instead of receiving them by broadcast, and its entry
// `attention_stats_lane`. Appended to attention_common.wgsl,
// lane_softmax.wgsl, attention_lane_key.wgsl, attention_lane_core.wgsl,
// attention_lane_stats_keys.wgsl and attention_lane_stats_body.wgsl.

// Rows r0…r0+7 against the lane's keys, every lane loading each row (rows
// past the end are invalid queries: they add nothing).
fn stats_rows8(lk: LaneKeys, r0: u32, lane: u32, kvh: u32, n_view: u32) -> Val8 {
    var t = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    for (var i = 0u; i < 8u; i++) {
        let row = stats_row_in(r0 + i, kvh, n_view);
        t = val8_add(t, stats_row_at(lk.k, lk.f, row.q, row.m, row.f));
    }
    return t;
}

@compute @workgroup_size(8)
fn attention_stats_lane(
    @builtin(local_invocation_index) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    stats_lane_body(lane, wg);
}
