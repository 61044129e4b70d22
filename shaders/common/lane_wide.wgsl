// The P·V half of the one-softmax-per-lane kernels that walk the head a
// vec4 at a time (attention_sg_lane_wide.wgsl, mha_lane_wide.wgsl): a
// lane's 8 rows keep their running output in `out` (the including module's
// binding, vec4s), and each tile of 32 keys (lane i holding keys i, 8 + i,
// 16 + i and 24 + i) is folded in with one read and one write of each
// output vec4. Appended after lane.wgsl.

fn tile_mul(t: Tile8, x: Val8) -> Tile8 {
    return Tile8(val8_mul(t.s0, x), val8_mul(t.s1, x), val8_mul(t.s2, x), val8_mul(t.s3, x),
                 val8_mul(t.s4, x), val8_mul(t.s5, x), val8_mul(t.s6, x), val8_mul(t.s7, x));
}

// The 8 lanes' V vec4s at one index, broadcast, as matrix columns (keys
// 0–3 in lo, 4–7 in hi): V·w is the weighted sum of them.
struct VM { lo: mat4x4<f32>, hi: mat4x4<f32> }

fn v_cast(x: vec4<f32>) -> VM {
    return VM(mat4x4<f32>(b4(x, 0u), b4(x, 1u), b4(x, 2u), b4(x, 3u)),
              mat4x4<f32>(b4(x, 4u), b4(x, 5u), b4(x, 6u), b4(x, 7u)));
}

// A tile's probabilities by row: a_lo[t] holds row t's (0–3) for keys 0–3,
// a_hi for keys 4–7; b_lo, b_hi rows 4–7.
struct PM { a_lo: mat4x4<f32>, a_hi: mat4x4<f32>, b_lo: mat4x4<f32>, b_hi: mat4x4<f32> }

fn p_rows(p: Tile8) -> PM {
    return PM(transpose(mat4x4<f32>(p.s0.a, p.s1.a, p.s2.a, p.s3.a)), transpose(mat4x4<f32>(p.s4.a, p.s5.a, p.s6.a, p.s7.a)),
              transpose(mat4x4<f32>(p.s0.b, p.s1.b, p.s2.b, p.s3.b)), transpose(mat4x4<f32>(p.s4.b, p.s5.b, p.s6.b, p.s7.b)));
}

// Row t (0–3) of a half's share of one 8-key group's P·V: the 8 keys' V
// vec4s weighted by the row's probabilities.
fn pv_a(v: VM, pm: PM, t: u32) -> vec4<f32> { return v.lo * pm.a_lo[t] + v.hi * pm.a_hi[t]; }
fn pv_b(v: VM, pm: PM, t: u32) -> vec4<f32> { return v.lo * pm.b_lo[t] + v.hi * pm.b_hi[t]; }

// out·a + a tile's P·V at one vec4 of a row, where the row exists.
fn out_fold(live: bool, at: u32, a: f32, add: vec4<f32>) {
    if (!live) { return; }
    out[at] = out[at] * a + add;
}

// Out · a + a tile's four 8-key groups' P·V at vec4 c of the lane's 8 rows
// (output bases at_a, at_b; live where the row exists).
fn pv_fold(at_a: vec4<u32>, at_b: vec4<u32>, live_a: vec4<bool>, live_b: vec4<bool>, c: u32, alpha: Val8,
           v0: VM, v1: VM, v2: VM, v3: VM, p0: PM, p1: PM, p2: PM, p3: PM) {
    out_fold(live_a.x, at_a.x + c, alpha.a.x, pv_a(v0, p0, 0u) + pv_a(v1, p1, 0u) + pv_a(v2, p2, 0u) + pv_a(v3, p3, 0u));
    out_fold(live_a.y, at_a.y + c, alpha.a.y, pv_a(v0, p0, 1u) + pv_a(v1, p1, 1u) + pv_a(v2, p2, 1u) + pv_a(v3, p3, 1u));
    out_fold(live_a.z, at_a.z + c, alpha.a.z, pv_a(v0, p0, 2u) + pv_a(v1, p1, 2u) + pv_a(v2, p2, 2u) + pv_a(v3, p3, 2u));
    out_fold(live_a.w, at_a.w + c, alpha.a.w, pv_a(v0, p0, 3u) + pv_a(v1, p1, 3u) + pv_a(v2, p2, 3u) + pv_a(v3, p3, 3u));
    out_fold(live_b.x, at_b.x + c, alpha.b.x, pv_b(v0, p0, 0u) + pv_b(v1, p1, 0u) + pv_b(v2, p2, 0u) + pv_b(v3, p3, 0u));
    out_fold(live_b.y, at_b.y + c, alpha.b.y, pv_b(v0, p0, 1u) + pv_b(v1, p1, 1u) + pv_b(v2, p2, 1u) + pv_b(v3, p3, 1u));
    out_fold(live_b.z, at_b.z + c, alpha.b.z, pv_b(v0, p0, 2u) + pv_b(v1, p1, 2u) + pv_b(v2, p2, 2u) + pv_b(v3, p3, 2u));
    out_fold(live_b.w, at_b.w + c, alpha.b.w, pv_b(v0, p0, 3u) + pv_b(v1, p1, 3u) + pv_b(v2, p2, 3u) + pv_b(v3, p3, 3u));
}

// A lane's running max and sum per row.
struct Run { m: Val8, l: Val8 }
