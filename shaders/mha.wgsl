// Dense multi-head attention without RoPE (SigLIP's per-image attention, the
// adapter's context, pooler and editor attentions), one dispatch per call:
//
//   for segment s, query i < nq, head h, key j < nk, d < dh:
//     q_i = q[q_off + (s·nq + i)·q_stride + h·dh + d]     (row s·nq + i)
//     k_j = k[k_off + (s·nk + j)·k_stride + h·dh + d]     (row s·nk + j; v alike)
//     valid(s, j) = key_valid[s·nk + j] != 0               (HAS_MASK; else all)
//     z_ij = scale · q_i·k_j
//     out[o_off + (s·nq + i)·o_stride + h·dh + d] = Σ_valid j softmax_j(z_ij) · v_j[d]
//
// Segments never see each other's keys. A query with no valid key gets a
// zero row (never NaN). The K and V rows of masked keys are never read, so
// they may hold anything. Inputs are assumed finite.
//
// Bindings (element = one V, see below):
//   0 params
//   1 q, 2 k, 3 v  (read; may all be one buffer, e.g. a fused [q|k|v] tensor)
//   4 key_valid [segments·nk] u32 (read when HAS_MASK; a placeholder otherwise)
//   5 out (written: only the (row, head) ranges above; never an input's buffer)
//
// Shape: one workgroup of WG lanes per (block of BR queries, head, segment).
// Keys go through in tiles of BK with an online softmax (running max m and
// sum l per query, the accumulator rescaled by exp(m_old − m_new) when m
// grows), so any nk works and the [nq, nk] scores are never stored. Per tile:
//   A. scores: lane j takes keys j, j + WG, … of the tile and computes all BR
//      dot products (the queries' loads are the same for every lane —
//      uniform, cheap on CPU adapters; one key load feeds BR FMAs);
//   B. lanes 0..BR−1, one per query: tile max, probabilities exp(z − m_new)
//      (0 for masked keys), the rescale factor and the running sum;
//   C. every lane owns the head-dim units lid + WG·u, u < CPL, for all BR
//      queries (BR·CPL accumulators in registers: a head dim of 1024 is split
//      over the workgroup, never held by one lane) and adds p·v over the
//      tile's valid keys (the probabilities are uniform loads again).
// Scores and key flags are double-buffered by tile parity, so the only
// barriers are A→B and B→C. Query rows past nq repeat the last query:
// computed, never written. Rows past 65535 blocks, heads or segments do not
// fold: the host rejects such grids.
//
// Versions (the host picks one per call), a file prepended to this one that
// defines the unit V every index and `dh` below count, and vdot:
//   mha_f32.wgsl   V = f32, anything;
//   mha_vec4.wgsl  V = vec4<f32>, head dim, offsets and strides multiples of 4.

struct Params {
    nq: u32,
    nk: u32,
    dh: u32,        // head dim, in V units
    scale: f32,
    q_off: u32,     // offsets and row strides, in V units
    q_stride: u32,
    k_off: u32,
    k_stride: u32,
    v_off: u32,
    v_stride: u32,
    o_off: u32,
    o_stride: u32,
}

override WG: u32 = 64u;     // lanes
override BR: u32 = 8u;      // queries per workgroup, ≤ MAX_BR
override BK: u32 = 128u;    // keys per tile, ≤ MAX_BK, BR·BK ≤ MAX_TILE
override CPL: u32 = 1u;     // head-dim units per lane, BR·CPL ≤ MAX_ACC, WG·CPL ≥ dh
override HAS_MASK: bool = false;

const MAX_BR: u32 = 8u;
const MAX_BK: u32 = 256u;
const MAX_TILE: u32 = 2048u;
const MAX_ACC: u32 = 32u;
// Below every finite score: the running max of a query that has seen nothing.
const NEG: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<V>;
@group(0) @binding(2) var<storage, read> k: array<V>;
@group(0) @binding(3) var<storage, read> v: array<V>;
@group(0) @binding(4) var<storage, read> key_valid: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<V>;

var<workgroup> probs: array<f32, 4096>;     // [2][MAX_TILE]: [parity][query][key]
var<workgroup> key_ok: array<u32, 512>;     // [2][MAX_BK]
var<workgroup> row_m: array<f32, MAX_BR>;
var<workgroup> row_l: array<f32, MAX_BR>;
var<workgroup> row_alpha: array<f32, MAX_BR>;

@compute @workgroup_size(WG)
fn mha(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let seg = wg.z;
    let col = wg.y * p.dh;      // the head's first unit within a row
    let row0 = wg.x * BR;       // the block's first query within the segment
    let key0 = seg * p.nk;      // the segment's first key row
    var qrow: array<u32, MAX_BR>;
    for (var r = 0u; r < BR; r++) {
        qrow[r] = p.q_off + (seg * p.nq + min(row0 + r, p.nq - 1u)) * p.q_stride + col;
    }
    if (lid < BR) {
        row_m[lid] = NEG;
        row_l[lid] = 0.0;
    }
    var acc: array<V, MAX_ACC>;
    let tiles = (p.nk + BK - 1u) / BK;
    for (var t = 0u; t < tiles; t++) {
        let j0 = t * BK;
        let n = min(BK, p.nk - j0);
        let sb = (t & 1u) * MAX_TILE;
        let kb = (t & 1u) * MAX_BK;

        // A. Scores, one key per lane at a time.
        for (var j = lid; j < n; j += WG) {
            let key = key0 + j0 + j;
            var ok = true;
            if (HAS_MASK) { ok = key_valid[key] != 0u; }
            var s: array<f32, MAX_BR>;
            if (ok) {
                let kr = p.k_off + key * p.k_stride + col;
                for (var c = 0u; c < p.dh; c++) {
                    let kc = k[kr + c];
                    for (var r = 0u; r < BR; r++) { s[r] += vdot(q[qrow[r] + c], kc); }
                }
            }
            for (var r = 0u; r < BR; r++) { probs[sb + r * BK + j] = p.scale * s[r]; }
            key_ok[kb + j] = u32(ok);
        }
        workgroupBarrier();

        // B. Online softmax, one query per lane.
        if (lid < BR) {
            let base = sb + lid * BK;
            var mt = NEG;
            for (var j = 0u; j < n; j++) {
                if (key_ok[kb + j] != 0u) { mt = max(mt, probs[base + j]); }
            }
            let m_old = row_m[lid];
            let m_new = max(m_old, mt);
            var sum = 0.0;
            for (var j = 0u; j < n; j++) {
                var e = 0.0;
                if (key_ok[kb + j] != 0u) { e = exp(probs[base + j] - m_new); }
                probs[base + j] = e;
                sum += e;
            }
            // 1 while nothing was seen (m_new = m_old = NEG); 0 when the first
            // valid keys arrive (the accumulator and sum are 0 then anyway).
            let alpha = exp(m_old - m_new);
            row_alpha[lid] = alpha;
            row_m[lid] = m_new;
            row_l[lid] = row_l[lid] * alpha + sum;
        }
        workgroupBarrier();

        // C. acc = alpha·acc + Σ_j p_j v_j over the tile's valid keys. No
        // barrier after: the next tile's A writes the other parity, and its B
        // (which rewrites row_alpha) waits at a barrier that follows this C.
        for (var r = 0u; r < BR; r++) {
            let a = row_alpha[r];
            for (var u = 0u; u < CPL; u++) { acc[r * CPL + u] *= a; }
        }
        for (var j = 0u; j < n; j++) {
            if (key_ok[kb + j] == 0u) { continue; }
            let vr = p.v_off + (key0 + j0 + j) * p.v_stride + col;
            for (var u = 0u; u < CPL; u++) {
                let c = lid + u * WG;
                if (c < p.dh) {
                    let vc = v[vr + c];
                    for (var r = 0u; r < BR; r++) {
                        acc[r * CPL + u] += probs[sb + r * BK + j] * vc;
                    }
                }
            }
        }
    }

    for (var r = 0u; r < BR; r++) {
        let row = row0 + r;
        if (row >= p.nq) { break; }
        let l = row_l[r];
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let orow = p.o_off + (seg * p.nq + row) * p.o_stride + col;
        for (var u = 0u; u < CPL; u++) {
            let c = lid + u * WG;
            if (c < p.dh) { out[orow + c] = acc[r * CPL + u] * inv; }
        }
    }
}
