// Attention over a read view, subgroup version without barriers in the key
// loop: the `attention_sg_free` entry, appended to attention_common.wgsl and
// attention_sg.wgsl (which say what it computes and why it is shaped so).
// For head dims up to 32 (dh/4 ≤ 8 vec4s: a subgroup's 8 lanes cover them).
//
// One workgroup of 64 invocations (8 subgroups) per (16 query rows, KV
// head), as `attention_sg`; but each subgroup runs an online softmax of its
// own over its share of the keys — tile t, subgroup s, lane i scores key
// 64t + 8s + i — so the subgroups never wait for each other inside the key
// loop. P·V stays in the subgroup: the tile's 8 keys come from its own lanes
// by subgroupBroadcast, and a lane owns output vec4 lane % dh/4 of the rows
// it covers (all 16 at dh 32, half of them at dh ≤ 16). At the end the 8
// subgroups' (max, sum, output) are merged through workgroup memory: one
// barrier per workgroup, not three per tile. On lavapipe a barrier splits the
// shader into coroutines whose frames hold every live value.

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

// Output vec4 of eight rows.
struct Acc8 { o0: vec4<f32>, o1: vec4<f32>, o2: vec4<f32>, o3: vec4<f32>,
              o4: vec4<f32>, o5: vec4<f32>, o6: vec4<f32>, o7: vec4<f32> }

fn acc8_scale(o: Acc8, a: vec4<f32>, b: vec4<f32>) -> Acc8 {
    return Acc8(o.o0 * a.x, o.o1 * a.y, o.o2 * a.z, o.o3 * a.w,
                o.o4 * b.x, o.o5 * b.y, o.o6 * b.z, o.o7 * b.w);
}

fn acc8_add(o: Acc8, v: vec4<f32>, a: vec4<f32>, b: vec4<f32>) -> Acc8 {
    return Acc8(o.o0 + a.x * v, o.o1 + a.y * v, o.o2 + a.z * v, o.o3 + a.w * v,
                o.o4 + b.x * v, o.o5 + b.y * v, o.o6 + b.z * v, o.o7 + b.w * v);
}

// The lane's output vec4s: rows 0–7 (`lo`) and 8–15 (`hi`); at dh ≤ 16 a
// lane covers one half of the rows only, in `lo`.
struct Pair { lo: Acc8, hi: Acc8 }

// A subgroup's running softmax: rows' max and sum (the same in every lane)
// and the lane's outputs.
struct Run { m: R16, l: R16, o: Pair }

// One key (V row kb, the rows' probabilities pa…pd) into the lane's outputs.
fn pv_key(acc: Pair, own: bool, kb: u32, pa: vec4<f32>, pb: vec4<f32>, pc: vec4<f32>, pd: vec4<f32>,
          d: u32, half: u32, wide: bool) -> Pair {
    let v = sg_load_v(own, kb + d);
    let up = half == 1u;
    var r = acc;
    r.lo = acc8_add(acc.lo, v, select(pa, pc, up), select(pb, pd, up));
    if (wide) { r.hi = acc8_add(acc.hi, v, pc, pd); }
    return r;
}

// The rows' queries this lane broadcasts (roped and scaled, as in `sq`):
// row `lane` in a (first half of the head's vec4s) and b (second half), row
// 8 + lane in x and y; up to 4 vec4s each (dh ≤ 32), loaded once.
struct Q4 { c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32> }
struct QRows { a: Q4, b: Q4, x: Q4, y: Q4 }

fn q4(at: u32, hc: u32) -> Q4 {
    var q = Q4();
    q.c0 = sq[at];
    if (hc > 1u) { q.c1 = sq[at + 1u]; }
    if (hc > 2u) { q.c2 = sq[at + 2u]; }
    if (hc > 3u) { q.c3 = sq[at + 3u]; }
    return q;
}

fn q_rows(lane: u32) -> QRows {
    let hc = half_chunks();
    let ch = chunks();
    let q0 = lane * ch;
    let q1 = (8u + lane) * ch;
    return QRows(q4(q0, hc), q4(q0 + hc, hc), q4(q1, hc), q4(q1 + hc, hc));
}

// One vec4 pair (chunk c and hc + c of the head) of every row's score
// against this lane's key (ra, rb: that pair of the key, roped).
fn score_pair(s: R16, ra: vec4<f32>, rb: vec4<f32>, qa: vec4<f32>, qb: vec4<f32>, qx: vec4<f32>, qy: vec4<f32>) -> R16 {
    let a = share8(qa);
    let b = share8(qb);
    let x = share8(qx);
    let y = share8(qy);
    return R16(s.a + vec4(dot(a.r0, ra) + dot(b.r0, rb), dot(a.r1, ra) + dot(b.r1, rb),
                          dot(a.r2, ra) + dot(b.r2, rb), dot(a.r3, ra) + dot(b.r3, rb)),
               s.b + vec4(dot(a.r4, ra) + dot(b.r4, rb), dot(a.r5, ra) + dot(b.r5, rb),
                          dot(a.r6, ra) + dot(b.r6, rb), dot(a.r7, ra) + dot(b.r7, rb)),
               s.c + vec4(dot(x.r0, ra) + dot(y.r0, rb), dot(x.r1, ra) + dot(y.r1, rb),
                          dot(x.r2, ra) + dot(y.r2, rb), dot(x.r3, ra) + dot(y.r3, rb)),
               s.d + vec4(dot(x.r4, ra) + dot(y.r4, rb), dot(x.r5, ra) + dot(y.r5, rb),
                          dot(x.r6, ra) + dot(y.r6, rb), dot(x.r7, ra) + dot(y.r7, rb)));
}

// Chunk pair c of this lane's key (row base, position pos), roped.
fn key_pair(own: bool, base: u32, pr: u32, c: u32, hc: u32) -> array<vec4<f32>, 2> {
    let ka = sg_load_k(own, base + c);
    let kb = sg_load_k(own, base + hc + c);
    let cs = rope[pr + c];
    let sn = rope[pr + hc + c];
    return array<vec4<f32>, 2>(ka * cs - kb * sn, kb * cs + ka * sn);
}

// sg_scores with the rows' queries from registers.
fn free_scores(own: bool, base: u32, pos: u32, q: QRows) -> R16 {
    let hc = half_chunks();
    let pr = min(pos, p.rope_rows - 1u) * chunks();
    var k = key_pair(own, base, pr, 0u, hc);
    var s = score_pair(r16(0.0), k[0], k[1], q.a.c0, q.b.c0, q.x.c0, q.y.c0);
    if (hc > 1u) {
        k = key_pair(own, base, pr, 1u, hc);
        s = score_pair(s, k[0], k[1], q.a.c1, q.b.c1, q.x.c1, q.y.c1);
    }
    if (hc > 2u) {
        k = key_pair(own, base, pr, 2u, hc);
        s = score_pair(s, k[0], k[1], q.a.c2, q.b.c2, q.x.c2, q.y.c2);
    }
    if (hc > 3u) {
        k = key_pair(own, base, pr, 3u, hc);
        s = score_pair(s, k[0], k[1], q.a.c3, q.b.c3, q.x.c3, q.y.c3);
    }
    return s;
}

// This subgroup's 8 keys of the tile (lane i scores key j0 + i), folded in.
fn free_tile(own: bool, j0: u32, st: Run, q: QRows, lane: u32, kvh: u32, n_view: u32, rows: vec2<u32>) -> Run {
    let key = sg_key(own, j0 + lane, kvh, n_view, rows);
    let s = sg_mask(free_scores(own, key.x, key.y, q), key.z);
    let mt = R16(subgroupMax(s.a), subgroupMax(s.b), subgroupMax(s.c), subgroupMax(s.d));
    let m_new = R16(max(st.m.a, mt.a), max(st.m.b, mt.b), max(st.m.c, mt.c), max(st.m.d, mt.d));
    let alpha = sg_exp(st.m, m_new);   // 0 while a row has seen nothing: its l and o are 0 anyway
    let pr = sg_exp(s, m_new);
    let sum = R16(subgroupAdd(pr.a), subgroupAdd(pr.b), subgroupAdd(pr.c), subgroupAdd(pr.d));
    let l_new = R16(st.l.a * alpha.a + sum.a, st.l.b * alpha.b + sum.b,
                    st.l.c * alpha.c + sum.c, st.l.d * alpha.d + sum.d);
    let ch = chunks();
    let wide = ch > 4u;                       // dh 24 or 32: every lane all 16 rows
    let half = select(lane / 4u, 0u, wide);   // dh ≤ 16: lanes 4–7 take rows 8–15
    let d = min(select(lane % 4u, lane, wide), ch - 1u);
    let up = half == 1u;
    var acc = Pair(acc8_scale(st.o.lo, select(alpha.a, alpha.c, up), select(alpha.b, alpha.d, up)),
                   acc8_scale(st.o.hi, alpha.c, alpha.d));
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 0u), subgroupBroadcast(pr.a, 0u), subgroupBroadcast(pr.b, 0u),
                 subgroupBroadcast(pr.c, 0u), subgroupBroadcast(pr.d, 0u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 1u), subgroupBroadcast(pr.a, 1u), subgroupBroadcast(pr.b, 1u),
                 subgroupBroadcast(pr.c, 1u), subgroupBroadcast(pr.d, 1u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 2u), subgroupBroadcast(pr.a, 2u), subgroupBroadcast(pr.b, 2u),
                 subgroupBroadcast(pr.c, 2u), subgroupBroadcast(pr.d, 2u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 3u), subgroupBroadcast(pr.a, 3u), subgroupBroadcast(pr.b, 3u),
                 subgroupBroadcast(pr.c, 3u), subgroupBroadcast(pr.d, 3u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 4u), subgroupBroadcast(pr.a, 4u), subgroupBroadcast(pr.b, 4u),
                 subgroupBroadcast(pr.c, 4u), subgroupBroadcast(pr.d, 4u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 5u), subgroupBroadcast(pr.a, 5u), subgroupBroadcast(pr.b, 5u),
                 subgroupBroadcast(pr.c, 5u), subgroupBroadcast(pr.d, 5u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 6u), subgroupBroadcast(pr.a, 6u), subgroupBroadcast(pr.b, 6u),
                 subgroupBroadcast(pr.c, 6u), subgroupBroadcast(pr.d, 6u), d, half, wide);
    acc = pv_key(acc, own, subgroupBroadcast(key.x, 7u), subgroupBroadcast(pr.a, 7u), subgroupBroadcast(pr.b, 7u),
                 subgroupBroadcast(pr.c, 7u), subgroupBroadcast(pr.d, 7u), d, half, wide);
    return Run(m_new, l_new, acc);
}

fn put8(at: u32, step: u32, o: Acc8) {
    sq[at] = o.o0; sq[at + step] = o.o1; sq[at + 2u * step] = o.o2; sq[at + 3u * step] = o.o3;
    sq[at + 4u * step] = o.o4; sq[at + 5u * step] = o.o5; sq[at + 6u * step] = o.o6; sq[at + 7u * step] = o.o7;
}

@compute @workgroup_size(64)
fn attention_sg_free(
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let kvh = wg.y;
    let row0 = wg.x * SR;
    if (lid == 0u) { sg_n_view = view_len[0]; }
    let n_view = workgroupUniformLoad(&sg_n_view);
    let rows = sg_load_rows(lid, row0, kvh, n_view);
    workgroupBarrier();   // sq ready
    let q = q_rows(lane);
    let sgi = lid / 8u;
    var st = Run(r16(NEG_INF), r16(0.0), Pair(Acc8(), Acc8()));
    for (var j0 = 0u; j0 < n_view; j0 += SK) {
        st = free_tile(false, j0 + 8u * sgi, st, q, lane, kvh, n_view, rows);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += SK) {
        st = free_tile(true, j0 + 8u * sgi, st, q, lane, kvh, n_view, rows);
    }

    // Merge the subgroups: (max, sum) of subgroup s at sred[8s…8s+7], its
    // outputs of row r at sq[(16s + r)·ch + d].
    let ch = chunks();
    let wide = ch > 4u;
    let half = select(lane / 4u, 0u, wide);
    let dl = select(lane % 4u, lane, wide);
    workgroupBarrier();   // every subgroup is done reading sq
    if (lane == 0u) {
        sred[8u * sgi] = st.m.a; sred[8u * sgi + 1u] = st.m.b;
        sred[8u * sgi + 2u] = st.m.c; sred[8u * sgi + 3u] = st.m.d;
        sred[8u * sgi + 4u] = st.l.a; sred[8u * sgi + 5u] = st.l.b;
        sred[8u * sgi + 6u] = st.l.c; sred[8u * sgi + 7u] = st.l.d;
    }
    if (dl < ch) {
        put8((16u * sgi + 8u * half) * ch + dl, ch, st.o.lo);
        if (wide) { put8((16u * sgi + 8u) * ch + dl, ch, st.o.hi); }
    }
    workgroupBarrier();
    let g = group_size();
    for (var e = lid; e < SR * ch; e += SK) {
        let r = e / ch;
        let c = e % ch;
        let rr = row0 + r;
        if (rr >= p.nq * g) { continue; }
        var m = NEG_INF;
        for (var k = 0u; k < 8u; k++) { m = max(m, sred[8u * k + r / 4u][r % 4u]); }
        var l = 0.0;
        var o = vec4<f32>(0.0);
        for (var k = 0u; k < 8u; k++) {
            let mk = sred[8u * k + r / 4u][r % 4u];
            let w = select(0.0, exp(mk - m), mk > NEG_INF);
            l += sred[8u * k + 4u + r / 4u][r % 4u] * w;
            o += sq[(16u * k + r) * ch + c] * w;
        }
        let valid = ((rows.x >> r) & 1u) != 0u;
        let qi = rr / g;
        let h = kvh * g + rr % g;
        out[(qi * p.nh + h) * ch + c] = select(vec4<f32>(0.0), o / l, valid && l > 0.0);
        if (c == 0u) { lse[qi * p.nh + h] = select(NEG_INF, m + log(l), valid); }
    }
}
