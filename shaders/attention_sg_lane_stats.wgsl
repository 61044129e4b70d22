// Attention statistics ā, one lane per 8 keys, for head dims up to 64 (the host's: up to 32): the
// stats_tile of the `attention_stats_lane` entry, appended to
// attention_common.wgsl (what ā is, the bindings), attention_sg.wgsl,
// lane.wgsl, attention_lane_key.wgsl and attention_lane_core.wgsl, and
// followed by attention_sg_lane_stats_entry.wgsl. Run after the attention
// with the same inputs: it needs that pass's lse.
//
// Key-major, as `attention_stats_sg`: one workgroup of 8 invocations — one
// subgroup — per tile of 64 keys, all view entries (the first p.view_tiles
// workgroups; those past the view's length do nothing) or all own tokens
// (the rest); one workgroup owns each key, so no atomics. Lane i owns keys
// 8i…8i+7 of the tile, roped, in registers, per KV head. It loops over the
// head's query rows 8 at a time: lane i loads row i (query and lse) and the
// rows reach every lane by subgroupBroadcast; each lane adds
// exp(s − lse) of the 8 rows to its 8 keys' sums. No barrier, no workgroup
// memory, no cross-lane reduction.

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

// exp(s − lse) of lane i's row against the lane's 8 keys, 0 where the row
// may not see a key.
fn stats_row(keys: Keys8, kf: KeyFlags, row: Head, lse_r: f32, rflags: u32, i: u32) -> Val8 {
    let q = b_head(row, i);
    let m = b4(vec4<f32>(lse_r), i).x;
    let f = b1(rflags, i);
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

fn stats_tile(own: bool, j0: u32, lane: u32, n_view: u32) -> Val8 {
    let g = group_size();
    let n_rows = p.nq * g;
    var total = Val8(vec4<f32>(0.0), vec4<f32>(0.0));
    let jl = j0 + 8u * lane;
    for (var kvh = 0u; kvh < p.nkv; kvh++) {
        let keys = Keys8(stats_key(own, jl, kvh, n_view), stats_key(own, jl + 1u, kvh, n_view),
                         stats_key(own, jl + 2u, kvh, n_view), stats_key(own, jl + 3u, kvh, n_view),
                         stats_key(own, jl + 4u, kvh, n_view), stats_key(own, jl + 5u, kvh, n_view),
                         stats_key(own, jl + 6u, kvh, n_view), stats_key(own, jl + 7u, kvh, n_view));
        let kf = KeyFlags(vec4(lane_key(own, jl, kvh, n_view).z, lane_key(own, jl + 1u, kvh, n_view).z,
                               lane_key(own, jl + 2u, kvh, n_view).z, lane_key(own, jl + 3u, kvh, n_view).z),
                          vec4(lane_key(own, jl + 4u, kvh, n_view).z, lane_key(own, jl + 5u, kvh, n_view).z,
                               lane_key(own, jl + 6u, kvh, n_view).z, lane_key(own, jl + 7u, kvh, n_view).z));
        for (var r0 = 0u; r0 < n_rows; r0 += 8u) {
            let r = r0 + lane;
            let row = lane_row(r, kvh, n_view);
            var lse_r = 0.0;
            if (row.ok) { lse_r = lse_in[(r / g) * p.nh + kvh * g + r % g]; }
            let rf = u32(row.ok) | (u32(row.state) << 1u);
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 0u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 1u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 2u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 3u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 4u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 5u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 6u));
            total = val8_add(total, stats_row(keys, kf, row.h, lse_r, rf, 7u));
        }
    }
    return total;
}
