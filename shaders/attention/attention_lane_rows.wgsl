// The rows of the one-softmax-per-lane attention (attention_lane_core.wgsl's
// layout, head dims up to 32): a lane's 8 query rows, their running softmax,
// their scores and P·V against one key. No bindings of its own: shared by
// the subgroup entry (attention_sg_lane.wgsl, keys broadcast from the lane
// that loaded them), the one without subgroups (attention_lane.wgsl, every
// lane loads every key), both followed by attention_lane_core_out.wgsl (the
// pass and its outputs), and the input gradient's dQ
// (attention_backward_lane.wgsl).

// A lane's four rows.
struct Rows4 { r0: Head, r1: Head, r2: Head, r3: Head }

// A lane's eight rows, in two blocks of four (rows 0–3 in a, 4–7 in b), and
// one value per row.
struct Lane8 { a: Rows4, b: Rows4 }

// A lane's running softmax: its rows' max and sum, and outputs.
struct Lane { m: Val8, l: Val8, o: Lane8 }

// Key j of a tile: its K roped at its position, its V, its flags (lane_key).
struct KeyRow { k: Head, v: Head, f: u32 }

fn key_row(own: bool, j: u32, kvh: u32, n_view: u32) -> KeyRow {
    let key = lane_key(own, j, kvh, n_view);
    let hc = HC;
    let koff = select(p.k_off, own_k_off(), own);
    let voff = select(p.v_off, own_v_off(), own);
    let pr = min(key.y, p.rope_rows - 1u) * chunks();
    let k = rot(half_at(own, true, koff + key.x), half_at(own, true, koff + key.x + hc),
                half_at(false, false, pr), half_at(false, false, pr + hc));
    let v = Head(half_at(own, true, voff + key.x), half_at(own, true, voff + key.x + hc));
    return KeyRow(k, v, key.z);
}

fn scores4(q: Rows4, k: Head, vis: vec4<bool>) -> vec4<f32> {
    let s = vec4(hdot(q.r0, k), hdot(q.r1, k), hdot(q.r2, k), hdot(q.r3, k));
    return select(vec4<f32>(NEG_INF), s, vis);
}

// The eight rows' scores against a key k (flags: bit 0 the key exists, bit 1
// it is an own token the state token may not see), NEG_INF where a row may
// not see it.
fn scores_at(q: Lane8, k: Head, f: u32, rf: RowFlags) -> Val8 {
    let exists = vec4<bool>((f & 1u) != 0u);
    let hidden = vec4<bool>((f & 2u) != 0u);
    return Val8(scores4(q.a, k, rf.ok_a & exists & !(hidden & rf.st_a)),
              scores4(q.b, k, rf.ok_b & exists & !(hidden & rf.st_b)));
}

fn pv4(o: Rows4, a: vec4<f32>, p: vec4<f32>, v: Head) -> Rows4 {
    return Rows4(head_fma(o.r0, a.x, p.x, v), head_fma(o.r1, a.y, p.y, v),
                 head_fma(o.r2, a.z, p.z, v), head_fma(o.r3, a.w, p.w, v));
}

// o·a + p·v, per row.
fn pv_at(o: Lane8, a: Val8, p: Val8, v: Head) -> Lane8 {
    return Lane8(pv4(o.a, a.a, p.a, v), pv4(o.b, a.b, p.b, v));
}

fn lane_rows(r0: u32, kvh: u32, n_view: u32) -> array<QRow, 4> {
    return array<QRow, 4>(lane_row(r0, kvh, n_view), lane_row(r0 + 1u, kvh, n_view),
                          lane_row(r0 + 2u, kvh, n_view), lane_row(r0 + 3u, kvh, n_view));
}

// A lane's 8 rows: their roped queries and flags.
struct LaneRows { q: Lane8, rf: RowFlags }

fn lane_start(r0: u32, kvh: u32, n_view: u32) -> LaneRows {
    let xa = lane_rows(r0, kvh, n_view);
    let xb = lane_rows(r0 + 4u, kvh, n_view);
    let q = Lane8(Rows4(xa[0].h, xa[1].h, xa[2].h, xa[3].h), Rows4(xb[0].h, xb[1].h, xb[2].h, xb[3].h));
    let rf = RowFlags(vec4(xa[0].ok, xa[1].ok, xa[2].ok, xa[3].ok), vec4(xb[0].ok, xb[1].ok, xb[2].ok, xb[3].ok),
                      vec4(xa[0].state, xa[1].state, xa[2].state, xa[3].state),
                      vec4(xb[0].state, xb[1].state, xb[2].state, xb[3].state));
    return LaneRows(q, rf);
}

// The softmax of rows that have seen no key.
fn lane_empty() -> Lane {
    let z = Head(Half(), Half());
    let z4 = Rows4(z, z, z, z);
    let n = Val8(vec4<f32>(NEG_INF), vec4<f32>(NEG_INF));
    return Lane(n, Val8(vec4<f32>(0.0), vec4<f32>(0.0)), Lane8(z4, z4));
}
