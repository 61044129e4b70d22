// The one-softmax-per-lane attention's keys and row flags, whatever the head vector's
// layout: appended after lane.wgsl, before attention_lane_core.wgsl or
// attention_lane_wide_core.wgsl.

// A vec4 of kv_own (own), kv_ring (!own && ring) or the rope table.
fn lane_load(own: bool, ring: bool, at: u32) -> vec4<f32> {
    if (own) { return kv_own[at]; }
    if (ring) { return kv_ring[at]; }
    return rope[at];
}

// Key j of a tile of view entries (own = false) or own tokens (own = true):
// (vec4 index of its K row, position, flags as in lane_scores). The V row is
// at the same index with the V offset for the K offset.
fn lane_key(own: bool, j: u32, kvh: u32, n_view: u32) -> vec3<u32> {
    if (!own) {
        if (j >= n_view) { return vec3<u32>(0u); }
        let slot = view[2u * j];
        let tok = view[2u * j + 1u];
        return vec3<u32>(((slot * p.ring_p + tok) * p.nkv + kvh) * chunks(), j, 1u);
    }
    if (j >= p.nq) { return vec3<u32>(0u); }
    let rank = own_rank[j];
    if (rank == INVALID) { return vec3<u32>(0u); }
    return vec3<u32>((j * p.nkv + kvh) * chunks(), n_view + rank, select(1u, 3u, j != 0u));
}

// The attention passes' query rows per workgroup (the host's LANE_ROWS):
// 8 lanes × 8 rows.
const LANE_ROWS: u32 = 64u;

// Which of a lane's 8 rows (0–3 in a, 4–7 in b) are valid queries, which
// is the state token.
struct RowFlags { ok_a: vec4<bool>, ok_b: vec4<bool>, st_a: vec4<bool>, st_b: vec4<bool> }
