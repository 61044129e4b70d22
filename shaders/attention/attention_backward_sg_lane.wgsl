// The `sg-lane` version's keys for attention_backward_lane.wgsl, for 8-lane
// subgroups (lavapipe; the workgroup is one subgroup, lane = invocation
// index): per tile of 8 keys lane i loads key j0 + i (K roped, V, flags) —
// the only key loads — and every lane receives the tile's keys by
// subgroupBroadcast (attention_lane_bcast.wgsl), as the forward
// attention_sg_lane.wgsl. A lane loads a key in 8 where the `lane` version
// loads all 8 (llvmpipe runs every load as a per-lane scalar loop).

// Lane t's key folded into the lane's dQ sums.
fn dq_bcast(key: KeyRow, t: u32, rows: LaneRows, ga: Grad4, gb: Grad4, acc: Lane8,
            scale: f32) -> Lane8 {
    return dq_fold(b_head(key.k, t), b_head(key.v, t), b1(key.f, t), rows.q, rows.rf, ga, gb, acc,
                   scale);
}

// The n keys of the view (own = false) or the own tokens folded into the
// lane's dQ sums, 8 a tile (keys past n have no flags: they add nothing).
fn dq_keys(own: bool, n: u32, lane: u32, kvh: u32, n_view: u32, rows: LaneRows, ga: Grad4,
           gb: Grad4, acc: Lane8, scale: f32) -> Lane8 {
    var a = acc;
    for (var j0 = 0u; j0 < n; j0 += 8u) {
        let key = key_row(own, j0 + lane, kvh, n_view);
        a = dq_bcast(key, 0u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 1u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 2u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 3u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 4u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 5u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 6u, rows, ga, gb, a, scale);
        a = dq_bcast(key, 7u, rows, ga, gb, a, scale);
    }
    return a;
}
