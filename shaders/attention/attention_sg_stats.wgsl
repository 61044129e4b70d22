// Attention statistics ā, subgroup version: the `attention_stats_sg` entry,
// appended to attention_common.wgsl and attention_sg.wgsl. Run after
// `attention_sg` with the same inputs: it needs that pass's lse.
//
// One workgroup per tile of 64 keys, each tile all view entries (the first
// p.view_tiles workgroups; those past the view's length do nothing) or all
// own tokens (the rest). It loops over every KV head and every 16 query rows,
// scores them as `attention_sg` does (lane = key) and each invocation sums the
// probabilities its key received. One workgroup owns each key: no atomics.

@group(0) @binding(8) var<storage, read_write> a_sum: array<f32>;
@group(0) @binding(9) var<storage, read> lse_in: array<f32>;

fn stats_tile(own: bool, j0: u32, lid: u32, lane: u32, n_view: u32) -> f32 {
    let g = group_size();
    let n_rows = p.nq * g;
    let row_tiles = (n_rows + SR - 1u) / SR;
    var total = 0.0;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        for (var t = 0u; t < row_tiles; t++) {
            let row0 = t * SR;
            workgroupBarrier();   // the previous rows' readers are done
            let rows = sg_load_rows(lid, row0, kvh, n_view);
            if (lid < SR) {
                let r = row0 + lid;
                var v = 0.0;
                if (r < n_rows) { v = lse_in[(r / g) * p.nh + kvh * g + r % g]; }
                slse[lid] = v;
            }
            workgroupBarrier();
            let key = sg_key(own, j0 + lid, kvh, n_view, rows);
            let s = sg_mask(sg_scores(own, key.x, key.y, lane), key.z);
            let m = share_rows(slse[lane], slse[8u + lane]);
            let e = sg_exp(s, m);
            let t4 = e.a + e.b + e.c + e.d;
            total += t4.x + t4.y + t4.z + t4.w;
        }
    }
    return total;
}

@compute @workgroup_size(64)
fn attention_stats_sg(
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    if (lid == 0u) { sg_n_view = view_len[0]; }
    let n_view = workgroupUniformLoad(&sg_n_view);
    if (wg.x < p.view_tiles) {
        let j0 = wg.x * SK;
        if (j0 >= n_view) { return; }
        let total = stats_tile(false, j0, lid, lane, n_view);
        if (j0 + lid < n_view) { a_sum[p.a_off + j0 + lid] += total; }
    } else {
        let j0 = (wg.x - p.view_tiles) * SK;
        let total = stats_tile(true, j0, lid, lane, n_view);
        if (j0 + lid < p.nq) { a_sum[p.own_a_off + j0 + lid] += total; }
    }
}
