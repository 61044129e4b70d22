// Sinusoidal embedding of the flow time τ (openpi's
// create_sinusoidal_pos_embedding), for each batch element b and i < half:
//
//   out[b, i]        = sin(2π · τ[b] / period_i)
//   out[b, half + i] = cos(2π · τ[b] / period_i)
//   period_i = min_period · (max_period / min_period)^(i / (half − 1))
//
// Bindings:
//   0 params   1 tau [B] f32   2 freq [half] f32 = 1 / period_i, computed on
//   the host in f64 (a constant of the model)   3 out [B, 2·half] f32 (written)
//
// The angle is reduced in turns before the sine: r = τ·f − round(τ·f) ∈
// [−½, ½], then sin(2π·r). The products reach 250 turns at τ = 1 and
// period 4e-3, where a plain sin(2π·τ·f) would rely on the hardware's range
// reduction (Vulkan bounds sin's error only on [−π, π]). The remaining error
// is the f32 rounding of τ·f: ≲ 2π·|τ·f|·2⁻²³ radians.
//
// One invocation per (b, i), writing both the sine and the cosine.
//
// Versions: one.

struct Params {
    n: u32,      // B · half
    half: u32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;
const TWO_PI: f32 = 6.283185307179586;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> tau: array<f32>;
@group(0) @binding(2) var<storage, read> freq: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn sinusoid(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = (wg.y * nwg.x + wg.x) * WG + lid;
    if (g >= p.n) { return; }
    let b = g / p.half;
    let i = g % p.half;
    let turns = tau[b] * freq[i];
    let a = TWO_PI * (turns - round(turns));
    let o = b * 2u * p.half;
    out[o + i] = sin(a);
    out[o + p.half + i] = cos(a);
}
