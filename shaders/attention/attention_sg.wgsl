// Attention over a read view, subgroup version: the helpers shared by the
// `attention_sg` entry (attention_sg_main.wgsl) and the `attention_stats_sg`
// entry (attention_sg_stats.wgsl). Appended to attention_common.wgsl (what is
// computed, the bindings); built only where subgroups are exactly 8 lanes
// (lavapipe), and it assumes, as lavapipe lays them out, that subgroup s of a
// 64-invocation workgroup holds invocations 8s..8s+7 with lane = index % 8.
//
// Why this shape (ADAPTERS.md): on llvmpipe every load inside a loop is a
// per-lane scalar loop, even when all lanes read the same address, so speed
// is set by how many FMAs each loaded value feeds. Here every lane loads a
// value no other lane loads, and values needed by all lanes travel by
// subgroupBroadcast: for the scores, lane = key (its K and RoPE row are read
// once per tile, roped once) and the 16 query rows are broadcast from the
// lanes that read them; for P·V, invocation = one vec4 of the output dims and
// each key's V vec4 serves all 16 rows, whose probabilities are broadcast.
// View keys and own keys go in separate tiles so that which buffer a tile
// reads is known when the shader is compiled (a per-lane choice would load
// both). No private array is indexed at run time (structs of vectors
// instead): those become scratch memory.

// Generated from the host's constants: SR (query rows per workgroup: two
// groups of 8, which the structs below are written for) and SK (keys per
// tile: one per invocation).

var<workgroup> sq: array<vec4<f32>, 1024>;   // [SR][dh/4]: rows' queries, roped and scaled
var<workgroup> sp: array<vec4<f32>, 256>;    // [SK][SR/4]: the tile's probabilities, by key
var<workgroup> sv: array<u32, 64>;           // [SK]: vec4 index of each key's row in its buffer
var<workgroup> sred: array<vec4<f32>, 64>;   // [2][8 subgroups][SR/4]: partial row max, sum
var<workgroup> slse: array<f32, 16>;         // stats: each row's lse
var<workgroup> sg_n_view: u32;

// Eight lanes' vec4s, received by every lane.
struct Rows8 { r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, r3: vec4<f32>,
               r4: vec4<f32>, r5: vec4<f32>, r6: vec4<f32>, r7: vec4<f32> }

fn share8(v: vec4<f32>) -> Rows8 {
    return Rows8(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                 subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u),
                 subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                 subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u));
}

// One value per row of the workgroup: rows 0–3 in a, 4–7 in b, 8–11 in c, 12–15 in d.
struct R16 { a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32> }

fn r16(v: f32) -> R16 { return R16(vec4(v), vec4(v), vec4(v), vec4(v)); }

// The two lanes' values (rows lane and 8 + lane) gathered into all 16 rows.
fn share_rows(lo: f32, hi: f32) -> R16 {
    return R16(vec4(subgroupBroadcast(lo, 0u), subgroupBroadcast(lo, 1u), subgroupBroadcast(lo, 2u), subgroupBroadcast(lo, 3u)),
               vec4(subgroupBroadcast(lo, 4u), subgroupBroadcast(lo, 5u), subgroupBroadcast(lo, 6u), subgroupBroadcast(lo, 7u)),
               vec4(subgroupBroadcast(hi, 0u), subgroupBroadcast(hi, 1u), subgroupBroadcast(hi, 2u), subgroupBroadcast(hi, 3u)),
               vec4(subgroupBroadcast(hi, 4u), subgroupBroadcast(hi, 5u), subgroupBroadcast(hi, 6u), subgroupBroadcast(hi, 7u)));
}

// Loads the SR rows from row0 into `sq` (roped, scaled by 1/sqrt(dh); zeros
// for rows that do not exist or whose query is invalid). Returns, bit r per
// row: x = the row exists and its query is valid; y = its query is the state
// token (STATE_FIRST), which sees only own token 0 among the own tokens.
fn sg_load_rows(lid: u32, row0: u32, kvh: u32, n_view: u32) -> vec2<u32> {
    let g = group_size();
    let n_rows = p.nq * g;
    let hc = half_chunks();
    let ch = chunks();
    let scale = inverseSqrt(f32(p.dh));
    for (var e = lid; e < SR * hc; e += SK) {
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
                let base = (qi * p.nh + h) * ch;
                let pos = n_view + rank;
                let a = q[base + c];
                let b = q[base + hc + c];
                let cs = rope_cos(pos, c);
                let sn = rope_sin(pos, c);
                lo = (a * cs - b * sn) * scale;
                hi = (b * cs + a * sn) * scale;
            }
        }
        sq[rr * ch + c] = lo;
        sq[rr * ch + hc + c] = hi;
    }
    var ok = 0u;
    var st = 0u;
    for (var r = 0u; r < SR; r++) {
        let rr = row0 + r;
        if (rr < n_rows) {
            let qi = rr / g;
            if (own_rank[qi] != INVALID) {
                ok |= 1u << r;
                if (qi == 0u && p.state_first != 0u) { st |= 1u << r; }
            }
        }
    }
    return vec2<u32>(ok, st);
}

// Key j0 + lid of a tile of view entries (own = false) or own tokens (own =
// true): (vec4 index of its row in its buffer, without the K/V offset;
// position; bits of the rows that see it).
fn sg_key(own: bool, j: u32, kvh: u32, n_view: u32, rows: vec2<u32>) -> vec3<u32> {
    if (!own) {
        if (j >= n_view) { return vec3<u32>(0u); }
        let slot = view[2u * j];
        let tok = view[2u * j + 1u];
        return vec3<u32>(((slot * p.ring_p + tok) * p.nkv + kvh) * chunks(), j, rows.x);
    }
    if (j >= p.nq) { return vec3<u32>(0u); }
    let rank = own_rank[j];
    if (rank == INVALID) { return vec3<u32>(0u); }
    var vis = rows.x;
    if (j != 0u) { vis &= ~rows.y; }   // the state token sees only itself
    return vec3<u32>((j * p.nkv + kvh) * chunks(), n_view + rank, vis);
}

fn sg_load_k(own: bool, i: u32) -> vec4<f32> {
    if (own) { return kv_own[own_k_off() + i]; }
    return kv_ring[p.k_off + i];
}

fn sg_load_v(own: bool, i: u32) -> vec4<f32> {
    if (own) { return kv_own[own_v_off() + i]; }
    return kv_ring[p.v_off + i];
}

// This invocation's key (row `base`, position `pos`) scored against the SR
// rows in `sq`: lane = key, rows broadcast from the lanes that load them.
fn sg_scores(own: bool, base: u32, pos: u32, lane: u32) -> R16 {
    let hc = half_chunks();
    let ch = chunks();
    let pr = min(pos, p.rope_rows - 1u) * ch;
    let q0 = lane * ch;
    let q1 = (8u + lane) * ch;
    var s = r16(0.0);
    for (var c = 0u; c < hc; c++) {
        let ka = sg_load_k(own, base + c);
        let kb = sg_load_k(own, base + hc + c);
        let cs = rope[pr + c];
        let sn = rope[pr + hc + c];
        let ra = ka * cs - kb * sn;
        let rb = kb * cs + ka * sn;
        let a = share8(sq[q0 + c]);
        let b = share8(sq[q0 + hc + c]);
        s.a += vec4(dot(a.r0, ra) + dot(b.r0, rb), dot(a.r1, ra) + dot(b.r1, rb),
                    dot(a.r2, ra) + dot(b.r2, rb), dot(a.r3, ra) + dot(b.r3, rb));
        s.b += vec4(dot(a.r4, ra) + dot(b.r4, rb), dot(a.r5, ra) + dot(b.r5, rb),
                    dot(a.r6, ra) + dot(b.r6, rb), dot(a.r7, ra) + dot(b.r7, rb));
        let x = share8(sq[q1 + c]);
        let y = share8(sq[q1 + hc + c]);
        s.c += vec4(dot(x.r0, ra) + dot(y.r0, rb), dot(x.r1, ra) + dot(y.r1, rb),
                    dot(x.r2, ra) + dot(y.r2, rb), dot(x.r3, ra) + dot(y.r3, rb));
        s.d += vec4(dot(x.r4, ra) + dot(y.r4, rb), dot(x.r5, ra) + dot(y.r5, rb),
                    dot(x.r6, ra) + dot(y.r6, rb), dot(x.r7, ra) + dot(y.r7, rb));
    }
    return s;
}

// NEG_INF where bit r of `vis` is clear.
fn sg_mask(s: R16, vis: u32) -> R16 {
    let sh = vec4<u32>(0u, 1u, 2u, 3u);
    let v = vec4<u32>(vis);
    let n = vec4<f32>(NEG_INF);
    let one = vec4<u32>(1u);
    let zero = vec4<u32>(0u);
    return R16(select(n, s.a, ((v >> sh) & one) != zero),
               select(n, s.b, ((v >> (sh + 4u)) & one) != zero),
               select(n, s.c, ((v >> (sh + 8u)) & one) != zero),
               select(n, s.d, ((v >> (sh + 12u)) & one) != zero));
}

// exp(s − m) where s is a score, 0 where it is masked.
fn sg_exp(s: R16, m: R16) -> R16 {
    let n = vec4<f32>(NEG_INF);
    let z = vec4<f32>(0.0);
    return R16(select(z, exp(s.a - m.a), s.a > n), select(z, exp(s.b - m.b), s.b > n),
               select(z, exp(s.c - m.c), s.c > n), select(z, exp(s.d - m.d), s.d > n));
}
