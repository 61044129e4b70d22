// Attention statistics ā, one lane per 8 keys, for head dims up to 64 (the host's: up to 32): the
// stats_tile of the `attention_stats_lane` entry, appended to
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

fn stats_tile(own: bool, j0: u32, lane: u32, n_view: u32) -> Val8 {
    let n_rows = p.nq * group_size();
    var total = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    let jl = j0 + 8u * lane;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let lk = stats_keys(own, jl, kvh, n_view);
        let keys = lk.k;
        let kf = lk.f;
        for (var r0 = 0u; r0 < n_rows; r0 += 8u) {
            let row = stats_row_in(r0 + lane, kvh, n_view);
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 0u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 1u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 2u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 3u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 4u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 5u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 6u));
            total = val8_add(total, stats_row(keys, kf, row.q, row.m, row.f, 7u));
        }
    }
    return total;
}
