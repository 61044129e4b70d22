// Real-time chunking's weighted error (SPEC §10) at flow time t:
//   r[i] = w[i / width] · (y[i] − x̂[i]),   x̂ = x − t·v
// over n values of [rows, width] tensors: x the Euler state, v its
// velocity, y the prefix (the previous chunk aligned to this call), w the
// prefix weight of each row (0 where the row is not an action).
//
// Bindings: 0 params   1 x   2 v   3 y   4 w [rows]   5 r (written). f32.
// One invocation per value; no subgroups, no f16.

struct RtcParams {
    n: u32,
    width: u32,
    t: f32,
    dt: f32,
    wg: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: RtcParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> v: array<f32>;
@group(0) @binding(3) var<storage, read> y: array<f32>;
@group(0) @binding(4) var<storage, read> w: array<f32>;
@group(0) @binding(5) var<storage, read_write> r: array<f32>;

@compute @workgroup_size(WG)
fn rtc_error(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.n) { return; }
    r[i] = w[i / p.width] * (y[i] - (x[i] - p.t * v[i]));
}
