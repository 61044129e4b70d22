// The one-softmax-per-lane attention's head vectors and query rows for head
// dims up to 64: appended to attention_common.wgsl, lane_softmax.wgsl and
// attention_lane_key.wgsl (and, in the subgroup modules, attention_sg.wgsl,
// lane.wgsl and attention_lane_bcast.wgsl), and followed by
// attention_sg_lane.wgsl (the attention), attention_lane.wgsl (the same
// without subgroups) or attention_sg_lane_stats.wgsl (the ā statistics). The host sends it head dims up to its
// LANE_MAX_HEAD_DIM (32); wider ones run attention_sg_lane_wide.wgsl.

// Vec4s in half a head vector (dh/8), 1…8: set by the host.
override HC: u32 = 2u;

// Half a head vector (HC vec4s; the rest stay zero) and a whole one in the
// rotate-half layout: a = dims 0…dh/2−1, b = dims dh/2…dh−1.
struct Half { c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>, c3: vec4<f32>,
              c4: vec4<f32>, c5: vec4<f32>, c6: vec4<f32>, c7: vec4<f32> }
struct Head { a: Half, b: Half }

fn half_at(buf_own: bool, ring: bool, at: u32) -> Half {
    var h = Half();
    h.c0 = lane_load(buf_own, ring, at);
    if (HC > 1u) { h.c1 = lane_load(buf_own, ring, at + 1u); }
    if (HC > 2u) { h.c2 = lane_load(buf_own, ring, at + 2u); }
    if (HC > 3u) { h.c3 = lane_load(buf_own, ring, at + 3u); }
    if (HC > 4u) { h.c4 = lane_load(buf_own, ring, at + 4u); }
    if (HC > 5u) { h.c5 = lane_load(buf_own, ring, at + 5u); }
    if (HC > 6u) { h.c6 = lane_load(buf_own, ring, at + 6u); }
    if (HC > 7u) { h.c7 = lane_load(buf_own, ring, at + 7u); }
    return h;
}

// x·cos − y·sin and y·cos + x·sin, per vec4: RoPE's rotate-half.
fn rot(x: Half, y: Half, cs: Half, sn: Half) -> Head {
    return Head(Half(x.c0 * cs.c0 - y.c0 * sn.c0, x.c1 * cs.c1 - y.c1 * sn.c1,
                     x.c2 * cs.c2 - y.c2 * sn.c2, x.c3 * cs.c3 - y.c3 * sn.c3,
                     x.c4 * cs.c4 - y.c4 * sn.c4, x.c5 * cs.c5 - y.c5 * sn.c5,
                     x.c6 * cs.c6 - y.c6 * sn.c6, x.c7 * cs.c7 - y.c7 * sn.c7),
                Half(y.c0 * cs.c0 + x.c0 * sn.c0, y.c1 * cs.c1 + x.c1 * sn.c1,
                     y.c2 * cs.c2 + x.c2 * sn.c2, y.c3 * cs.c3 + x.c3 * sn.c3,
                     y.c4 * cs.c4 + x.c4 * sn.c4, y.c5 * cs.c5 + x.c5 * sn.c5,
                     y.c6 * cs.c6 + x.c6 * sn.c6, y.c7 * cs.c7 + x.c7 * sn.c7));
}

fn half_scale(x: Half, a: f32) -> Half {
    return Half(x.c0 * a, x.c1 * a, x.c2 * a, x.c3 * a, x.c4 * a, x.c5 * a, x.c6 * a, x.c7 * a);
}

fn hdot(x: Head, y: Head) -> f32 {
    var s = dot(x.a.c0, y.a.c0) + dot(x.b.c0, y.b.c0);
    if (HC > 1u) { s += dot(x.a.c1, y.a.c1) + dot(x.b.c1, y.b.c1); }
    if (HC > 2u) { s += dot(x.a.c2, y.a.c2) + dot(x.b.c2, y.b.c2); }
    if (HC > 3u) { s += dot(x.a.c3, y.a.c3) + dot(x.b.c3, y.b.c3); }
    if (HC > 4u) { s += dot(x.a.c4, y.a.c4) + dot(x.b.c4, y.b.c4); }
    if (HC > 5u) { s += dot(x.a.c5, y.a.c5) + dot(x.b.c5, y.b.c5); }
    if (HC > 6u) { s += dot(x.a.c6, y.a.c6) + dot(x.b.c6, y.b.c6); }
    if (HC > 7u) { s += dot(x.a.c7, y.a.c7) + dot(x.b.c7, y.b.c7); }
    return s;
}

// o·a + p·v.
fn half_fma(o: Half, a: f32, p: f32, v: Half) -> Half {
    var r = Half();
    r.c0 = o.c0 * a + p * v.c0;
    if (HC > 1u) { r.c1 = o.c1 * a + p * v.c1; }
    if (HC > 2u) { r.c2 = o.c2 * a + p * v.c2; }
    if (HC > 3u) { r.c3 = o.c3 * a + p * v.c3; }
    if (HC > 4u) { r.c4 = o.c4 * a + p * v.c4; }
    if (HC > 5u) { r.c5 = o.c5 * a + p * v.c5; }
    if (HC > 6u) { r.c6 = o.c6 * a + p * v.c6; }
    if (HC > 7u) { r.c7 = o.c7 * a + p * v.c7; }
    return r;
}

fn head_fma(o: Head, a: f32, p: f32, v: Head) -> Head {
    return Head(half_fma(o.a, a, p, v.a), half_fma(o.b, a, p, v.b));
}

// Row r's query (roped at its position, scaled by 1/sqrt(dh)), zeros if it
// does not exist or its query is invalid; x: valid, y: the state token.
struct QRow { h: Head, ok: bool, state: bool }

fn lane_row(r: u32, kvh: u32, n_view: u32) -> QRow {
    let g = group_size();
    var row = QRow(Head(Half(), Half()), false, false);
    if (r >= p.nq * g) { return row; }
    let qi = r / g;
    let rank = own_rank[qi];
    if (rank == INVALID) { return row; }
    let hc = HC;
    let base = (qi * p.nh + kvh * g + r % g) * chunks();
    let pr = min(n_view + rank, p.rope_rows - 1u) * chunks();
    var a = Half();
    var b = Half();
    a.c0 = q[base];
    b.c0 = q[base + hc];
    if (HC > 1u) { a.c1 = q[base + 1u]; b.c1 = q[base + hc + 1u]; }
    if (HC > 2u) { a.c2 = q[base + 2u]; b.c2 = q[base + hc + 2u]; }
    if (HC > 3u) { a.c3 = q[base + 3u]; b.c3 = q[base + hc + 3u]; }
    if (HC > 4u) { a.c4 = q[base + 4u]; b.c4 = q[base + hc + 4u]; }
    if (HC > 5u) { a.c5 = q[base + 5u]; b.c5 = q[base + hc + 5u]; }
    if (HC > 6u) { a.c6 = q[base + 6u]; b.c6 = q[base + hc + 6u]; }
    if (HC > 7u) { a.c7 = q[base + 7u]; b.c7 = q[base + hc + 7u]; }
    let h = rot(a, b, half_at(false, false, pr), half_at(false, false, pr + hc));
    let sc = inverseSqrt(f32(p.dh));
    row.h = Head(half_scale(h.a, sc), half_scale(h.b, sc));
    row.ok = true;
    row.state = qi == 0u && p.state_first != 0u;
    return row;
}
