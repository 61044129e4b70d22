// Attention over a read view, subgroup version with one softmax per lane:
// the `attention_sg_lane` entry, appended to attention_common.wgsl (what it
// computes, the bindings), attention_sg.wgsl (why lavapipe wants this shape),
// lane.wgsl, attention_lane_key.wgsl and attention_lane_core.wgsl (head
// dims up to 64; the host sends it those up to 32), and followed by
// attention_lane_core_out.wgsl (head_store). attention_sg_lane_wide.wgsl
// runs larger head dims.
//
// One workgroup of 8 invocations — one subgroup — per (64 query rows, KV
// head): lane i owns rows 8i…8i+7, their roped queries, their running max,
// sum and output, all in registers. Per tile of 8 keys lane i loads key
// j0 + i (K roped, V) — the only loads in the key loop, each value loaded by
// one lane and feeding 64 rows — and the tile's 8 keys reach every lane by
// subgroupBroadcast, so each lane runs a plain online softmax over its rows:
// no barrier, no workgroup memory, no cross-lane reduction (llvmpipe runs
// those as per-lane loops). Per tile a row takes one max over the tile's 8
// scores, one rescale and 8 exps.

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

// A lane's four rows.
struct Rows4 { r0: Head, r1: Head, r2: Head, r3: Head }

// A lane's eight rows, in two blocks of four (rows 0–3 in a, 4–7 in b), and
// one value per row.
struct Lane8 { a: Rows4, b: Rows4 }

// A lane's running softmax: its rows' max and sum, and outputs.
struct Lane { m: Val8, l: Val8, o: Lane8 }

fn scores4(q: Rows4, k: Head, vis: vec4<bool>) -> vec4<f32> {
    let s = vec4(hdot(q.r0, k), hdot(q.r1, k), hdot(q.r2, k), hdot(q.r3, k));
    return select(vec4<f32>(NEG_INF), s, vis);
}

// The eight rows' scores against lane i's key (flags: bit 0 the key exists,
// bit 1 it is an own token the state token may not see), NEG_INF where a row
// may not see it.
fn lane_scores(q: Lane8, k: Head, i: u32, flags: u32, rf: RowFlags) -> Val8 {
    let kk = b_head(k, i);
    let f = b1(flags, i);
    let exists = vec4<bool>((f & 1u) != 0u);
    let hidden = vec4<bool>((f & 2u) != 0u);
    return Val8(scores4(q.a, kk, rf.ok_a & exists & !(hidden & rf.st_a)),
              scores4(q.b, kk, rf.ok_b & exists & !(hidden & rf.st_b)));
}

fn pv4(o: Rows4, a: vec4<f32>, p: vec4<f32>, v: Head) -> Rows4 {
    return Rows4(head_fma(o.r0, a.x, p.x, v), head_fma(o.r1, a.y, p.y, v),
                 head_fma(o.r2, a.z, p.z, v), head_fma(o.r3, a.w, p.w, v));
}

// o·a + p·(lane i's V), per row.
fn lane_pv(o: Lane8, a: Val8, p: Val8, v: Head, i: u32) -> Lane8 {
    let vv = b_head(v, i);
    return Lane8(pv4(o.a, a.a, p.a, vv), pv4(o.b, a.b, p.b, vv));
}

// The tile's 8 keys from j0 (lane i loads key j0 + i) folded into the lane's rows.
fn lane_tile(own: bool, j0: u32, st: Lane, q: Lane8, rf: RowFlags, lane: u32, kvh: u32, n_view: u32) -> Lane {
    let key = lane_key(own, j0 + lane, kvh, n_view);
    let hc = HC;
    let koff = select(p.k_off, own_k_off(), own);
    let voff = select(p.v_off, own_v_off(), own);
    let pr = min(key.y, p.rope_rows - 1u) * chunks();
    let k = rot(half_at(own, true, koff + key.x), half_at(own, true, koff + key.x + hc),
                half_at(false, false, pr), half_at(false, false, pr + hc));
    let v = Head(half_at(own, true, voff + key.x), half_at(own, true, voff + key.x + hc));
    let s0 = lane_scores(q, k, 0u, key.z, rf);
    let s1 = lane_scores(q, k, 1u, key.z, rf);
    let s2 = lane_scores(q, k, 2u, key.z, rf);
    let s3 = lane_scores(q, k, 3u, key.z, rf);
    let s4 = lane_scores(q, k, 4u, key.z, rf);
    let s5 = lane_scores(q, k, 5u, key.z, rf);
    let s6 = lane_scores(q, k, 6u, key.z, rf);
    let s7 = lane_scores(q, k, 7u, key.z, rf);
    let sm = lane_softmax(st.m, st.l, Tile8(s0, s1, s2, s3, s4, s5, s6, s7));
    let one = Val8(vec4<f32>(1.0), vec4<f32>(1.0));
    var o = lane_pv(st.o, sm.alpha, sm.p.s0, v, 0u);
    o = lane_pv(o, one, sm.p.s1, v, 1u);
    o = lane_pv(o, one, sm.p.s2, v, 2u);
    o = lane_pv(o, one, sm.p.s3, v, 3u);
    o = lane_pv(o, one, sm.p.s4, v, 4u);
    o = lane_pv(o, one, sm.p.s5, v, 5u);
    o = lane_pv(o, one, sm.p.s6, v, 6u);
    o = lane_pv(o, one, sm.p.s7, v, 7u);
    return Lane(sm.m, sm.l, o);
}

fn put_row(r: u32, kvh: u32, ok: bool, m: f32, l: f32, o: Head) {
    let g = group_size();
    if (r >= p.nq * g) { return; }
    let qi = r / g;
    let h = kvh * g + r % g;
    let base = (qi * p.nh + h) * chunks();
    let good = ok && l > 0.0;
    head_store(base, o, select(0.0, 1.0 / l, good));
    lse[qi * p.nh + h] = select(NEG_INF, m + log(l), ok);
}

fn lane_rows(r0: u32, kvh: u32, n_view: u32) -> array<QRow, 4> {
    return array<QRow, 4>(lane_row(r0, kvh, n_view), lane_row(r0 + 1u, kvh, n_view),
                          lane_row(r0 + 2u, kvh, n_view), lane_row(r0 + 3u, kvh, n_view));
}

fn put_rows(r0: u32, kvh: u32, ok: vec4<bool>, m: vec4<f32>, l: vec4<f32>, o: Rows4) {
    put_row(r0, kvh, ok.x, m.x, l.x, o.r0);
    put_row(r0 + 1u, kvh, ok.y, m.y, l.y, o.r1);
    put_row(r0 + 2u, kvh, ok.z, m.z, l.z, o.r2);
    put_row(r0 + 3u, kvh, ok.w, m.w, l.w, o.r3);
}

@compute @workgroup_size(8)
fn attention_sg_lane(
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let kvh = wg.y;
    let n_view = view_len[0];
    let r0 = wg.x * LANE_ROWS + 8u * lane;
    let xa = lane_rows(r0, kvh, n_view);
    let xb = lane_rows(r0 + 4u, kvh, n_view);
    let q = Lane8(Rows4(xa[0].h, xa[1].h, xa[2].h, xa[3].h), Rows4(xb[0].h, xb[1].h, xb[2].h, xb[3].h));
    let rf = RowFlags(vec4(xa[0].ok, xa[1].ok, xa[2].ok, xa[3].ok), vec4(xb[0].ok, xb[1].ok, xb[2].ok, xb[3].ok),
                      vec4(xa[0].state, xa[1].state, xa[2].state, xa[3].state),
                      vec4(xb[0].state, xb[1].state, xb[2].state, xb[3].state));
    let z = Head(Half(), Half());
    let z4 = Rows4(z, z, z, z);
    let n = Val8(vec4<f32>(NEG_INF), vec4<f32>(NEG_INF));
    var st = Lane(n, Val8(vec4<f32>(0.0), vec4<f32>(0.0)), Lane8(z4, z4));
    for (var j0 = 0u; j0 < n_view; j0 += 8u) {
        st = lane_tile(false, j0, st, q, rf, lane, kvh, n_view);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += 8u) {
        st = lane_tile(true, j0, st, q, rf, lane, kvh, n_view);
    }
    put_rows(r0, kvh, rf.ok_a, st.m.a, st.l.a, st.o.a);
    put_rows(r0 + 4u, kvh, rf.ok_b, st.m.b, st.l.b, st.o.b);
}
