// The one-lane-per-8-keys statistics ā for head dims up to 32, the parts
// without subgroups: a lane's 8 keys (roped) and their flags, a query row
// as the pass reads it, and that row's exp(s − lse) against the keys.
// Appended after attention_lane_core.wgsl, before attention_sg_lane_stats.wgsl
// (rows broadcast from the lane that loaded them) or attention_lane_stats.wgsl
// (every lane loads every row).

// A lane's eight keys (roped) and their flags (lane_key's: bit 0 exists,
// bit 1 an own token the state token may not see).
struct Keys8 { k0: Head, k1: Head, k2: Head, k3: Head, k4: Head, k5: Head, k6: Head, k7: Head }
struct KeyFlags { a: vec4<u32>, b: vec4<u32> }

fn stats_key(own: bool, j: u32, kvh: u32, n_view: u32) -> Head {
    let key = lane_key(own, j, kvh, n_view);
    let koff = select(p.k_off, own_k_off(), own);
    let pr = min(key.y, p.rope_rows - 1u) * chunks();
    return rot(half_at(own, true, koff + key.x), half_at(own, true, koff + key.x + HC),
               half_at(false, false, pr), half_at(false, false, pr + HC));
}

// exp(s − m) of a row (query q, lse m, flags f: bit 0 a valid query, bit 1
// the state token) against the lane's 8 keys, 0 where the row may not see a key.
fn stats_row_at(keys: Keys8, kf: KeyFlags, q: Head, m: f32, f: u32) -> Val8 {
    let ok = (f & 1u) != 0u;
    let state = (f & 2u) != 0u;
    let s = Val8(vec4(hdot(q, keys.k0), hdot(q, keys.k1), hdot(q, keys.k2), hdot(q, keys.k3)),
                 vec4(hdot(q, keys.k4), hdot(q, keys.k5), hdot(q, keys.k6), hdot(q, keys.k7)));
    let one = vec4<u32>(1u);
    let two = vec4<u32>(2u);
    let zero = vec4<u32>(0u);
    let hidden = vec4<bool>(state);
    let vis_a = vec4<bool>(ok) & ((kf.a & one) != zero) & !(hidden & ((kf.a & two) != zero));
    let vis_b = vec4<bool>(ok) & ((kf.b & one) != zero) & !(hidden & ((kf.b & two) != zero));
    let z = vec4<f32>(0.0);
    return Val8(select(z, exp(s.a - m), vis_a), select(z, exp(s.b - m), vis_b));
}

// The lane's keys jl…jl+7 of KV head kvh, roped, and their flags.
struct LaneKeys { k: Keys8, f: KeyFlags }

fn stats_keys(own: bool, jl: u32, kvh: u32, n_view: u32) -> LaneKeys {
    let keys = Keys8(stats_key(own, jl, kvh, n_view), stats_key(own, jl + 1u, kvh, n_view),
                     stats_key(own, jl + 2u, kvh, n_view), stats_key(own, jl + 3u, kvh, n_view),
                     stats_key(own, jl + 4u, kvh, n_view), stats_key(own, jl + 5u, kvh, n_view),
                     stats_key(own, jl + 6u, kvh, n_view), stats_key(own, jl + 7u, kvh, n_view));
    let kf = KeyFlags(vec4(lane_key(own, jl, kvh, n_view).z, lane_key(own, jl + 1u, kvh, n_view).z,
                           lane_key(own, jl + 2u, kvh, n_view).z, lane_key(own, jl + 3u, kvh, n_view).z),
                      vec4(lane_key(own, jl + 4u, kvh, n_view).z, lane_key(own, jl + 5u, kvh, n_view).z,
                           lane_key(own, jl + 6u, kvh, n_view).z, lane_key(own, jl + 7u, kvh, n_view).z));
    return LaneKeys(keys, kf);
}

// Row r of KV head kvh as the statistics read it: its roped query, its lse
// (from the attention pass), its flags for stats_row_at.
struct StatsRow { q: Head, m: f32, f: u32 }

fn stats_row_in(r: u32, kvh: u32, n_view: u32) -> StatsRow {
    let g = group_size();
    let row = lane_row(r, kvh, n_view);
    var m = 0.0;
    if (row.ok) { m = lse_in[(r / g) * p.nh + kvh * g + r % g]; }
    return StatsRow(row.h, m, u32(row.ok) | (u32(row.state) << 1u));
}

// The lane's 8 keys' sums over every query row of every KV head, 8 rows at a
// time through stats_rows8 (the pass's own file defines it: by broadcast, or
// every lane loading every row).
fn stats_tile(own: bool, j0: u32, lane: u32, n_view: u32) -> Val8 {
    let n_rows = p.nq * group_size();
    var total = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    let jl = j0 + 8u * lane;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let lk = stats_keys(own, jl, kvh, n_view);
        for (var r0 = 0u; r0 < n_rows; r0 += 8u) {
            total = val8_add(total, stats_rows8(lk, r0, lane, kvh, n_view));
        }
    }
    return total;
}
