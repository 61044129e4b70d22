// The `lane` version's keys for attention_backward_lane.wgsl, without
// subgroups: every lane loads every key (the same addresses in every lane).
// A CPU adapter loads per lane all the same (llvmpipe: a scalar loop): where
// subgroups have 8 lanes, attention_backward_sg_lane.wgsl loads each key once.

// The n keys of the view (own = false) or the own tokens folded into the
// lane's dQ sums (`lane` is unused: the signature is the sg-lane version's).
fn dq_keys(own: bool, n: u32, lane: u32, kvh: u32, n_view: u32, rows: LaneRows, ga: Grad4,
           gb: Grad4, acc: Lane8, scale: f32) -> Lane8 {
    var a = acc;
    for (var j = 0u; j < n; j++) {
        let key = key_row(own, j, kvh, n_view);
        a = dq_fold(key.k, key.v, key.f, rows.q, rows.rf, ga, gb, a, scale);
    }
    return a;
}
