// Attention statistics ā from the scores the attention pass stored
// (attention_sg_lane_wide.wgsl with p.s_rows > 0): for every key column,
//   a_sum[at(k)] += Σ_{KV heads, rows} exp(s(row, k) − lse[row])
// — the sum attention_stats_lane computes, without computing the scores
// again (see attention_common.wgsl for what ā is). A score is
// s/sqrt(dh), NEG_INF where the row may not see the key; a row whose lse is
// NEG_INF is an invalid query and adds nothing.
//
// One invocation per column: view entries 0…n_view−1 at columns 0…, own
// tokens at own_col…; each column belongs to one invocation, so no atomics,
// and each reads its rows in order (the columns are stored column-major,
// a row — a query and a head — at its lse's index).
// Columns past the view's length (up to own_col) hold nothing this call
// wrote and are skipped.

struct StoredParams {
    rows: u32,      // rows per column: nq × nh rounded up to 4
    cols: u32,      // columns
    own_col: u32,   // column of own token 0
    nq: u32,
    nh: u32,
    a_off: u32,     // a_sum element of view entry 0
    own_a_off: u32, // a_sum element of own token 0
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: StoredParams;
@group(0) @binding(1) var<storage, read> view_len: array<u32>;
@group(0) @binding(2) var<storage, read> lse: array<f32>;
@group(0) @binding(3) var<storage, read> scores: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> a_sum: array<f32>;

// lse[i], or NEG_INF past the last row (the padding of a column).
fn lse_or(i: u32, n: u32) -> f32 {
    return select(-3.0e38, lse[min(i, n - 1u)], i < n);
}

@compute @workgroup_size(64)
fn attention_stats_stored(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    if (col >= p.cols) { return; }
    var j = col;
    var at = p.a_off + j;
    var n = view_len[0];
    if (col >= p.own_col) {
        j = col - p.own_col;
        at = p.own_a_off + j;
        n = p.nq;
    }
    if (j >= n) { return; }
    // A row per (query, head), at its lse's index: the column streams
    // against lse, 4 rows a step.
    let rows = p.nq * p.nh;
    let at_s = col * p.rows / 4u;
    var acc = vec4<f32>(0.0);
    for (var i = 0u; i < rows; i += 4u) {
        let m = vec4(lse_or(i, rows), lse_or(i + 1u, rows), lse_or(i + 2u, rows), lse_or(i + 3u, rows));
        acc += select(vec4<f32>(0.0), exp(scores[at_s + i / 4u] - m), m > vec4<f32>(-1.0e38));
    }
    a_sum[at] += acc.x + acc.y + acc.z + acc.w;
}
