// The body of every one-lane-per-8-keys statistics entry
// (`attention_stats_lane`): appended after the files that define stats_tile,
// the lane's 8 keys' sums over a tile's rows (attention_lane_stats_keys.wgsl
// with attention_sg_lane_stats.wgsl or attention_lane_stats.wgsl for head
// dims up to 32, attention_sg_lane_wide_stats.wgsl above); the entry itself follows
// (attention_sg_lane_stats_entry.wgsl, or in attention_lane_stats.wgsl). One
// workgroup per 64 keys: view tiles first (p.view_tiles of them; those past
// the view's length return at once), then own-token tiles. WGSL lets
// stats_tile, above, read lse_in declared here.

@group(0) @binding(8) var<storage, read_write> a_sum: array<f32>;
@group(0) @binding(9) var<storage, read> lse_in: array<f32>;

// Keys per workgroup: 8 lanes × 8 keys (the host's KEY_TILE).
const STATS_KEYS: u32 = 64u;

fn stats_put(at: u32, j: u32, n: u32, v: f32) {
    if (j < n) { a_sum[at + j] += v; }
}

fn stats_lane_body(lane: u32, wg: vec3<u32>) {
    resolve_offsets();
    let n_view = view_len[0];
    var own = false;
    var j0 = wg.x * STATS_KEYS;
    var at = p.a_off;
    var n = n_view;
    if (wg.x >= p.view_tiles) {
        own = true;
        j0 = (wg.x - p.view_tiles) * STATS_KEYS;
        at = p.own_a_off;
        n = p.nq;
    }
    if (j0 >= n) { return; }
    var t: Val8;
    if (own) { t = stats_tile(true, j0, lane, n_view); } else { t = stats_tile(false, j0, lane, n_view); }
    let jl = j0 + 8u * lane;
    stats_put(at, jl, n, t.a.x);
    stats_put(at, jl + 1u, n, t.a.y);
    stats_put(at, jl + 2u, n, t.a.z);
    stats_put(at, jl + 3u, n, t.a.w);
    stats_put(at, jl + 4u, n, t.b.x);
    stats_put(at, jl + 5u, n, t.b.y);
    stats_put(at, jl + 6u, n, t.b.z);
    stats_put(at, jl + 7u, n, t.b.w);
}
