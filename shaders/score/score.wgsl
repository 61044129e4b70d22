// A consumer's online scores h (SPEC §3), f32 [R, L, P] by ring slot, layer
// and position:
//
//   ema         for every view entry i < count, (slot, pos) = entries[i], and
//               every layer l:
//                 h[slot][l][pos] = ρ·h[slot][l][pos] + (1 − ρ)·a_sum[l][i]·scale
//               (ā = a_sum·scale: the attention kernel's sums of the
//               probabilities entry i received, over heads, queries and flow
//               steps; scale = 1 / their number). Entries outside the view
//               keep their score. View entries are distinct (the select
//               kernel's are), so no two lanes write one score.
//   ema_block   the same update for the valid positions j of one block that
//               was the call's own tokens (the prefill's current block, not in
//               its view): slot = idx[p.index], and for each layer l
//                 h[slot][l][j] = ρ·h[slot][l][j] + (1 − ρ)·a_sum[l][a_offset + j]·scale
//               where valid[slot][j] ≠ 0; invalid positions are unchanged.
//   zero_block  h[slot] = 0 for all layers and positions, slot = idx[p.index]
//               (a new block starts at 0; the slot comes from a buffer so the
//               dispatch is recorded once).
//   clear       h = 0 everywhere.
//
// Bindings (each entry point uses a prefix of them):
//   0 params
//   1 h        f32 [R, L, P]                                   (read-write)
//   2 idx      u32: the view entries as (slot, pos) word pairs (ema), or
//              the word holding the slot (zero_block)         (read)
//   3 count    u32 [≥1]: the view's length                     (read)
//   4 a_sum    f32 [L, a_stride]                                (read)
//   5 scale    f32: scale_buf[p.scale_index] replaces p.scale
//              when p.scale_from_buf is 1                      (read)
//   6 valid    u32 [R, P] (ema_block)                          (read)
// (ema and ema_block are built with an explicit layout of all seven.)
//
// Lanes: one per view entry in ema and per block position in ema_block, each
// looping over the layers (neighbouring lanes read neighbouring a_sum
// words); in zero_block and clear, lanes stride over the scores, a few each.
// A slot or position out of range is skipped.

struct Params {
    ring: u32,
    layers: u32,
    positions: u32,
    capacity: u32,        // ema: entries held; others: words to zero
    a_stride: u32,
    index: u32,           // zero_block: the word of idx holding the slot
    scale_from_buf: u32,
    scale_index: u32,
    rho: f32,
    scale: f32,
    a_offset: u32,        // ema_block: a_sum column of position 0
    _pad: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> h: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read> count: array<u32>;
@group(0) @binding(4) var<storage, read> a_sum: array<f32>;
@group(0) @binding(5) var<storage, read> scale_buf: array<f32>;
@group(0) @binding(6) var<storage, read> valid: array<u32>;

// The lane's flat index over a grid folded onto x and y, and the number of
// lanes (zero_block and clear: each lane takes items g, g + lanes, …).
fn flat(gid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return gid.x + gid.y * groups.x * WG;
}
fn lanes(groups: vec3<u32>) -> u32 {
    return groups.x * groups.y * WG;
}

fn ema_scale() -> f32 {
    if (p.scale_from_buf != 0u) { return scale_buf[p.scale_index]; }
    return p.scale;
}

// One lane per view entry (or block position), looping over the layers:
// the entry is read once and no lane divides.
@compute @workgroup_size(WG)
fn ema(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = flat(gid, groups);
    if (i >= min(count[0], p.capacity)) { return; }
    let slot = idx[2u * i];
    let pos = idx[2u * i + 1u];
    if (slot >= p.ring || pos >= p.positions) { return; }
    let scale = ema_scale();
    for (var l = 0u; l < p.layers; l++) {
        let at = (slot * p.layers + l) * p.positions + pos;
        h[at] = p.rho * h[at] + (1.0 - p.rho) * (a_sum[l * p.a_stride + i] * scale);
    }
}

@compute @workgroup_size(WG)
fn ema_block(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let j = flat(gid, groups);
    let slot = idx[p.index];
    if (j >= p.positions || slot >= p.ring || valid[slot * p.positions + j] == 0u) { return; }
    let scale = ema_scale();
    for (var l = 0u; l < p.layers; l++) {
        let at = (slot * p.layers + l) * p.positions + j;
        h[at] = p.rho * h[at] + (1.0 - p.rho) * (a_sum[l * p.a_stride + p.a_offset + j] * scale);
    }
}

@compute @workgroup_size(WG)
fn zero_block(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let slot = idx[p.index];
    if (slot >= p.ring) { return; }
    for (var g = flat(gid, groups); g < p.capacity; g += lanes(groups)) {
        h[slot * p.capacity + g] = 0.0;
    }
}

@compute @workgroup_size(WG)
fn clear(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    for (var g = flat(gid, groups); g < p.capacity; g += lanes(groups)) {
        h[g] = 0.0;
    }
}
