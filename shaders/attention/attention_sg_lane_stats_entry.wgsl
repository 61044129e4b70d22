// The subgroup modules' statistics entry: appended after
// attention_lane_stats_body.wgsl.

@compute @workgroup_size(8)
fn attention_stats_lane(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    stats_lane_body(lane, wg);
}
