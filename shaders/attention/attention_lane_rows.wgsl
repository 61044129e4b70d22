// The rows of the one-softmax-per-lane attention (attention_lane_core.wgsl's
// layout, head dims up to 32): a lane's 8 query rows, their running softmax,
// their scores and P·V against one key, and their outputs. Shared by the
// subgroup entry (attention_sg_lane.wgsl, keys broadcast from the lane that
// loaded them) and the one without subgroups (attention_lane.wgsl, every lane
// loads every key).

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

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

// The lane's rows' outputs and lse, rows r0…r0+7.
fn lane_finish(r0: u32, kvh: u32, rf: RowFlags, st: Lane) {
    put_rows(r0, kvh, rf.ok_a, st.m.a, st.l.a, st.o.a);
    put_rows(r0 + 4u, kvh, rf.ok_b, st.m.b, st.l.b, st.o.b);
}

// The whole pass of lane `lane` of workgroup `wg`: its 8 rows against the
// view's keys, then the own tokens', 8 a tile through key_tile (the entry's
// file defines it: by broadcast, or every lane loading every key).
fn lane_attention(lane: u32, wg: vec3<u32>) {
    resolve_offsets();
    let kvh = wg.y;
    let n_view = view_len[0];
    let r0 = wg.x * LANE_ROWS + 8u * lane;
    let rows = lane_start(r0, kvh, n_view);
    let q = rows.q;
    let rf = rows.rf;
    var st = lane_empty();
    for (var j0 = 0u; j0 < n_view; j0 += 8u) {
        st = key_tile(false, j0, st, q, rf, lane, kvh, n_view);
    }
    for (var j0 = 0u; j0 < p.nq; j0 += 8u) {
        st = key_tile(true, j0, st, q, rf, lane, kvh, n_view);
    }
    lane_finish(r0, kvh, rf, st);
}
