// Attention over a read view, with compact-position RoPE (SPEC §2, §3).
//
// For each KV head h_kv and each of its query heads h (GQA: nh/nkv per group):
//   keys   = view entries 0..n_view-1 (ring slot, token) then the call's own
//            tokens 0..n_own-1 (the queries are the own tokens, nq = n_own)
//   pos    = view entry i → i;  own token j → n_view + rank_j (rank among the
//            valid own tokens; own_rank[j] = 0xffffffff marks j invalid)
//   s(q,k) = rope(q, pos_q) · rope(k, pos_k) / sqrt(dh)   (rotate-half layout)
//   out[q][h] = Σ_k softmax_k(s) · v_k, over the keys q may see:
//       every view entry; every valid own token, except that with STATE_FIRST
//       own token 0 (the state) sees only itself among the own tokens.
//   lse[q][h] = log Σ_k exp(s(q,k))  (kept for the statistics pass)
// Invalid queries output zeros. K and V are stored raw (before RoPE); RoPE is
// applied when they are read, from a table of cos/sin per position.
//
// attention_stats (the ā of SPEC §3): for every key k,
//   a_sum[at(k)] += Σ_{valid q, all heads h} exp(s(q,k) − lse[q][h])
// i.e. the softmax probability each key received, own keys in the
// denominator, summed over heads and queries (the caller divides); view entry
// i at a_off + i, own token j at own_a_off + j (own_a_off = a_off + the view's
// capacity), so the own tokens' columns do not move with the view's length.
//
// Modules: attention_common.wgsl (this file: bindings 0–7 and 10, the row and key
// helpers) + attention.wgsl (the attention entry) or + attention_stats.wgsl
// (the ā entry), each a module of its own: the portable version (GL,
// hardware). The subgroup versions for lavapipe (8-lane subgroups) are this
// file + attention_sg.wgsl + attention_sg_main.wgsl (`sg`, `sg-split`: the
// PV_GROUP override), attention_sg_free.wgsl (`sg-free`, head dims ≤ 32, no
// barrier in the key loop), attention_sg_lane.wgsl (`sg-lane`, head dims
// ≤ 32, one softmax per lane; wider ones attention_sg_lane_wide.wgsl) or attention_sg_stats.wgsl (16 rows per
// workgroup, no per-lane redundant loads; see attention_sg.wgsl).
//
// Bindings:
//   0 uniform Params
//   1 q        vec4 [nq, nh, dh/4]                 (pre-RoPE queries)
//   2 kv_ring  vec4, K at k_off, V at v_off (in vec4s), each [slots, P, nkv, dh/4]
//   3 kv_own   vec4, K at own_k_off, V at own_v_off, each [n_own, nkv, dh/4]
//   4 view     u32 pairs (slot, token), entry i at [2i], [2i+1]
//   5 view_len u32, n_view at [0]
//   6 own_rank u32 [n_own]
//   7 rope     vec4 [rope_rows, dh/4]: per position dh/2 cos then dh/2 sin
//   8 out      vec4 [nq, nh, dh/4]  (attention)   |  a_sum f32 (stats)
//   9 lse      f32 [nq, nh]          (written by attention, read by stats)
//  10 slot_table u32 (read when SLOTTED: the own offsets' ring slot, slot.wgsl)
//
// Portable version: one workgroup of 64 invocations per (tile of 8 query rows, KV head)
// — a row is a (query, head of the group) pair, so a group's heads share each
// K/V load. Keys go in tiles of 64, one per invocation for the scores; then an
// online-softmax update per row; then each invocation accumulates one vec4 of
// the output for all 8 rows. Scores live in workgroup memory for one tile at
// a time only: the [nq, nkeys] matrix is never written out.
// Requires dh % 8 == 0 and dh <= 256.

struct Params {
    nq: u32,
    nh: u32,
    nkv: u32,
    dh: u32,
    ring_p: u32,     // positions per stored block (P)
    k_off: u32,      // vec4 offsets into kv_ring
    v_off: u32,
    rope_rows: u32,
    state_first: u32,
    a_off: u32,      // stats: a_sum element of view entry 0
    own_a_off: u32,  // stats: a_sum element of own token 0
    view_tiles: u32, // stats, subgroup version: workgroups of view entries
    own_k_off: SlotRef,  // vec4 offsets into kv_own: fixed, or the ring slot
    own_v_off: SlotRef,  // the call writes, read per call (slot.wgsl)
    s_rows: u32,     // attention_sg_lane_wide: rows (nq × nh, padded) per stored score column (0: none stored)
    s_own: u32,      // column of own token 0 (view entry i is column i)
    s_lse: u32,      // element where the rows' lse follow the last column
    _s_pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> kv_ring: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> kv_own: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> view: array<u32>;
@group(0) @binding(5) var<storage, read> view_len: array<u32>;
@group(0) @binding(6) var<storage, read> own_rank: array<u32>;
@group(0) @binding(7) var<storage, read> rope: array<vec4<f32>>;
// Bindings 8 and 9 are the entry's (attention.wgsl, attention_stats.wgsl, …).
@group(0) @binding(10) var<storage, read> slot_table: array<u32>;

// The own K/V offsets, resolved once per invocation when SLOTTED (every key
// load would otherwise read the table).
var<private> own_k_base: u32;
var<private> own_v_base: u32;

fn resolve_offsets() {
    if (SLOTTED) {
        own_k_base = slot_at(p.own_k_off);
        own_v_base = slot_at(p.own_v_off);
    }
}

fn own_k_off() -> u32 {
    if (SLOTTED) { return own_k_base; }
    return p.own_k_off.base;
}

fn own_v_off() -> u32 {
    if (SLOTTED) { return own_v_base; }
    return p.own_v_off.base;
}

// Generated from the host's constants: INVALID (own_rank of an invalid
// token), BR (query rows per workgroup: 8, the register blocks below are
// written for it), BK (keys per tile = invocations).
const NEG_INF: f32 = -3.0e38;

var<workgroup> qs: array<vec4<f32>, 512>;      // [BR][dh/4], roped and scaled
var<workgroup> scores: array<f32, 512>;        // [BR][BK]
var<workgroup> row_q: array<u32, BR>;          // query index, INVALID if none
var<workgroup> key_base: array<u32, BK>;       // vec4 index of the key's V (K is at the same place minus v_off plus k_off)
var<workgroup> key_own: array<u32, BK>;        // 1 if an own token
var<workgroup> row_m: array<f32, BR>;
var<workgroup> row_l: array<f32, BR>;
var<workgroup> row_alpha: array<f32, BR>;
var<workgroup> n_view_shared: u32;

fn group_size() -> u32 { return p.nh / p.nkv; }
fn chunks() -> u32 { return p.dh / 4u; }       // vec4s per head vector
fn half_chunks() -> u32 { return p.dh / 8u; }

fn rope_cos(pos: u32, c: u32) -> vec4<f32> {
    return rope[min(pos, p.rope_rows - 1u) * chunks() + c];
}
fn rope_sin(pos: u32, c: u32) -> vec4<f32> {
    return rope[min(pos, p.rope_rows - 1u) * chunks() + half_chunks() + c];
}

// Loads the 8 rows of this tile into `qs` (roped, scaled by 1/sqrt(dh)) and
// their query indices into `row_q`.
fn load_rows(lid: u32, row0: u32, kvh: u32, n_view: u32) {
    let g = group_size();
    let n_rows = p.nq * g;
    if (lid < BR) {
        let r = row0 + lid;
        var qi = INVALID;
        if (r < n_rows) {
            let cand = r / g;
            if (own_rank[cand] != INVALID) { qi = cand; }
        }
        row_q[lid] = qi;
    }
    let hc = half_chunks();
    let scale = inverseSqrt(f32(p.dh));
    for (var e = lid; e < BR * hc; e += BK) {
        let rr = e / hc;
        let c = e % hc;
        let r = row0 + rr;
        var lo = vec4<f32>(0.0);
        var hi = vec4<f32>(0.0);
        if (r < n_rows) {
            let qi = r / g;
            let rank = own_rank[qi];
            if (rank != INVALID) {
                let h = kvh * g + r % g;
                let base = (qi * p.nh + h) * chunks();
                let pos = n_view + rank;
                let a = q[base + c];
                let b = q[base + hc + c];
                let cs = rope_cos(pos, c);
                let sn = rope_sin(pos, c);
                lo = (a * cs - b * sn) * scale;
                hi = (b * cs + a * sn) * scale;
            }
        }
        qs[rr * chunks() + c] = lo;
        qs[rr * chunks() + hc + c] = hi;
    }
}

// Resolves this invocation's key of the tile: where its K and V are, its
// position, and whether it exists. Returns (k vec4 index, position, flags):
// flags bit 0 valid, bit 1 own token.
fn resolve_key(j: u32, kvh: u32, n_view: u32) -> vec3<u32> {
    let n_own = p.nq;
    if (j < n_view) {
        let slot = view[2u * j];
        let tok = view[2u * j + 1u];
        let base = ((slot * p.ring_p + tok) * p.nkv + kvh) * chunks();
        return vec3<u32>(base, j, 1u);
    }
    let jo = j - n_view;
    if (jo < n_own) {
        let rank = own_rank[jo];
        let base = (jo * p.nkv + kvh) * chunks();
        if (rank != INVALID) { return vec3<u32>(base, n_view + rank, 3u); }
    }
    return vec3<u32>(0u, 0u, 0u);
}

fn load_k(base: u32, own: bool, c: u32) -> vec4<f32> {
    if (own) { return kv_own[own_k_off() + base + c]; }
    return kv_ring[p.k_off + base + c];
}

// The 8 rows' scores against this invocation's key (roped on the fly), or
// NEG_INF where the row may not see it.
fn key_scores(key: vec3<u32>, j: u32, n_view: u32) -> array<f32, 8> {
    var s: array<f32, 8>;
    let valid = (key.z & 1u) != 0u;
    let own = (key.z & 2u) != 0u;
    var lo4 = vec4<f32>(0.0);
    var hi4 = vec4<f32>(0.0);
    if (valid) {
        let hc = half_chunks();
        let ch = chunks();
        for (var c = 0u; c < hc; c++) {
            let a = load_k(key.x, own, c);
            let b = load_k(key.x, own, hc + c);
            let cs = rope_cos(key.y, c);
            let sn = rope_sin(key.y, c);
            let ra = a * cs - b * sn;
            let rb = b * cs + a * sn;
            lo4 += vec4(dot(qs[c], ra) + dot(qs[hc + c], rb),
                        dot(qs[ch + c], ra) + dot(qs[ch + hc + c], rb),
                        dot(qs[2u * ch + c], ra) + dot(qs[2u * ch + hc + c], rb),
                        dot(qs[3u * ch + c], ra) + dot(qs[3u * ch + hc + c], rb));
            hi4 += vec4(dot(qs[4u * ch + c], ra) + dot(qs[4u * ch + hc + c], rb),
                        dot(qs[5u * ch + c], ra) + dot(qs[5u * ch + hc + c], rb),
                        dot(qs[6u * ch + c], ra) + dot(qs[6u * ch + hc + c], rb),
                        dot(qs[7u * ch + c], ra) + dot(qs[7u * ch + hc + c], rb));
        }
    }
    for (var r = 0u; r < BR; r++) {
        let qi = row_q[r];
        var visible = valid && qi != INVALID;
        if (visible && own && p.state_first != 0u && qi == 0u) {
            visible = (j - n_view) == 0u;   // the state token sees only itself
        }
        var v = 0.0;
        if (r < 4u) { v = lo4[r]; } else { v = hi4[r - 4u]; }
        s[r] = select(NEG_INF, v, visible);
    }
    return s;
}

