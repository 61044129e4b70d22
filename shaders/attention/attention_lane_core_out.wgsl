// A row's output for attention_lane_core.wgsl's layout: appended to the
// attention's module only (after attention_sg_lane.wgsl, which declares `out`).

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
