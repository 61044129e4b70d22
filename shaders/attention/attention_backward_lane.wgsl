// dQ of the attention's input gradient in the one-softmax-per-lane layout,
// head dims up to 32: the part the `lane` and `sg-lane` versions share.
// Appended to attention_common.wgsl, lane_softmax.wgsl,
// attention_lane_key.wgsl, attention_lane_core.wgsl, attention_lane_rows.wgsl
// (the rows a lane owns, its keys) and attention_backward.wgsl (what it
// computes, the bindings, the entry), and followed by the version's file,
// which defines dq_keys (how a lane gets the keys):
//   attention_backward_lane_keys.wgsl  every lane loads every key
//   attention_backward_sg_lane.wgsl    8-lane subgroups: lane i loads key i
//                                      of a tile of 8, the rest by broadcast
//
// As the forward attention_lane.wgsl and attention_sg_lane.wgsl: a block of
// 64 query rows of one KV head's group per workgroup, lane i owning rows
// 8i…8i+7 — their roped queries, dO, lse, D and roped dQ sums in registers
// — so each key's K, V and RoPE rows feed 64 rows. With the saved lse there
// is no running softmax: a key's ds is final when its scores are.

// Rows per workgroup: 8 lanes × 8 rows.
const DQ_ROWS: u32 = 64u;

// A lane's rows' dO, lse and D (zeros for rows that are not valid queries).
struct Grad4 { d: Rows4, lse: vec4<f32>, delta: vec4<f32> }

// Row r's dO (unroped) and its lse and D = dO·out.
struct GradRow { d: Head, lse: f32, delta: f32 }

fn grad_row(r: u32, kvh: u32) -> GradRow {
    let g = group_size();
    var row = GradRow(Head(Half(), Half()), 0.0, 0.0);
    if (r >= p.nq * g) { return row; }
    let qi = r / g;
    if (own_rank[qi] == INVALID) { return row; }
    let h = kvh * g + r % g;
    let base = q_index(qi, h);
    row.d = Head(half_at_dout(base), half_at_dout(base + HC));
    row.lse = fwd_lse[qi * p.nh + h];
    row.delta = row_delta(qi, h);
    return row;
}

fn half_at_dout(at: u32) -> Half {
    var h = Half();
    h.c0 = dout[at];
    if (HC > 1u) { h.c1 = dout[at + 1u]; }
    if (HC > 2u) { h.c2 = dout[at + 2u]; }
    if (HC > 3u) { h.c3 = dout[at + 3u]; }
    if (HC > 4u) { h.c4 = dout[at + 4u]; }
    if (HC > 5u) { h.c5 = dout[at + 5u]; }
    if (HC > 6u) { h.c6 = dout[at + 6u]; }
    if (HC > 7u) { h.c7 = dout[at + 7u]; }
    return h;
}

fn grad_rows(r0: u32, kvh: u32) -> Grad4 {
    let x0 = grad_row(r0, kvh);
    let x1 = grad_row(r0 + 1u, kvh);
    let x2 = grad_row(r0 + 2u, kvh);
    let x3 = grad_row(r0 + 3u, kvh);
    return Grad4(Rows4(x0.d, x1.d, x2.d, x3.d), vec4(x0.lse, x1.lse, x2.lse, x3.lse),
                 vec4(x0.delta, x1.delta, x2.delta, x3.delta));
}

// dO·v of four rows.
fn dp4(d: Rows4, v: Head) -> vec4<f32> {
    return vec4(hdot(d.r0, v), hdot(d.r1, v), hdot(d.r2, v), hdot(d.r3, v));
}

// The four rows' ds against one key: p·(dO·v − D)·scale, p = exp(s − lse)
// (0 where the row may not see the key: s is NEG_INF there).
fn ds4(s: vec4<f32>, g: Grad4, v: Head, scale: f32) -> vec4<f32> {
    let pr = select(vec4<f32>(0.0), exp(s - g.lse), s > vec4<f32>(LANE_NEG));
    return pr * (dp4(g.d, v) - g.delta) * scale;
}

// A key (K roped, V, flags as lane_key's) folded into the lane's dQ sums.
fn dq_fold(k: Head, v: Head, f: u32, q: Lane8, rf: RowFlags, ga: Grad4, gb: Grad4, acc: Lane8,
           scale: f32) -> Lane8 {
    let s = scores_at(q, k, f, rf);
    let one = vec4<f32>(1.0);
    return Lane8(pv4(acc.a, one, ds4(s.a, ga, v, scale), k), pv4(acc.b, one, ds4(s.b, gb, v, scale), k));
}

// Row r's dQ: its roped sum rotated back (RoPE's transpose). A row that is
// not a valid query saw no key: its sum, and so its dQ, is zero.
fn dq_store(r: u32, kvh: u32, n_view: u32, acc: Head) {
    let g = group_size();
    if (r >= p.nq * g) { return; }
    let qi = r / g;
    let base = q_index(qi, kvh * g + r % g);
    let pr = min(n_view + own_rank[qi], p.rope_rows - 1u) * chunks();
    let sn = half_at(false, false, pr + HC);
    // rot(x, y, cos, −sin) = (x·cos + y·sin, y·cos − x·sin).
    let o = rot(acc.a, acc.b, half_at(false, false, pr), half_scale(sn, -1.0));
    let hc = HC;
    dq[base] = o.a.c0;
    dq[base + hc] = o.b.c0;
    if (HC > 1u) { dq[base + 1u] = o.a.c1; dq[base + hc + 1u] = o.b.c1; }
    if (HC > 2u) { dq[base + 2u] = o.a.c2; dq[base + hc + 2u] = o.b.c2; }
    if (HC > 3u) { dq[base + 3u] = o.a.c3; dq[base + hc + 3u] = o.b.c3; }
    if (HC > 4u) { dq[base + 4u] = o.a.c4; dq[base + hc + 4u] = o.b.c4; }
    if (HC > 5u) { dq[base + 5u] = o.a.c5; dq[base + hc + 5u] = o.b.c5; }
    if (HC > 6u) { dq[base + 6u] = o.a.c6; dq[base + hc + 6u] = o.b.c6; }
    if (HC > 7u) { dq[base + 7u] = o.a.c7; dq[base + hc + 7u] = o.b.c7; }
}

fn dq_store4(r0: u32, kvh: u32, n_view: u32, acc: Rows4) {
    dq_store(r0, kvh, n_view, acc.r0);
    dq_store(r0 + 1u, kvh, n_view, acc.r1);
    dq_store(r0 + 2u, kvh, n_view, acc.r2);
    dq_store(r0 + 3u, kvh, n_view, acc.r3);
}

// dQ of the 8 rows lane `lane` owns in block b of KV head kvh's group rows:
// the view's keys, then the own tokens'.
fn dq_block(b: u32, kvh: u32, lane: u32) {
    let n_view = view_len[0];
    let r0 = b * DQ_ROWS + 8u * lane;
    let rows = lane_start(r0, kvh, n_view);
    let ga = grad_rows(r0, kvh);
    let gb = grad_rows(r0 + 4u, kvh);
    let scale = inverseSqrt(f32(p.dh));
    let z = Head(Half(), Half());
    var acc = Lane8(Rows4(z, z, z, z), Rows4(z, z, z, z));
    acc = dq_keys(false, n_view, lane, kvh, n_view, rows, ga, gb, acc, scale);
    acc = dq_keys(true, p.nq, lane, kvh, n_view, rows, ga, gb, acc, scale);
    dq_store4(r0, kvh, n_view, acc.a);
    dq_store4(r0 + 4u, kvh, n_view, acc.b);
}
