// Attention statistics ā, one lane per 8 keys, for head dims up to 64 (the host's: up to 32): the
// rows step (stats_rows8) of the `attention_stats_lane` entry, appended to
// attention_common.wgsl (what ā is, the bindings), attention_sg.wgsl,
// lane.wgsl, lane_softmax.wgsl, attention_lane_key.wgsl,
// attention_lane_core.wgsl, attention_lane_bcast.wgsl and
// attention_lane_stats_keys.wgsl, and followed by
// attention_lane_stats_body.wgsl and attention_sg_lane_stats_entry.wgsl. Run after the attention
// with the same inputs: it needs that pass's lse.
//
// Key-major, as `attention_stats_sg`: one workgroup of 8 invocations — one
// subgroup — per tile of 64 keys, all view entries (the first p.view_tiles
// workgroups; those past the view's length do nothing) or all own tokens
// (the rest); one workgroup owns each key, so no atomics. Lane i owns keys
// 8i…8i+7 of the tile, roped, in registers, per KV head. It loops over the
// head's query rows 8 at a time: lane i loads row i (query and lse) and the
// rows reach every lane by subgroupBroadcast; each lane adds
// exp(s − lse) of the 8 rows to its 8 keys' sums. No barrier, no workgroup
// memory, no cross-lane reduction.

// Lane i's row's exp(s − lse) against the lane's 8 keys (see stats_row_at).
fn stats_row(keys: Keys8, kf: KeyFlags, row: Head, lse_r: f32, rflags: u32, i: u32) -> Val8 {
    return stats_row_at(keys, kf, b_head(row, i), b4(vec4<f32>(lse_r), i).x, b1(rflags, i));
}

// Rows r0…r0+7 against the lane's keys: lane i loads row r0 + i, and the
// rows reach every lane by broadcast.
fn stats_rows8(lk: LaneKeys, r0: u32, lane: u32, kvh: u32, n_view: u32) -> Val8 {
    let row = stats_row_in(r0 + lane, kvh, n_view);
    var t = stats_row(lk.k, lk.f, row.q, row.m, row.f, 0u);
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 1u));
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 2u));
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 3u));
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 4u));
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 5u));
    t = val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 6u));
    return val8_add(t, stats_row(lk.k, lk.f, row.q, row.m, row.f, 7u));
}
