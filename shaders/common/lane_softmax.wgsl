// The online softmax of the one-softmax-per-lane kernels, a lane's 8 rows at a
// time over a tile of 8 keys: appended to their modules (the subgroup ones
// after lane.wgsl; attention_lane.wgsl, which needs no subgroups, without it).

// Below every finite score: a masked key, or the max of a row that has seen nothing.
const LANE_NEG: f32 = -3.0e38;

// One value per row of a lane: rows 0–3 in a, 4–7 in b.
struct Val8 { a: vec4<f32>, b: vec4<f32> }

fn val8_max(x: Val8, y: Val8) -> Val8 { return Val8(max(x.a, y.a), max(x.b, y.b)); }
fn val8_add(x: Val8, y: Val8) -> Val8 { return Val8(x.a + y.a, x.b + y.b); }
fn val8_mul(x: Val8, y: Val8) -> Val8 { return Val8(x.a * y.a, x.b * y.b); }

// exp(s − m) where s is a score, 0 where it is masked.
fn lane_exp(s: Val8, m: Val8) -> Val8 {
    let n = vec4<f32>(LANE_NEG);
    let z = vec4<f32>(0.0);
    return Val8(select(z, exp(s.a - m.a), s.a > n), select(z, exp(s.b - m.b), s.b > n));
}

// The rows' scores against the tile's 8 keys (LANE_NEG where masked).
struct Tile8 { s0: Val8, s1: Val8, s2: Val8, s3: Val8, s4: Val8, s5: Val8, s6: Val8, s7: Val8 }

// A tile folded into the rows' online softmax: the new max and sum, the
// factor the outputs are rescaled by, the keys' probabilities.
struct Soft { m: Val8, l: Val8, alpha: Val8, p: Tile8 }

fn lane_softmax(m: Val8, l: Val8, s: Tile8) -> Soft {
    let mt = val8_max(val8_max(val8_max(s.s0, s.s1), val8_max(s.s2, s.s3)),
                      val8_max(val8_max(s.s4, s.s5), val8_max(s.s6, s.s7)));
    let m_new = val8_max(m, mt);
    let alpha = lane_exp(m, m_new);   // 0 while a row has seen nothing: its l and o are 0 anyway
    let p = Tile8(lane_exp(s.s0, m_new), lane_exp(s.s1, m_new), lane_exp(s.s2, m_new), lane_exp(s.s3, m_new),
                  lane_exp(s.s4, m_new), lane_exp(s.s5, m_new), lane_exp(s.s6, m_new), lane_exp(s.s7, m_new));
    let sum = val8_add(val8_add(val8_add(p.s0, p.s1), val8_add(p.s2, p.s3)),
                       val8_add(val8_add(p.s4, p.s5), val8_add(p.s6, p.s7)));
    return Soft(m_new, Val8(l.a * alpha.a + sum.a, l.b * alpha.b + sum.b), alpha, p);
}
