// Attention statistics ā (SPEC §3): the attention_stats entry point,
// appended to attention_common.wgsl (which describes it). Run after
// `attention` with the same inputs: it needs that pass's lse.
//
// Version: one workgroup per (tile of 64 keys); it loops over every KV head
// and every tile of 8 query rows, recomputes the 8×64 scores as `attention`
// does, and each invocation sums the probabilities its key received. One
// workgroup owns each key, so the final `+=` needs no atomics.

@group(0) @binding(8) var<storage, read_write> a_sum: array<f32>;
@group(0) @binding(9) var<storage, read> lse_in: array<f32>;

@compute @workgroup_size(64)
fn attention_stats(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    if (lid == 0u) { n_view_shared = view_len[0]; }
    let n_view = workgroupUniformLoad(&n_view_shared);
    let n_keys = n_view + p.nq;
    let j = wg.x * BK + lid;
    let g = group_size();
    let row_tiles = (p.nq * g + BR - 1u) / BR;
    var total = 0.0;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let key = resolve_key(j, kvh, n_view);
        for (var t = 0u; t < row_tiles; t++) {
            let row0 = t * BR;
            load_rows(lid, row0, kvh, n_view);
            workgroupBarrier();
            let s = key_scores(key, j, n_view);
            for (var r = 0u; r < BR; r++) {
                let qi = row_q[r];
                if (qi != INVALID && s[r] > NEG_INF) {
                    let h = kvh * g + (row0 + r) % g;
                    total += exp(s[r] - lse_in[qi * p.nh + h]);
                }
            }
            workgroupBarrier();   // before the next rows overwrite qs
        }
    }
    if (j < n_view) {
        a_sum[p.a_off + j] += total;
    } else if (j < n_keys) {
        a_sum[p.own_a_off + (j - n_view)] += total;
    }
}
