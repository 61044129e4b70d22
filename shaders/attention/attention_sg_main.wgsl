// Attention over a read view, subgroup version: the `attention_sg` entry,
// appended to attention_common.wgsl and attention_sg.wgsl (which say what it
// computes and why it is shaped so).
//
// One workgroup of 64 invocations (8 subgroups) per (16 query rows, KV head).
// Per tile of 64 keys: invocation i scores key i against the 16 rows; row
// maxima and sums are combined across subgroups through workgroup memory;
// then invocation i accumulates output vec4 i of all 16 rows over the tile's
// 64 keys (online softmax). Three barriers per tile.

// Subgroups per key group of the P·V (1, 2, 4 or 8; at least dh/32): set by
// the host from the head dim.
override PV_GROUP: u32 = 8u;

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
    // P·V in key groups of PV_GROUP subgroups: group kg sums the tile's keys
    // kg·8·PV_GROUP … (kg+1)·8·PV_GROUP − 1 and invocation lid owns output
    // vec4 lid % (8·PV_GROUP) of every row (lanes past the head's vec4s
    // repeat the last one; their sums are dropped). PV_GROUP = 8: one group,
    // every invocation over all 64 keys (the first version); smaller heads
    // take fewer subgroups per group, so no lane sums a vec4 nobody needs.
    let glanes = 8u * PV_GROUP;
    let kg0 = (lid / glanes) * glanes;
    let d = min(lid % glanes, chunks() - 1u);
    var o = acc_scale(st.o, alpha);
    for (var i = 0u; i < glanes; i += 8u) {
        let k0 = kg0 + i;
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

// With several key groups (PV_GROUP < 8): each group's partial sums of
// every row go through workgroup memory (`sq`, whose queries are no longer
// read), and invocation e sums element e of the rows' outputs over the groups.
fn sg_store_groups(row0: u32, kvh: u32, lid: u32, ok: u32, o: Acc16, l: R16, m: R16) {
    let glanes = 8u * PV_GROUP;
    let groups = 8u / PV_GROUP;
    let ch = chunks();
    let gl = lid % glanes;
    let at = (lid / glanes) * SR * ch + gl;
    workgroupBarrier();   // every subgroup is done reading sq
    if (gl < ch) {
        sq[at] = o.o0; sq[at + ch] = o.o1; sq[at + 2u * ch] = o.o2; sq[at + 3u * ch] = o.o3;
        sq[at + 4u * ch] = o.o4; sq[at + 5u * ch] = o.o5; sq[at + 6u * ch] = o.o6; sq[at + 7u * ch] = o.o7;
        sq[at + 8u * ch] = o.o8; sq[at + 9u * ch] = o.o9; sq[at + 10u * ch] = o.o10; sq[at + 11u * ch] = o.o11;
        sq[at + 12u * ch] = o.o12; sq[at + 13u * ch] = o.o13; sq[at + 14u * ch] = o.o14; sq[at + 15u * ch] = o.o15;
    }
    if (lid == 0u) {
        sred[0] = l.a; sred[1] = l.b; sred[2] = l.c; sred[3] = l.d;
        sred[4] = m.a; sred[5] = m.b; sred[6] = m.c; sred[7] = m.d;
    }
    workgroupBarrier();
    let g = group_size();
    for (var e = lid; e < SR * ch; e += SK) {
        let r = e / ch;
        let c = e % ch;
        let rr = row0 + r;
        if (rr >= p.nq * g) { continue; }
        var sum = vec4<f32>(0.0);
        for (var k = 0u; k < groups; k++) { sum += sq[k * SR * ch + e]; }
        let lr = sred[r / 4u][r % 4u];
        let mr = sred[4u + r / 4u][r % 4u];
        let valid = ((ok >> r) & 1u) != 0u;
        let qi = rr / g;
        let h = kvh * g + rr % g;
        out[(qi * p.nh + h) * ch + c] = select(vec4<f32>(0.0), sum / lr, valid && lr > 0.0);
        if (c == 0u) { lse[qi * p.nh + h] = select(NEG_INF, mr + log(lr), valid); }
    }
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
    if (PV_GROUP < 8u) {
        sg_store_groups(row0, kvh, lid, ok, o, l, m);
        return;
    }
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
