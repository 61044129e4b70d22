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
// they may hold anything. Inputs are assumed finite (scores above −3e38).
//
// Bindings (element = one V, see below):
//   0 params
//   1 q, 2 k, 3 v  (read; may all be one buffer, e.g. a fused [q|k|v] tensor)
//   4 key_valid [segments·nk] u32 (read when HAS_MASK; a placeholder otherwise)
//   5 out (written: only the (row, head) ranges above; never an input's buffer)
//   6 slot_table u32 (read when SLOTTED: offsets that are ring slots, slot.wgsl)
//
// Shape. One workgroup of WG lanes per (block of BR queries, head × d-slice,
// segment). Keys go through in tiles of BK with an online softmax (running
// max m and sum l per query; the accumulators are rescaled by
// exp(m_old − m_new) when m grows), so any nk works and the [nq, nk] scores
// are never stored. With a mask, a tile is the next BK *valid* keys (lane 0
// compacts their indices), so masked keys cost nothing and are never read.
// Per tile:
//   S. scores: each task is a 16 queries × 16 keys register block (256 dot
//      products from 32 loads per head-dim unit), stored to workgroup memory
//      (scaled; masked and padding keys get NEG);
//   P. one lane per query: tile max, p = exp(z − m_new), the rescale factor
//      and the running sum (and lane 0 compacts the next tile's keys);
//   V. each lane owns 16 queries × 4 head-dim units of the output for the
//      whole call (64 accumulators: a head dim of 1024 is split over the
//      workgroup's lanes, never held by one) and adds p·v over the tile's
//      keys: per 4 keys, 16 probability loads and 16 value loads.
// Why so large: on CPU adapters (llvmpipe) every load inside a loop becomes
// a per-lane scalar loop costing far more than the FMAs it feeds (spilled
// accumulators are cheap next to it), so speed is set by loads per FMA. The
// blocks are written out by hand as structs ("register blocks" below):
// llvmpipe does not unroll our loops, and arrays indexed in loops stay in
// memory. Scores and key lists are double-buffered by tile parity, so the
// barriers are S→P and P→V only. A head dim wider than the lanes hold is
// split into d-slices (grid y = heads × slices); each slice recomputes the
// scores. Query rows past nq repeat the last query: computed, never written.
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
    q_stride: u32,  // row strides, in V units
    k_stride: u32,
    v_stride: u32,
    o_stride: u32,
    slices: u32,    // d-slices per head
    slice: u32,     // head-dim units per d-slice (a multiple of 4 unless the only one)
    _pad0: u32,
    _pad1: u32,
    q_off: SlotRef, // offsets, in V units: fixed, or a ring slot read per call (slot.wgsl)
    k_off: SlotRef,
    v_off: SlotRef,
    o_off: SlotRef,
}

override WG: u32 = 64u;     // lanes: ≥ (BR/16)·ceil(slice/4)
override BR: u32 = 16u;     // queries per workgroup: 16 or 32 (≤ MAX_BR)
override BK: u32 = 64u;     // keys per tile: a multiple of 16, ≤ MAX_BK, BR·BK ≤ MAX_TILE
override HAS_MASK: bool = false;

// MAX_BR, MAX_BK and MAX_TILE (BR·BK at most: 4 KiB per parity, the whole
// shader stays under 16 KiB) are generated from the host's constants.
// Below every finite score: masked or padding keys, and the running max of a
// query that has seen nothing.
const NEG: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<V>;
@group(0) @binding(2) var<storage, read> k: array<V>;
@group(0) @binding(3) var<storage, read> v: array<V>;
@group(0) @binding(4) var<storage, read> key_valid: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<V>;
@group(0) @binding(6) var<storage, read> slot_table: array<u32>;

// q, k, v and out offsets, resolved once per invocation (from the slot table
// when SLOTTED).
var<private> offs: vec4<u32>;

fn resolve_offsets() {
    offs = vec4<u32>(slot_at(p.q_off), slot_at(p.k_off), slot_at(p.v_off), slot_at(p.o_off));
}

var<workgroup> probs: array<vec4<f32>, 512>;      // [parity][query][key/4]: MAX_TILE/4 each
var<workgroup> tile_key: array<vec4<u32>, 32>;    // [parity][key/4]: MAX_BK/4 each (HAS_MASK)
var<workgroup> tile_cnt: array<u32, 2>;           // [parity] (HAS_MASK)
var<workgroup> n_valid_shared: u32;
var<workgroup> row_m: array<f32, MAX_BR>;
var<workgroup> row_l: array<f32, MAX_BR>;
var<workgroup> row_alpha: array<f32, MAX_BR>;

// ------------------------------------------------------------ key lists

// Lane 0 only: the segment's next valid keys from key `cursor` on, into the
// key list of `parity`, padded to a multiple of 16 with the first one (its
// scores are masked). Returns the new cursor.
fn compact(cursor: u32, key0: u32, parity: u32) -> u32 {
    var cur = cursor;
    var cnt = 0u;
    let base = parity * (MAX_BK / 4u);
    while (cnt < BK && cur < p.nk) {
        if (key_valid[key0 + cur] != 0u) {
            tile_key[base + cnt / 4u][cnt % 4u] = cur;
            cnt += 1u;
        }
        cur += 1u;
    }
    tile_cnt[parity] = cnt;
    let first = tile_key[base].x;
    for (var i = cnt; i % 16u != 0u; i++) { tile_key[base + i / 4u][i % 4u] = first; }
    return cur;
}

// The segment-relative rows of keys 4·j4 .. 4·j4+3 of tile t: always rows
// that exist, padding included.
fn key_rows(t: u32, j4: u32) -> vec4<u32> {
    if (HAS_MASK) { return tile_key[(t & 1u) * (MAX_BK / 4u) + j4]; }
    let j = t * BK + 4u * j4;
    return min(vec4<u32>(j) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(p.nk - 1u));
}

// ------------------------------------------------------------ register blocks

// 16 element offsets (of rows), and 16 queries' probabilities for one key.
struct Rows16 { a: vec4<u32>, b: vec4<u32>, c: vec4<u32>, d: vec4<u32> }
struct P16 { a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32> }

// Stores one query's scores of keys 16·j16 .. 16·j16+15, masked past cnt.
fn store_s16(at: u32, s: S16, j16: u32, cnt: u32) {
    let j = vec4<u32>(16u * j16) + vec4<u32>(0u, 1u, 2u, 3u);
    let c = vec4<u32>(cnt);
    probs[at] = select(vec4<f32>(NEG), p.scale * s.a, j < c);
    probs[at + 1u] = select(vec4<f32>(NEG), p.scale * s.b, j + 4u < c);
    probs[at + 2u] = select(vec4<f32>(NEG), p.scale * s.c, j + 8u < c);
    probs[at + 3u] = select(vec4<f32>(NEG), p.scale * s.d, j + 12u < c);
}

// One query's partial scores against 16 keys, 16 keys' units, 16 queries' scores.
struct S16 { a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32> }
struct K16 { k0: V, k1: V, k2: V, k3: V, k4: V, k5: V, k6: V, k7: V, k8: V, k9: V, k10: V, k11: V, k12: V, k13: V, k14: V, k15: V }
struct Scores { r0: S16, r1: S16, r2: S16, r3: S16, r4: S16, r5: S16, r6: S16, r7: S16, r8: S16, r9: S16, r10: S16, r11: S16, r12: S16, r13: S16, r14: S16, r15: S16 }

fn dot4(x: V, k0: V, k1: V, k2: V, k3: V) -> vec4<f32> {
    return vec4(vdot(x, k0), vdot(x, k1), vdot(x, k2), vdot(x, k3));
}

fn fma_s(s: S16, x: V, kk: K16) -> S16 {
    return S16(s.a + dot4(x, kk.k0, kk.k1, kk.k2, kk.k3), s.b + dot4(x, kk.k4, kk.k5, kk.k6, kk.k7),
               s.c + dot4(x, kk.k8, kk.k9, kk.k10, kk.k11), s.d + dot4(x, kk.k12, kk.k13, kk.k14, kk.k15));
}

// Adds head-dim unit c of 16 queries (element rows qr) × 16 keys (rows kr).
fn step_s(s: Scores, qr: Rows16, kr: Rows16, c: u32) -> Scores {
    let kk = K16(k[kr.a.x + c], k[kr.a.y + c], k[kr.a.z + c], k[kr.a.w + c],
                 k[kr.b.x + c], k[kr.b.y + c], k[kr.b.z + c], k[kr.b.w + c],
                 k[kr.c.x + c], k[kr.c.y + c], k[kr.c.z + c], k[kr.c.w + c],
                 k[kr.d.x + c], k[kr.d.y + c], k[kr.d.z + c], k[kr.d.w + c]);
    return Scores(fma_s(s.r0, q[qr.a.x + c], kk), fma_s(s.r1, q[qr.a.y + c], kk),
                  fma_s(s.r2, q[qr.a.z + c], kk), fma_s(s.r3, q[qr.a.w + c], kk),
                  fma_s(s.r4, q[qr.b.x + c], kk), fma_s(s.r5, q[qr.b.y + c], kk),
                  fma_s(s.r6, q[qr.b.z + c], kk), fma_s(s.r7, q[qr.b.w + c], kk),
                  fma_s(s.r8, q[qr.c.x + c], kk), fma_s(s.r9, q[qr.c.y + c], kk),
                  fma_s(s.r10, q[qr.c.z + c], kk), fma_s(s.r11, q[qr.c.w + c], kk),
                  fma_s(s.r12, q[qr.d.x + c], kk), fma_s(s.r13, q[qr.d.y + c], kk),
                  fma_s(s.r14, q[qr.d.z + c], kk), fma_s(s.r15, q[qr.d.w + c], kk));
}

// Stores the task's scores (query r at vec4 at + r·BK/4), masked past cnt.
fn store_s(at: u32, s: Scores, j16: u32, cnt: u32) {
    let bk4 = BK / 4u;
    store_s16(at + 0u * bk4, s.r0, j16, cnt);
    store_s16(at + 1u * bk4, s.r1, j16, cnt);
    store_s16(at + 2u * bk4, s.r2, j16, cnt);
    store_s16(at + 3u * bk4, s.r3, j16, cnt);
    store_s16(at + 4u * bk4, s.r4, j16, cnt);
    store_s16(at + 5u * bk4, s.r5, j16, cnt);
    store_s16(at + 6u * bk4, s.r6, j16, cnt);
    store_s16(at + 7u * bk4, s.r7, j16, cnt);
    store_s16(at + 8u * bk4, s.r8, j16, cnt);
    store_s16(at + 9u * bk4, s.r9, j16, cnt);
    store_s16(at + 10u * bk4, s.r10, j16, cnt);
    store_s16(at + 11u * bk4, s.r11, j16, cnt);
    store_s16(at + 12u * bk4, s.r12, j16, cnt);
    store_s16(at + 13u * bk4, s.r13, j16, cnt);
    store_s16(at + 14u * bk4, s.r14, j16, cnt);
    store_s16(at + 15u * bk4, s.r15, j16, cnt);
}

// One query's four output units, and the lane's 16 queries.
struct O4 { a: V, b: V, c: V, d: V }
struct Out16 { r0: O4, r1: O4, r2: O4, r3: O4, r4: O4, r5: O4, r6: O4, r7: O4, r8: O4, r9: O4, r10: O4, r11: O4, r12: O4, r13: O4, r14: O4, r15: O4 }

fn axpy(o: O4, wt: f32, x: O4) -> O4 { return O4(o.a + wt * x.a, o.b + wt * x.b, o.c + wt * x.c, o.d + wt * x.d); }
fn scale4(o: O4, wt: f32) -> O4 { return O4(o.a * wt, o.b * wt, o.c * wt, o.d * wt); }

// Adds one key's values x with the 16 queries' probabilities (pr.a.x is query 0's, …).
fn add_key(o: Out16, pr: P16, x: O4) -> Out16 {
    return Out16(axpy(o.r0, pr.a.x, x), axpy(o.r1, pr.a.y, x), axpy(o.r2, pr.a.z, x), axpy(o.r3, pr.a.w, x),
                 axpy(o.r4, pr.b.x, x), axpy(o.r5, pr.b.y, x), axpy(o.r6, pr.b.z, x), axpy(o.r7, pr.b.w, x),
                 axpy(o.r8, pr.c.x, x), axpy(o.r9, pr.c.y, x), axpy(o.r10, pr.c.z, x), axpy(o.r11, pr.c.w, x),
                 axpy(o.r12, pr.d.x, x), axpy(o.r13, pr.d.y, x), axpy(o.r14, pr.d.z, x), axpy(o.r15, pr.d.w, x));
}

// Rescales query r0 + i by row_alpha[r0 + i].
fn rescale(o: Out16, r0: u32) -> Out16 {
    return Out16(scale4(o.r0, row_alpha[r0 + 0u]), scale4(o.r1, row_alpha[r0 + 1u]), scale4(o.r2, row_alpha[r0 + 2u]), scale4(o.r3, row_alpha[r0 + 3u]),
                 scale4(o.r4, row_alpha[r0 + 4u]), scale4(o.r5, row_alpha[r0 + 5u]), scale4(o.r6, row_alpha[r0 + 6u]), scale4(o.r7, row_alpha[r0 + 7u]),
                 scale4(o.r8, row_alpha[r0 + 8u]), scale4(o.r9, row_alpha[r0 + 9u]), scale4(o.r10, row_alpha[r0 + 10u]), scale4(o.r11, row_alpha[r0 + 11u]),
                 scale4(o.r12, row_alpha[r0 + 12u]), scale4(o.r13, row_alpha[r0 + 13u]), scale4(o.r14, row_alpha[r0 + 14u]), scale4(o.r15, row_alpha[r0 + 15u]));
}

// Writes the lane's 16 queries.
fn write_out(o: Out16, seg: u32, row: u32, r0: u32, col: u32, u: vec4<u32>, n: u32) {
    write_row(seg, row + 0u, col, u, n, o.r0, row_l[r0 + 0u]);
    write_row(seg, row + 1u, col, u, n, o.r1, row_l[r0 + 1u]);
    write_row(seg, row + 2u, col, u, n, o.r2, row_l[r0 + 2u]);
    write_row(seg, row + 3u, col, u, n, o.r3, row_l[r0 + 3u]);
    write_row(seg, row + 4u, col, u, n, o.r4, row_l[r0 + 4u]);
    write_row(seg, row + 5u, col, u, n, o.r5, row_l[r0 + 5u]);
    write_row(seg, row + 6u, col, u, n, o.r6, row_l[r0 + 6u]);
    write_row(seg, row + 7u, col, u, n, o.r7, row_l[r0 + 7u]);
    write_row(seg, row + 8u, col, u, n, o.r8, row_l[r0 + 8u]);
    write_row(seg, row + 9u, col, u, n, o.r9, row_l[r0 + 9u]);
    write_row(seg, row + 10u, col, u, n, o.r10, row_l[r0 + 10u]);
    write_row(seg, row + 11u, col, u, n, o.r11, row_l[r0 + 11u]);
    write_row(seg, row + 12u, col, u, n, o.r12, row_l[r0 + 12u]);
    write_row(seg, row + 13u, col, u, n, o.r13, row_l[r0 + 13u]);
    write_row(seg, row + 14u, col, u, n, o.r14, row_l[r0 + 14u]);
    write_row(seg, row + 15u, col, u, n, o.r15, row_l[r0 + 15u]);
}

// Keys 4·j4 .. 4·j4+3 of tile t, probabilities at vec4 `at` (query r at
// at + r·BK/4), value units u (element offsets within the head).
fn step_v(o: Out16, t: u32, j4: u32, at: u32, key0: u32, col: u32, u: vec4<u32>) -> Out16 {
    let bk4 = BK / 4u;
    let p0 = probs[at + 0u * bk4];
    let p1 = probs[at + 1u * bk4];
    let p2 = probs[at + 2u * bk4];
    let p3 = probs[at + 3u * bk4];
    let p4 = probs[at + 4u * bk4];
    let p5 = probs[at + 5u * bk4];
    let p6 = probs[at + 6u * bk4];
    let p7 = probs[at + 7u * bk4];
    let p8 = probs[at + 8u * bk4];
    let p9 = probs[at + 9u * bk4];
    let p10 = probs[at + 10u * bk4];
    let p11 = probs[at + 11u * bk4];
    let p12 = probs[at + 12u * bk4];
    let p13 = probs[at + 13u * bk4];
    let p14 = probs[at + 14u * bk4];
    let p15 = probs[at + 15u * bk4];
    let vr = offs.z + (key0 + key_rows(t, j4)) * p.v_stride + col;
    var r = add_key(o, P16(vec4(p0.x, p1.x, p2.x, p3.x), vec4(p4.x, p5.x, p6.x, p7.x), vec4(p8.x, p9.x, p10.x, p11.x), vec4(p12.x, p13.x, p14.x, p15.x)),
                    O4(v[vr.x + u.x], v[vr.x + u.y], v[vr.x + u.z], v[vr.x + u.w]));
    r = add_key(r, P16(vec4(p0.y, p1.y, p2.y, p3.y), vec4(p4.y, p5.y, p6.y, p7.y), vec4(p8.y, p9.y, p10.y, p11.y), vec4(p12.y, p13.y, p14.y, p15.y)),
                    O4(v[vr.y + u.x], v[vr.y + u.y], v[vr.y + u.z], v[vr.y + u.w]));
    r = add_key(r, P16(vec4(p0.z, p1.z, p2.z, p3.z), vec4(p4.z, p5.z, p6.z, p7.z), vec4(p8.z, p9.z, p10.z, p11.z), vec4(p12.z, p13.z, p14.z, p15.z)),
                    O4(v[vr.z + u.x], v[vr.z + u.y], v[vr.z + u.z], v[vr.z + u.w]));
    return add_key(r, P16(vec4(p0.w, p1.w, p2.w, p3.w), vec4(p4.w, p5.w, p6.w, p7.w), vec4(p8.w, p9.w, p10.w, p11.w), vec4(p12.w, p13.w, p14.w, p15.w)),
                    O4(v[vr.w + u.x], v[vr.w + u.y], v[vr.w + u.z], v[vr.w + u.w]));
}

// Writes query `row` (within segment `seg`) of the head starting at unit
// `col`: its units u.x .. (the first n of them).
fn write_row(seg: u32, row: u32, col: u32, u: vec4<u32>, n: u32, o: O4, l: f32) {
    if (row >= p.nq) { return; }
    let at = offs.w + (seg * p.nq + row) * p.o_stride + col;
    let inv = select(0.0, 1.0 / l, l > 0.0);
    out[at + u.x] = o.a * inv;
    if (n > 1u) { out[at + u.y] = o.b * inv; }
    if (n > 2u) { out[at + u.z] = o.c * inv; }
    if (n > 3u) { out[at + u.w] = o.d * inv; }
}

// Rows first .. first+15, none past last.
fn rows16(first: u32, last: u32) -> Rows16 {
    let r = vec4<u32>(first) + vec4<u32>(0u, 1u, 2u, 3u);
    let l = vec4<u32>(last);
    return Rows16(min(r, l), min(r + 4u, l), min(r + 8u, l), min(r + 12u, l));
}

// ------------------------------------------------------------ entry

@compute @workgroup_size(WG)
fn mha(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let seg = wg.z;
    let head = wg.y / p.slices;
    let part = wg.y % p.slices;   // which d-slice
    let col = head * p.dh;      // the head's first unit within a row
    let row0 = wg.x * BR;       // the block's first query within the segment
    let key0 = seg * p.nk;      // the segment's first key row
    let bk4 = BK / 4u;

    var cursor = 0u;
    for (var r = lid; r < BR; r += WG) {
        row_m[r] = NEG;
        row_l[r] = 0.0;
    }
    if (lid == 0u) {
        var n = p.nk;
        if (HAS_MASK) {
            n = 0u;
            for (var j = 0u; j < p.nk; j++) { n += select(0u, 1u, key_valid[key0 + j] != 0u); }
            cursor = compact(0u, key0, 0u);
        }
        n_valid_shared = n;
    }
    let n_valid = workgroupUniformLoad(&n_valid_shared);
    let tiles = (n_valid + BK - 1u) / BK;

    // This lane's output block: queries vr0 .. vr0+15, head units u (the
    // first un of them distinct; the rest repeat the last).
    let d0 = part * p.slice;
    let ds = min(p.slice, p.dh - d0);
    let quads = (ds + 3u) / 4u;
    let v_task = lid < (BR / 16u) * quads;
    let vr0 = 16u * (lid / quads);
    let u0 = d0 + 4u * (lid % quads);
    let u = min(vec4<u32>(u0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(d0 + ds - 1u));
    let un = min(4u, d0 + ds - u0);
    let z4 = O4(V(0.0), V(0.0), V(0.0), V(0.0));
    var o = Out16(z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4, z4);

    for (var t = 0u; t < tiles; t++) {
        let sb = (t & 1u) * (MAX_TILE / 4u);
        var cnt = min(BK, n_valid - t * BK);
        if (HAS_MASK) { cnt = tile_cnt[t & 1u]; }
        let cnt4 = (cnt + 3u) / 4u;
        let cnt16 = (cnt + 15u) / 16u;

        // S. Scores, 16 queries × 16 keys per task.
        for (var task = lid; task < (BR / 16u) * cnt16; task += WG) {
            let r0 = 16u * (task / cnt16);
            let j16 = task % cnt16;
            let qr = element_rows(rows16(row0 + r0, p.nq - 1u), offs.x + col + seg * p.nq * p.q_stride, p.q_stride);
            let kb = offs.y + col + key0 * p.k_stride;
            let kr = Rows16(kb + key_rows(t, 4u * j16) * p.k_stride, kb + key_rows(t, 4u * j16 + 1u) * p.k_stride,
                            kb + key_rows(t, 4u * j16 + 2u) * p.k_stride, kb + key_rows(t, 4u * j16 + 3u) * p.k_stride);
            let z = S16(vec4(0.0), vec4(0.0), vec4(0.0), vec4(0.0));
            var s = Scores(z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z);
            for (var c = 0u; c < p.dh; c++) { s = step_s(s, qr, kr, c); }
            store_s(sb + r0 * bk4 + 4u * j16, s, j16, cnt);
        }
        workgroupBarrier();

        // P. Online softmax, one query per lane.
        for (var r = lid; r < BR; r += WG) {
            let base = sb + r * bk4;
            var mt = NEG;
            for (var j4 = 0u; j4 < cnt4; j4++) {
                let zj = probs[base + j4];
                mt = max(mt, max(max(zj.x, zj.y), max(zj.z, zj.w)));
            }
            let m_old = row_m[r];
            let m_new = max(m_old, mt);
            var sum = 0.0;
            for (var j4 = 0u; j4 < cnt4; j4++) {
                let zj = probs[base + j4];
                let e = select(vec4<f32>(0.0), exp(zj - m_new), zj != vec4<f32>(NEG));
                probs[base + j4] = e;
                sum += e.x + e.y + e.z + e.w;
            }
            // 1 while nothing was seen (m_new = m_old = NEG); 0 when the first
            // valid keys arrive (the accumulators and sum are 0 then anyway).
            let alpha = exp(m_old - m_new);
            row_alpha[r] = alpha;
            row_m[r] = m_new;
            row_l[r] = row_l[r] * alpha + sum;
        }
        if (HAS_MASK && lid == 0u && t + 1u < tiles) {
            cursor = compact(cursor, key0, (t + 1u) & 1u);
        }
        workgroupBarrier();

        // V. o = alpha·o + Σ_j p_j v_j. No barrier after: the next tile's S
        // writes the other parity, and its P (which rewrites row_alpha) waits
        // at a barrier that follows this V.
        if (v_task) {
            o = rescale(o, vr0);
            for (var j4 = 0u; j4 < cnt4; j4++) {
                o = step_v(o, t, j4, sb + vr0 * bk4 + j4, key0, col, u);
            }
        }
    }

    // Without tiles (no valid key) row_l is still 0: zero rows.
    if (v_task) { write_out(o, seg, row0 + vr0, vr0, col, u, un); }
}

// Element offsets of 16 rows: base + row·stride.
fn element_rows(r: Rows16, base: u32, stride: u32) -> Rows16 {
    return Rows16(base + r.a * stride, base + r.b * stride, base + r.c * stride, base + r.d * stride);
}
