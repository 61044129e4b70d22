// Per-camera top-k read views (SPEC §4), built on the GPU with no readback.
//
// For each historical block b of the view (ring slot s_b, oldest first) and
// each camera c, with u[i] = max over l of h[s_b][l][i]:
//   keep the min(κ_c, valid) valid visual slots of camera c with the highest
//   u; exact ties go to the earlier slot; NaN ranks below every number (a
//   NaN layer score is below every number in the max, so u is NaN only when
//   every layer is), ties among NaNs go to the earlier slot.
// The block's view is its kept visual slots and all its valid instruction
// slots, in physical order. The whole view is the historical blocks in
// order, then (when the host allows one) the current block's valid slots.
//
// Ranking is a total order on a u32 key per slot:
//   0 invalid slot (never ranked, never counted)
//   1 NaN
//   ≥ 0x007fffff numbers, ordered as the floats are (−0 folded onto +0,
//     so the two are an exact tie as IEEE equality says)
// and rank(i) = #{j : key_j > key_i or (key_j = key_i and j < i)}. Slot i is
// kept when key_i ≠ 0 and rank(i) < κ_c: invalid keys are below every valid
// one, so the rank counts valid slots only and min(κ_c, valid) falls out.
//
// Bindings:
//   0 params
//   1 h       f32 [R, L, P]  the consumer's scores              (read)
//   2 valid   u32 [R, P]     1 valid, 0 invalid                 (read)
//   3 blocks  u32 [2 + max_hist]: n_hist, current slot (or
//             0xffffffff: none), then n_hist ring slots, oldest
//             first                                            (read)
//   4 entries vec2<u32> [capacity]: (ring slot, position in the
//             block) in view order; entry i has compact position i;
//             (0xffffffff, 0xffffffff) past the count           (written)
//   5 count   u32 [≥1]: the view's length                       (written)
// A ring slot ≥ R contributes nothing; n_hist is clamped to max_hist.
//
// Version 1 (the only one): one workgroup builds the whole view, one
// (block, camera) segment after another. Its lanes load the segment's keys
// into workgroup memory (L score loads per slot); each lane then ranks
// ceil(T/WG) consecutive slots by counting over all T keys, four slots per
// pass (O(T²) per camera: 65536 comparisons at T = 256), keeping one bit per
// slot; one workgroup prefix sum over the lanes' kept counts places each
// lane's slots at their output offsets. Instruction slots and the current
// block go the same way with validity as the bit. No subgroups, no f16:
// runs on GL too. (An earlier draft ranked and scanned one slot per lane:
// 2.3 ms on lavapipe at pi05; most of it was the per-slot scans' barriers
// and one workgroup load per comparison.)

struct Params {
    cameras: u32,     // C
    tokens: u32,      // T, ≤ MAX_T
    positions: u32,   // P = C·T + S
    layers: u32,      // L
    ring: u32,        // R
    max_hist: u32,
    current: u32,     // 1: the view may end with the current block
    capacity: u32,    // entries the output holds
    quota: array<vec4<u32>, 4>, // κ_c, camera c at [c / 4][c % 4]
}

override WG: u32 = 64u;   // 64 or 256
// Generated from the host's constants: MAX_WG (the most lanes), MAX_T (the
// most tokens per camera), LANE_MAX (positions one lane holds per chunk, bits
// of a u32; MAX_T / WG must not exceed it) and NONE (no slot).

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> h: array<f32>;
@group(0) @binding(2) var<storage, read> valid: array<u32>;
@group(0) @binding(3) var<storage, read> blocks: array<u32>;
@group(0) @binding(4) var<storage, read_write> entries: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> count: array<u32>;

var<workgroup> keys: array<u32, MAX_T>;
var<workgroup> scan: array<u32, MAX_WG>;
var<workgroup> n_hist_wg: u32;

// The ranking key of one score (see the header).
fn key_of(v: f32) -> u32 {
    var b = bitcast<u32>(v);
    let mag = b & 0x7fffffffu;
    if (mag > 0x7f800000u) { return 1u; }  // NaN
    if (mag == 0u) { b = 0u; }               // −0 → +0
    if ((b & 0x80000000u) != 0u) { return ~b; }
    return b | 0x80000000u;
}

// Whether ring slot `slot` holds a valid slot at position `pos`.
fn is_valid(slot: u32, pos: u32) -> bool {
    return slot < p.ring && valid[slot * p.positions + pos] != 0u;
}

// Exclusive prefix over the lanes of `n`, and the total. Every lane must call it.
fn scan_lanes(lid: u32, n: u32) -> vec2<u32> {
    scan[lid] = n;
    workgroupBarrier();
    for (var off = 1u; off < WG; off = off << 1u) {
        var v = 0u;
        if (lid >= off) { v = scan[lid - off]; }
        workgroupBarrier();
        scan[lid] += v;
        workgroupBarrier();
    }
    let incl = scan[lid];
    let total = scan[WG - 1u];
    workgroupBarrier();
    return vec2<u32>(incl - n, total);
}

// Writes (slot, first + lid·per + t) for each set bit t of `bits`, from entry `at`.
fn emit(lid: u32, slot: u32, first: u32, per: u32, bits: u32, at0: u32) {
    var at = at0;
    for (var t = 0u; t < per; t++) {
        if (((bits >> t) & 1u) != 0u) {
            if (at < p.capacity) { entries[at] = vec2<u32>(slot, first + lid * per + t); }
            at += 1u;
        }
    }
}

// Appends the valid slots of positions [first, first + n) of ring slot `slot`
// after `base` entries; returns the new length. Each lane takes `per`
// consecutive positions of a chunk, one bit each.
fn append_valid(lid: u32, slot: u32, first: u32, n: u32, base: u32) -> u32 {
    var len = base;
    for (var c0 = 0u; c0 < n; c0 += WG * LANE_MAX) {
        let m = min(n - c0, WG * LANE_MAX);
        let per = (m + WG - 1u) / WG;
        var bits = 0u;
        for (var t = 0u; t < per; t++) {
            let i = lid * per + t;
            if (i < m && is_valid(slot, first + c0 + i)) { bits |= 1u << t; }
        }
        let s = scan_lanes(lid, countOneBits(bits));
        emit(lid, slot, first + c0, per, bits, len + s.x);
        len += s.y;
    }
    return len;
}

// Appends camera c of historical ring slot `slot`: its kept slots, in order.
// `keys` holds the camera's T keys. Each lane ranks `per` consecutive slots,
// four at a time against every key (one workgroup load feeds four compares).
fn append_camera(lid: u32, slot: u32, c: u32, base: u32) -> u32 {
    let per = (p.tokens + WG - 1u) / WG;
    let own = lid * per;
    let end = vec4<u32>(min(own + per, p.tokens));
    let quota = vec4<u32>(p.quota[c / 4u][c % 4u]);
    var bits = 0u;
    for (var g = 0u; g < per; g += 4u) {
        let i = vec4<u32>(own + g) + vec4<u32>(0u, 1u, 2u, 3u);
        let inside = i < end;
        var ki = vec4<u32>(0u);
        for (var t = 0u; t < 4u; t++) {
            if (inside[t]) { ki[t] = keys[i[t]]; }
        }
        // A quota of all T slots keeps every valid one: no ranking needed.
        if (quota.x < p.tokens && any(ki != vec4<u32>(0u))) {
            var rank = vec4<u32>(0u);
            for (var j = 0u; j < p.tokens; j++) {
                let kj = vec4<u32>(keys[j]);
                rank += select(vec4<u32>(0u), vec4<u32>(1u), (kj > ki) | ((kj == ki) & (vec4<u32>(j) < i)));
            }
            let keep = (ki != vec4<u32>(0u)) & (rank < quota);
            for (var t = 0u; t < 4u; t++) {
                if (keep[t]) { bits |= 1u << (g + t); }
            }
        } else if (quota.x >= p.tokens) {
            for (var t = 0u; t < 4u; t++) {
                if (ki[t] != 0u) { bits |= 1u << (g + t); }
            }
        }
    }
    let s = scan_lanes(lid, countOneBits(bits));
    emit(lid, slot, c * p.tokens, per, bits, base + s.x);
    return base + s.y;
}

@compute @workgroup_size(WG)
fn select_view(@builtin(local_invocation_index) lid: u32) {
    if (lid == 0u) { n_hist_wg = min(blocks[0], p.max_hist); }
    let n_hist = workgroupUniformLoad(&n_hist_wg);
    let visual = p.cameras * p.tokens;
    var len = 0u;
    for (var b = 0u; b < n_hist; b++) {
        let slot = blocks[2u + b];
        for (var c = 0u; c < p.cameras; c++) {
            let first = c * p.tokens;
            for (var i = lid; i < p.tokens; i += WG) {
                var key = 0u;
                if (is_valid(slot, first + i)) {
                    let at = slot * p.layers * p.positions + first + i;
                    key = 1u;
                    for (var l = 0u; l < p.layers; l++) {
                        key = max(key, key_of(h[at + l * p.positions]));
                    }
                }
                keys[i] = key;
            }
            workgroupBarrier();
            len = append_camera(lid, slot, c, len);
            // (append_camera ends on a barrier: every lane is done with `keys`.)
        }
        len = append_valid(lid, slot, visual, p.positions - visual, len);
    }
    if (p.current != 0u) {
        len = append_valid(lid, blocks[1], 0u, p.positions, len);
    }
    if (lid == 0u) { count[0] = len; }
    for (var e = len + lid; e < p.capacity; e += WG) {
        entries[e] = vec2<u32>(NONE, NONE);
    }
}
