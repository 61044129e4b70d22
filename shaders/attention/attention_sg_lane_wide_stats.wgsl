// Attention statistics ā for head dims over 32, one lane per 8 keys: the
// stats_tile of the `attention_stats_lane` entry, appended to
// attention_common.wgsl (what ā is, the bindings), attention_sg.wgsl,
// lane.wgsl, attention_lane_key.wgsl and attention_lane_wide_core.wgsl, and
// followed by attention_sg_lane_stats_entry.wgsl. Run after the attention
// with the same inputs: it needs that pass's lse.
//
// attention_sg_lane_stats.wgsl with the roles of attention_sg_lane_wide.wgsl
// swapped: one subgroup per tile of 64 keys (view entries, then own tokens:
// one workgroup owns each key, so no atomics), lane i owning keys 8i…8i+7.
// Per tile of 32 query rows of a KV head lane i loads rows r0 + i, + 8,
// + 16 and + 24; the head is walked a vec4 at a time, the lane's 8 keys
// read and roped there, the rows' vec4 broadcast, so each key vec4 read
// serves 32 rows (16 rows a tile took ~1.7× as long at the π0.5 prefill,
// 64 rows ~1.25×). Each lane adds exp(s − lse) of the rows to its 8 keys' sums.

// A lane's 8 keys: where each starts in K, its rope row, its flags
// (lane_key's: bit 0 exists, bit 1 an own token the state token may not
// see); keys 0–3 in a, 4–7 in b.
struct Keys { k_a: vec4<u32>, k_b: vec4<u32>, pr_a: vec4<u32>, pr_b: vec4<u32>, f_a: vec4<u32>, f_b: vec4<u32> }

fn stats_keys(own: bool, jl: u32, kvh: u32, n_view: u32) -> Keys {
    let k0 = key_ref(own, jl, kvh, n_view);
    let k1 = key_ref(own, jl + 1u, kvh, n_view);
    let k2 = key_ref(own, jl + 2u, kvh, n_view);
    let k3 = key_ref(own, jl + 3u, kvh, n_view);
    let k4 = key_ref(own, jl + 4u, kvh, n_view);
    let k5 = key_ref(own, jl + 5u, kvh, n_view);
    let k6 = key_ref(own, jl + 6u, kvh, n_view);
    let k7 = key_ref(own, jl + 7u, kvh, n_view);
    return Keys(vec4(k0.k, k1.k, k2.k, k3.k), vec4(k4.k, k5.k, k6.k, k7.k),
                vec4(k0.pr, k1.pr, k2.pr, k3.pr), vec4(k4.pr, k5.pr, k6.pr, k7.pr),
                vec4(k0.flags, k1.flags, k2.flags, k3.flags), vec4(k4.flags, k5.flags, k6.flags, k7.flags));
}

// Four keys at vec4 c, roped.
fn k4_at(own: bool, k: vec4<u32>, pr: vec4<u32>, c: u32) -> Q4 {
    return Q4(kp_at(own, k.x, pr.x, c), kp_at(own, k.y, pr.y, c), kp_at(own, k.z, pr.z, c), kp_at(own, k.w, pr.w, c));
}

// exp(s/sqrt(dh) − lse) of lane i's row against the lane's 8 keys (s), 0
// where the row may not see a key. rflags: bit 0 the row is a valid query,
// bit 1 it is the state token.
fn row_p(s: Val8, lse_r: f32, rflags: u32, i: u32, kk: Keys) -> Val8 {
    let m = b4(vec4<f32>(lse_r), i).x;
    let f = b1(rflags, i);
    let ok = vec4<bool>((f & 1u) != 0u);
    let hidden = vec4<bool>((f & 2u) != 0u);
    let one = vec4<u32>(1u);
    let two = vec4<u32>(2u);
    let zero = vec4<u32>(0u);
    let vis_a = ok & ((kk.f_a & one) != zero) & !(hidden & ((kk.f_a & two) != zero));
    let vis_b = ok & ((kk.f_b & one) != zero) & !(hidden & ((kk.f_b & two) != zero));
    let sc = inverseSqrt(f32(p.dh));
    let z = vec4<f32>(0.0);
    return Val8(select(z, exp(s.a * sc - m), vis_a), select(z, exp(s.b * sc - m), vis_b));
}

fn tile_p(s: Tile8, lse_r: f32, rflags: u32, kk: Keys) -> Val8 {
    let a = val8_add(val8_add(row_p(s.s0, lse_r, rflags, 0u, kk), row_p(s.s1, lse_r, rflags, 1u, kk)),
                     val8_add(row_p(s.s2, lse_r, rflags, 2u, kk), row_p(s.s3, lse_r, rflags, 3u, kk)));
    let b = val8_add(val8_add(row_p(s.s4, lse_r, rflags, 4u, kk), row_p(s.s5, lse_r, rflags, 5u, kk)),
                     val8_add(row_p(s.s6, lse_r, rflags, 6u, kk), row_p(s.s7, lse_r, rflags, 7u, kk)));
    return val8_add(a, b);
}

// A row's lse (0 for one that is not a valid query) and flags for row_p.
fn row_lse(w: WideRow, r: u32, kvh: u32) -> f32 {
    if (!w.ok) { return 0.0; }
    let g = group_size();
    return lse_in[(r / g) * p.nh + kvh * g + r % g];
}

fn row_flags(w: WideRow) -> u32 { return u32(w.ok) | (u32(w.state) << 1u); }

fn stats_tile(own: bool, j0: u32, lane: u32, n_view: u32) -> Val8 {
    let n_rows = p.nq * group_size();
    var total = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    let jl = j0 + 8u * lane;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let kk = stats_keys(own, jl, kvh, n_view);
        for (var r0 = 0u; r0 < n_rows; r0 += 32u) {
            let r = r0 + lane;
            let w0 = wide_row(r, kvh, n_view);
            let w1 = wide_row(r + 8u, kvh, n_view);
            let w2 = wide_row(r + 16u, kvh, n_view);
            let w3 = wide_row(r + 24u, kvh, n_view);
            var s0 = Tile8();
            var s1 = Tile8();
            var s2 = Tile8();
            var s3 = Tile8();
            for (var c = 0u; c < HC; c++) {
                let ka = k4_at(own, kk.k_a, kk.pr_a, c);
                let kb = k4_at(own, kk.k_b, kk.pr_b, c);
                s0 = tile_add(s0, ka, kb, q_at(w0.base, w0.pr, c));
                s1 = tile_add(s1, ka, kb, q_at(w1.base, w1.pr, c));
                s2 = tile_add(s2, ka, kb, q_at(w2.base, w2.pr, c));
                s3 = tile_add(s3, ka, kb, q_at(w3.base, w3.pr, c));
            }
            total = val8_add(total, tile_p(s0, row_lse(w0, r, kvh), row_flags(w0), kk));
            total = val8_add(total, tile_p(s1, row_lse(w1, r + 8u, kvh), row_flags(w1), kk));
            total = val8_add(total, tile_p(s2, row_lse(w2, r + 16u, kvh), row_flags(w2), kk));
            total = val8_add(total, tile_p(s3, row_lse(w3, r + 24u, kvh), row_flags(w3), kk));
        }
    }
    return total;
}
