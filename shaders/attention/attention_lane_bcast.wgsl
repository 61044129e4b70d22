// Lane i's head vector, to every lane of the subgroup (lane.wgsl's b4 over a
// Half or Head of attention_lane_core.wgsl): appended to the subgroup modules
// that use that layout.

fn b_half(x: Half, i: u32) -> Half {
    var h = Half();
    h.c0 = b4(x.c0, i);
    if (HC > 1u) { h.c1 = b4(x.c1, i); }
    if (HC > 2u) { h.c2 = b4(x.c2, i); }
    if (HC > 3u) { h.c3 = b4(x.c3, i); }
    if (HC > 4u) { h.c4 = b4(x.c4, i); }
    if (HC > 5u) { h.c5 = b4(x.c5, i); }
    if (HC > 6u) { h.c6 = b4(x.c6, i); }
    if (HC > 7u) { h.c7 = b4(x.c7, i); }
    return h;
}

fn b_head(x: Head, i: u32) -> Head { return Head(b_half(x.a, i), b_half(x.b, i)); }
