// Patch extraction (im2col) for a stride-p, p×p convolution without padding
// (SigLIP's patch embedding), over images [C, ch, H, W] f32:
//
//   patches[c·T + py·gw + px, (k·p + ky)·p + kx] = images[c, k, py·p + ky, px·p + kx]
//
// with gh = H / p, gw = W / p (floored, as Conv2d drops the remainder),
// T = gh·gw patches per image in row-major (py, px) order, and the inner
// order (channel k, ky, kx) of a PyTorch Conv2d weight [width, ch, p, p]
// flattened — so the convolution is then one GEMM, patches · weightᵀ.
//
// Bindings: 0 params   1 images f32   2 patches [C·T, ch·p²] f32 (written)
//
// One invocation per (patch, channel, ky): it copies the p values of one
// patch row, contiguous in the image and in the patch alike, so the index
// arithmetic happens once per p values. Counts above 65535 workgroups fold
// onto the grid's second dimension.
//
// Versions: one.

struct Params {
    n: u32,         // C · T · ch · p invocations
    channels: u32,  // ch
    height: u32,
    width: u32,
    psize: u32,     // p
    grid_w: u32,    // gw
    tokens: u32,    // T
    _pad: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> images: array<f32>;
@group(0) @binding(2) var<storage, read_write> patches: array<f32>;

@compute @workgroup_size(WG)
fn im2col(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wg.y * nwg.x + wg.x) * WG + lid;
    if (i >= p.n) { return; }
    // i = ((row · ch) + k) · p + ky, row = c·T + py·gw + px
    let ky = i % p.psize;
    let rk = i / p.psize;
    let k = rk % p.channels;
    let row = rk / p.channels;
    let c = row / p.tokens;
    let t = row % p.tokens;
    let py = t / p.grid_w;
    let px = t % p.grid_w;
    let src = ((c * p.channels + k) * p.height + py * p.psize + ky) * p.width + px * p.psize;
    let dst = row * p.channels * p.psize * p.psize + (k * p.psize + ky) * p.psize;
    for (var kx = 0u; kx < p.psize; kx++) {
        patches[dst + kx] = images[src + kx];
    }
}
