// The one-softmax-per-lane attention's pass and outputs, for
// attention_lane_core.wgsl's layout: appended to the attention's modules
// only, after attention_lane_rows.wgsl and the entry's file
// (attention_sg_lane.wgsl or attention_lane.wgsl, which define key_tile).

// A row's output, o·inv, at vec4 `base` of `out`.
fn head_store(base: u32, o: Head, inv: f32) {
    let hc = HC;
    out[base] = o.a.c0 * inv;
    out[base + hc] = o.b.c0 * inv;
    if (HC > 1u) { out[base + 1u] = o.a.c1 * inv; out[base + hc + 1u] = o.b.c1 * inv; }
    if (HC > 2u) { out[base + 2u] = o.a.c2 * inv; out[base + hc + 2u] = o.b.c2 * inv; }
    if (HC > 3u) { out[base + 3u] = o.a.c3 * inv; out[base + hc + 3u] = o.b.c3 * inv; }
    if (HC > 4u) { out[base + 4u] = o.a.c4 * inv; out[base + hc + 4u] = o.b.c4 * inv; }
    if (HC > 5u) { out[base + 5u] = o.a.c5 * inv; out[base + hc + 5u] = o.b.c5 * inv; }
    if (HC > 6u) { out[base + 6u] = o.a.c6 * inv; out[base + hc + 6u] = o.b.c6 * inv; }
    if (HC > 7u) { out[base + 7u] = o.a.c7 * inv; out[base + hc + 7u] = o.b.c7 * inv; }
}

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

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

fn put_rows(r0: u32, kvh: u32, ok: vec4<bool>, m: vec4<f32>, l: vec4<f32>, o: Rows4) {
    put_row(r0, kvh, ok.x, m.x, l.x, o.r0);
    put_row(r0 + 1u, kvh, ok.y, m.y, l.y, o.r1);
    put_row(r0 + 2u, kvh, ok.z, m.z, l.z, o.r2);
    put_row(r0 + 3u, kvh, ok.w, m.w, l.w, o.r3);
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
