// Attention statistics ā, one lane per 8 keys, without subgroups (head dims
// up to 32): the stats_tile of attention_sg_lane_stats.wgsl with every lane
// loading every query row of a step itself (their addresses are the same in
// every lane) instead of receiving them by broadcast, and its entry
// `attention_stats_lane`. Appended to attention_common.wgsl,
// lane_softmax.wgsl, attention_lane_key.wgsl, attention_lane_core.wgsl,
// attention_lane_stats_keys.wgsl and attention_lane_stats_body.wgsl.

fn stats_tile(own: bool, j0: u32, lane: u32, n_view: u32) -> Val8 {
    let n_rows = p.nq * group_size();
    var total = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    let jl = j0 + 8u * lane;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let lk = stats_keys(own, jl, kvh, n_view);
        for (var r = 0u; r < n_rows; r++) {
            let row = stats_row_in(r, kvh, n_view);
            total = val8_add(total, stats_row_at(lk.k, lk.f, row.q, row.m, row.f));
        }
    }
    return total;
}

@compute @workgroup_size(8)
fn attention_stats_lane(
    @builtin(local_invocation_index) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    stats_lane_body(lane, wg);
}
