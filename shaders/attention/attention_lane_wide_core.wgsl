// The one-softmax-per-lane attention for head dims over 32 (up to 256): what its
// attention (attention_sg_lane_wide.wgsl) and statistics
// (attention_sg_lane_wide_stats.wgsl) passes share. Appended to
// attention_common.wgsl, attention_sg.wgsl, lane.wgsl and
// attention_lane_key.wgsl. Nothing of a head vector is held whole: it is
// walked a vec4 at a time (c), half a at c, half b at HC + c, roped as read.

// Vec4s in half a head vector (dh/8), 1…32: set by the host.
override HC: u32 = 16u;

// Row r of the workgroup's KV head: (q/out base, rope row base, exists,
// valid, the state token).
struct WideRow { base: u32, pr: u32, live: bool, ok: bool, state: bool }

fn wide_row(r: u32, kvh: u32, n_view: u32) -> WideRow {
    let g = group_size();
    if (r >= p.nq * g) { return WideRow(0u, 0u, false, false, false); }
    let qi = r / g;
    let rank = own_rank[qi];
    let base = (qi * p.nh + kvh * g + r % g) * chunks();
    if (rank == INVALID) { return WideRow(base, 0u, true, false, false); }
    let pr = min(n_view + rank, p.rope_rows - 1u) * chunks();
    return WideRow(base, pr, true, true, qi == 0u && p.state_first != 0u);
}

// A row's query at vec4 c of both halves, roped: (half a, half b).
struct QPair { a: vec4<f32>, b: vec4<f32> }

fn q_at(base: u32, pr: u32, c: u32) -> QPair {
    let x = q[base + c];
    let y = q[base + HC + c];
    let cs = rope[pr + c];
    let sn = rope[pr + HC + c];
    return QPair(x * cs - y * sn, y * cs + x * sn);
}

// Four rows' queries at vec4 c.
struct Q4 { r0: QPair, r1: QPair, r2: QPair, r3: QPair }

fn q4_at(base: vec4<u32>, pr: vec4<u32>, c: u32) -> Q4 {
    return Q4(q_at(base.x, pr.x, c), q_at(base.y, pr.y, c), q_at(base.z, pr.z, c), q_at(base.w, pr.w, c));
}

fn qdot(x: QPair, ka: vec4<f32>, kb: vec4<f32>) -> f32 { return dot(x.a, ka) + dot(x.b, kb); }

// The 8 rows' partial scores against lane i's key vec4s c (or, in the
// statistics pass, the lane's 8 keys' against lane i's row).
fn key_dot(qa: Q4, qb: Q4, ka: vec4<f32>, kb: vec4<f32>, i: u32) -> Val8 {
    let a = b4(ka, i);
    let b = b4(kb, i);
    return Val8(vec4(qdot(qa.r0, a, b), qdot(qa.r1, a, b), qdot(qa.r2, a, b), qdot(qa.r3, a, b)),
                vec4(qdot(qb.r0, a, b), qdot(qb.r1, a, b), qdot(qb.r2, a, b), qdot(qb.r3, a, b)));
}

// Where a lane's key starts in K and V, its rope row, its flags (lane_key's).
struct KeyRef { k: u32, v: u32, pr: u32, flags: u32 }

fn key_ref(own: bool, j: u32, kvh: u32, n_view: u32) -> KeyRef {
    let key = lane_key(own, j, kvh, n_view);
    return KeyRef(select(p.k_off, own_k_off(), own) + key.x, select(p.v_off, own_v_off(), own) + key.x,
                  min(key.y, p.rope_rows - 1u) * chunks(), key.z);
}

// vec4s c of both halves of the key at k (K or own K) with its rope row at pr, roped.
fn kp_at(own: bool, k: u32, pr: u32, c: u32) -> QPair {
    let x = lane_load(own, true, k + c);
    let y = lane_load(own, true, k + HC + c);
    let cs = rope[pr + c];
    let sn = rope[pr + HC + c];
    return QPair(x * cs - y * sn, y * cs + x * sn);
}

fn k_at(own: bool, kr: KeyRef, c: u32) -> QPair { return kp_at(own, kr.k, kr.pr, c); }

// The 8 rows' scores against the 8 lanes' keys (or 8 keys' against the 8
// lanes' rows), plus their parts at one vec4.
fn tile_add(s: Tile8, qa: Q4, qb: Q4, k: QPair) -> Tile8 {
    return Tile8(val8_add(s.s0, key_dot(qa, qb, k.a, k.b, 0u)), val8_add(s.s1, key_dot(qa, qb, k.a, k.b, 1u)),
                 val8_add(s.s2, key_dot(qa, qb, k.a, k.b, 2u)), val8_add(s.s3, key_dot(qa, qb, k.a, k.b, 3u)),
                 val8_add(s.s4, key_dot(qa, qb, k.a, k.b, 4u)), val8_add(s.s5, key_dot(qa, qb, k.a, k.b, 5u)),
                 val8_add(s.s6, key_dot(qa, qb, k.a, k.b, 6u)), val8_add(s.s7, key_dot(qa, qb, k.a, k.b, 7u)));
}
