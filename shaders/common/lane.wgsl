// The broadcasts of the one-softmax-per-lane kernels (attention_sg_lane.wgsl,
// mha_lane.wgsl): appended to their modules, built only where subgroups are
// exactly 8 lanes (lavapipe). A lane owns 8 query rows; per tile of 8 keys
// lane i loads key i and every lane receives the tile's keys by broadcast,
// then updates its rows' online softmax on its own (lane_softmax.wgsl).

// Lane `i`'s value (i a literal once inlined: subgroupBroadcast wants a constant).
fn b4(x: vec4<f32>, i: u32) -> vec4<f32> {
    switch i {
        case 0u: { return subgroupBroadcast(x, 0u); }
        case 1u: { return subgroupBroadcast(x, 1u); }
        case 2u: { return subgroupBroadcast(x, 2u); }
        case 3u: { return subgroupBroadcast(x, 3u); }
        case 4u: { return subgroupBroadcast(x, 4u); }
        case 5u: { return subgroupBroadcast(x, 5u); }
        case 6u: { return subgroupBroadcast(x, 6u); }
        default: { return subgroupBroadcast(x, 7u); }
    }
}

fn b1(x: u32, i: u32) -> u32 {
    switch i {
        case 0u: { return subgroupBroadcast(x, 0u); }
        case 1u: { return subgroupBroadcast(x, 1u); }
        case 2u: { return subgroupBroadcast(x, 2u); }
        case 3u: { return subgroupBroadcast(x, 3u); }
        case 4u: { return subgroupBroadcast(x, 4u); }
        case 5u: { return subgroupBroadcast(x, 5u); }
        case 6u: { return subgroupBroadcast(x, 6u); }
        default: { return subgroupBroadcast(x, 7u); }
    }
}
