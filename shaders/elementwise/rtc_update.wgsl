// Real-time chunking's guided Euler update (SPEC §10) at flow time t, with
// step dt = 1/N and guidance weight wg:
//   g = r − t·dx          (the VJP through x̂ = x − t·v: dx = (∂v/∂x)ᵀ r)
//   x ← x − dt·v + dt·wg·g
// over n values (openpi's dt is −1/N: this is x + dt·v − dt·w·g there).
//
// Bindings: 0 params   1 v   2 r   3 dx   4 x (read and written). f32.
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
@group(0) @binding(1) var<storage, read> v: array<f32>;
@group(0) @binding(2) var<storage, read> r: array<f32>;
@group(0) @binding(3) var<storage, read> dx: array<f32>;
@group(0) @binding(4) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(WG)
fn rtc_update(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.n) { return; }
    let plain = x[i] - p.dt * v[i];
    x[i] = plain + p.dt * p.wg * (r[i] - p.t * dx[i]);
}
