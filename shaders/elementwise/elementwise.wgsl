// Elementwise f32 kernels over n values, one value (or vec4) per invocation:
//
//   add          dst[i] = src[i] + src2[i]
//   add_inplace  dst[i] = dst[i] + src[i]
//   copy         dst[dst_off + i] = scale · src[src_off + i]
//                (src_off, dst_off: SlotRefs, fixed or a ring slot read per
//                call from slot_table, slot.wgsl)
//
// Bindings:
//   0 params   1 src (read)   2 dst (read-write)
//   3 src2 (read, add only)   4 slot_table u32 (read, copy only, when SLOTTED)
//
// Versions (the host picks one per call), a file prepended to this one that
// defines the unit V every index, offset and count below is measured in:
//   elementwise_f32.wgsl   V = f32, any n and offsets;
//   elementwise_vec4.wgsl  V = vec4<f32>, n and offsets multiples of 4
//                          (a quarter of the loads, which is what CPU
//                          adapters are bound by).
// Invocation i = (wg.y · num_workgroups.x + wg.x) · WG + lane: counts above
// 65535 workgroups fold onto the grid's second dimension.

struct Params {
    n: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    src_off: SlotRef,
    dst_off: SlotRef,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<V>;
@group(0) @binding(2) var<storage, read_write> dst: array<V>;
@group(0) @binding(3) var<storage, read> src2: array<V>;
@group(0) @binding(4) var<storage, read> slot_table: array<u32>;

fn flat_index(lid: u32, wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.y * nwg.x + wg.x) * WG + lid;
}

@compute @workgroup_size(WG)
fn add(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_index(lid, wg, nwg);
    if (i >= p.n) { return; }
    dst[i] = src[i] + src2[i];
}

@compute @workgroup_size(WG)
fn add_inplace(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_index(lid, wg, nwg);
    if (i >= p.n) { return; }
    dst[i] = dst[i] + src[i];
}

@compute @workgroup_size(WG)
fn copy(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_index(lid, wg, nwg);
    if (i >= p.n) { return; }
    dst[slot_at(p.dst_off) + i] = p.scale * src[slot_at(p.src_off) + i];
}
