// Attention statistics ā from the scores the attention pass stored
// (attention_sg_lane_wide.wgsl with p.s_rows > 0): for every key column,
//   a_sum[at(k)] += Σ_{rows} exp(s(row, k) − lse[row])
// — the sum attention_stats_lane computes, without computing the scores
// again (see attention_common.wgsl for what ā is). A score is
// s/sqrt(dh), NEG_INF where the row may not see the key; a row whose lse is
// NEG_INF is an invalid query and adds nothing, nor does a padding row
// past nq × nh (never written).
//
// The scores are column-major, a row (a query and a head) at its lse's
// index, the rows' lse after the last column: one invocation per 4
// columns reads a vec4 of 4 rows' lse and a vec4 of each column's scores
// for them (on lavapipe every load is a loop over the lanes, so loads per
// score are what count). View entries 0…n_view−1 are columns 0…, own tokens
// own_col…; each column belongs to one invocation, so no atomics. Columns
// past the view's length (up to own_col) hold nothing this call wrote: their
// sums are not written.

struct StoredParams {
    rows: u32,      // rows per column: nq × nh rounded up to 4
    cols: u32,      // columns (a multiple of 4); the lse column follows
    own_col: u32,   // column of own token 0 (a multiple of 4)
    nq: u32,
    nh: u32,
    a_off: u32,     // a_sum element of view entry 0
    own_a_off: u32, // a_sum element of own token 0
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: StoredParams;
@group(0) @binding(1) var<storage, read> view_len: array<u32>;
@group(0) @binding(2) var<storage, read> scores: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> a_sum: array<f32>;

// exp(s − m) of 4 rows, 0 where a row is no valid query (lse NEG_INF) or
// padding past the last row (`live` false: what it holds was never written).
fn p4(s: vec4<f32>, m: vec4<f32>, live: vec4<bool>) -> vec4<f32> {
    return select(vec4<f32>(0.0), exp(s - m), live & (m > vec4<f32>(-1.0e38)));
}

fn put(at: u32, j: u32, n: u32, v: vec4<f32>) {
    if (j < n) { a_sum[at] += v.x + v.y + v.z + v.w; }
}

@compute @workgroup_size(64)
fn attention_stats_stored(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = 4u * gid.x;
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
    let r4 = p.rows / 4u;
    let s0 = col * r4;
    let at_m = p.cols * r4;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    let n_rows = p.nq * p.nh;
    for (var i = 0u; i < r4; i++) {
        let m = scores[at_m + i];
        let live = vec4<u32>(4u * i) + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(n_rows);
        a0 += p4(scores[s0 + i], m, live);
        a1 += p4(scores[s0 + r4 + i], m, live);
        a2 += p4(scores[s0 + 2u * r4 + i], m, live);
        a3 += p4(scores[s0 + 3u * r4 + i], m, live);
    }
    put(at, j, n, a0);
    put(at + 1u, j + 1u, n, a1);
    put(at + 2u, j + 2u, n, a2);
    put(at + 3u, j + 3u, n, a3);
}
