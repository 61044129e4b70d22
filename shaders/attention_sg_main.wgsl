// Attention over a read view, subgroup version: the `attention_sg` entry,
// appended to attention_common.wgsl and attention_sg.wgsl (which say what it
// computes and why it is shaped so).
//
// One workgroup of 64 invocations (8 subgroups) per (16 query rows, KV head).
// Per tile of 64 keys: invocation i scores key i against the 16 rows; row
// maxima and sums are combined across subgroups through workgroup memory;
// then invocation i accumulates output vec4 i of all 16 rows over the tile's
// 64 keys (online softmax). Three barriers per tile.

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

// Output vec4 of each of the 16 rows.
struct Acc16 { o0: vec4<f32>, o1: vec4<f32>, o2: vec4<f32>, o3: vec4<f32>,
               o4: vec4<f32>, o5: vec4<f32>, o6: vec4<f32>, o7: vec4<f32>,
               o8: vec4<f32>, o9: vec4<f32>, o10: vec4<f32>, o11: vec4<f32>,
               o12: vec4<f32>, o13: vec4<f32>, o14: vec4<f32>, o15: vec4<f32> }

struct State { m: R16, l: R16, o: Acc16 }

fn acc_scale(o: Acc16, s: R16) -> Acc16 {
    return Acc16(o.o0 * s.a.x, o.o1 * s.a.y, o.o2 * s.a.z, o.o3 * s.a.w,
                 o.o4 * s.b.x, o.o5 * s.b.y, o.o6 * s.b.z, o.o7 * s.b.w,
                 o.o8 * s.c.x, o.o9 * s.c.y, o.o10 * s.c.z, o.o11 * s.c.w,
                 o.o12 * s.d.x, o.o13 * s.d.y, o.o14 * s.d.z, o.o15 * s.d.w);
}

// o += p_r · v for every row r; the p come from lane j (its key's probabilities).
fn acc_add(o: Acc16, v: vec4<f32>, pa: vec4<f32>, pb: vec4<f32>, pc: vec4<f32>, pd: vec4<f32>) -> Acc16 {
    return Acc16(o.o0 + pa.x * v, o.o1 + pa.y * v, o.o2 + pa.z * v, o.o3 + pa.w * v,
                 o.o4 + pb.x * v, o.o5 + pb.y * v, o.o6 + pb.z * v, o.o7 + pb.w * v,
                 o.o8 + pc.x * v, o.o9 + pc.y * v, o.o10 + pc.z * v, o.o11 + pc.w * v,
                 o.o12 + pd.x * v, o.o13 + pd.y * v, o.o14 + pd.z * v, o.o15 + pd.w * v);
}

fn sg_tile(own: bool, j0: u32, st: State, lid: u32, lane: u32, kvh: u32, n_view: u32, rows: vec2<u32>) -> State {
    let key = sg_key(own, j0 + lid, kvh, n_view, rows);
    sv[lid] = key.x;
    let s = sg_mask(sg_scores(own, key.x, key.y, lane), key.z);
    // Row maxima of the tile: per subgroup, then across the 8 subgroups.
    let sgi = lid / 8u;
    let mx = R16(subgroupMax(s.a), subgroupMax(s.b), subgroupMax(s.c), subgroupMax(s.d));
    if (lane == 0u) {
        sred[sgi * 4u] = mx.a;
        sred[sgi * 4u + 1u] = mx.b;
        sred[sgi * 4u + 2u] = mx.c;
        sred[sgi * 4u + 3u] = mx.d;
    }
    workgroupBarrier();
    let mt = R16(subgroupMax(sred[lane * 4u]), subgroupMax(sred[lane * 4u + 1u]),
                 subgroupMax(sred[lane * 4u + 2u]), subgroupMax(sred[lane * 4u + 3u]));
    let m_new = R16(max(st.m.a, mt.a), max(st.m.b, mt.b), max(st.m.c, mt.c), max(st.m.d, mt.d));
    let alpha = sg_exp(st.m, m_new);   // 0 while a row has seen nothing: its l and o are 0 anyway
    let pr = sg_exp(s, m_new);
    sp[lid * 4u] = pr.a;
    sp[lid * 4u + 1u] = pr.b;
    sp[lid * 4u + 2u] = pr.c;
    sp[lid * 4u + 3u] = pr.d;
    let ps = R16(subgroupAdd(pr.a), subgroupAdd(pr.b), subgroupAdd(pr.c), subgroupAdd(pr.d));
    if (lane == 0u) {
        sred[32u + sgi * 4u] = ps.a;
        sred[32u + sgi * 4u + 1u] = ps.b;
        sred[32u + sgi * 4u + 2u] = ps.c;
        sred[32u + sgi * 4u + 3u] = ps.d;
    }
    workgroupBarrier();
    let sum = R16(subgroupAdd(sred[32u + lane * 4u]), subgroupAdd(sred[32u + lane * 4u + 1u]),
                  subgroupAdd(sred[32u + lane * 4u + 2u]), subgroupAdd(sred[32u + lane * 4u + 3u]));
    let l_new = R16(st.l.a * alpha.a + sum.a, st.l.b * alpha.b + sum.b,
                    st.l.c * alpha.c + sum.c, st.l.d * alpha.d + sum.d);
    // P·V: invocation lid owns output vec4 lid of every row.
    let d = min(lid, chunks() - 1u);
    var o = acc_scale(st.o, alpha);
    for (var k0 = 0u; k0 < SK; k0 += 8u) {
        let kb = sv[k0 + lane];
        let pa = sp[(k0 + lane) * 4u];
        let pb = sp[(k0 + lane) * 4u + 1u];
        let pc = sp[(k0 + lane) * 4u + 2u];
        let pd = sp[(k0 + lane) * 4u + 3u];
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 0u) + d), subgroupBroadcast(pa, 0u),
                    subgroupBroadcast(pb, 0u), subgroupBroadcast(pc, 0u), subgroupBroadcast(pd, 0u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 1u) + d), subgroupBroadcast(pa, 1u),
                    subgroupBroadcast(pb, 1u), subgroupBroadcast(pc, 1u), subgroupBroadcast(pd, 1u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 2u) + d), subgroupBroadcast(pa, 2u),
                    subgroupBroadcast(pb, 2u), subgroupBroadcast(pc, 2u), subgroupBroadcast(pd, 2u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 3u) + d), subgroupBroadcast(pa, 3u),
                    subgroupBroadcast(pb, 3u), subgroupBroadcast(pc, 3u), subgroupBroadcast(pd, 3u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 4u) + d), subgroupBroadcast(pa, 4u),
                    subgroupBroadcast(pb, 4u), subgroupBroadcast(pc, 4u), subgroupBroadcast(pd, 4u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 5u) + d), subgroupBroadcast(pa, 5u),
                    subgroupBroadcast(pb, 5u), subgroupBroadcast(pc, 5u), subgroupBroadcast(pd, 5u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 6u) + d), subgroupBroadcast(pa, 6u),
                    subgroupBroadcast(pb, 6u), subgroupBroadcast(pc, 6u), subgroupBroadcast(pd, 6u));
        o = acc_add(o, sg_load_v(own, subgroupBroadcast(kb, 7u) + d), subgroupBroadcast(pa, 7u),
                    subgroupBroadcast(pb, 7u), subgroupBroadcast(pc, 7u), subgroupBroadcast(pd, 7u));
    }
    workgroupBarrier();   // before the next tile overwrites sv, sp and sred
    return State(m_new, l_new, o);
}

fn sg_store(row0: u32, r: u32, kvh: u32, lid: u32, ok: u32, o: vec4<f32>, l: f32, m: f32) {
    let g = group_size();
    let rr = row0 + r;
    if (rr >= p.nq * g) { return; }
    let qi = rr / g;
    let h = kvh * g + rr % g;
    let valid = ((ok >> r) & 1u) != 0u;
    if (lid < chunks()) {
        out[(qi * p.nh + h) * chunks() + lid] = select(vec4<f32>(0.0), o / l, valid && l > 0.0);
    }
    if (lid == 0u) { lse[qi * p.nh + h] = select(NEG_INF, m + log(l), valid); }
}

@compute @workgroup_size(64)
fn attention_sg(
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
    var st = State(r16(NEG_INF), r16(0.0), Acc16());
    for (var j0 = 0u; j0 < n_view; j0 += SK) {
        st = sg_tile(false, j0, st, lid, lane, kvh, n_view, rows);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += SK) {
        st = sg_tile(true, j0, st, lid, lane, kvh, n_view, rows);
    }
    let ok = rows.x;
    let o = st.o;
    let l = st.l;
    let m = st.m;
    sg_store(row0, 0u, kvh, lid, ok, o.o0, l.a.x, m.a.x);
    sg_store(row0, 1u, kvh, lid, ok, o.o1, l.a.y, m.a.y);
    sg_store(row0, 2u, kvh, lid, ok, o.o2, l.a.z, m.a.z);
    sg_store(row0, 3u, kvh, lid, ok, o.o3, l.a.w, m.a.w);
    sg_store(row0, 4u, kvh, lid, ok, o.o4, l.b.x, m.b.x);
    sg_store(row0, 5u, kvh, lid, ok, o.o5, l.b.y, m.b.y);
    sg_store(row0, 6u, kvh, lid, ok, o.o6, l.b.z, m.b.z);
    sg_store(row0, 7u, kvh, lid, ok, o.o7, l.b.w, m.b.w);
    sg_store(row0, 8u, kvh, lid, ok, o.o8, l.c.x, m.c.x);
    sg_store(row0, 9u, kvh, lid, ok, o.o9, l.c.y, m.c.y);
    sg_store(row0, 10u, kvh, lid, ok, o.o10, l.c.z, m.c.z);
    sg_store(row0, 11u, kvh, lid, ok, o.o11, l.c.w, m.c.w);
    sg_store(row0, 12u, kvh, lid, ok, o.o12, l.d.x, m.d.x);
    sg_store(row0, 13u, kvh, lid, ok, o.o13, l.d.y, m.d.y);
    sg_store(row0, 14u, kvh, lid, ok, o.o14, l.d.z, m.d.z);
    sg_store(row0, 15u, kvh, lid, ok, o.o15, l.d.w, m.d.w);
}
