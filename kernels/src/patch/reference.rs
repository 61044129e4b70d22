//! CPU references of the patch family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

use super::*;

/// [`im2col`] on the host: exact, the values move unchanged.
pub fn im2col_reference(images: &[f32], g: PatchGeometry) -> Vec<f32> {
    let (gh, gw, p) = (g.height / g.patch, g.width / g.patch, g.patch);
    let mut out = Vec::with_capacity(g.rows() * g.patch_len());
    for c in 0..g.images {
        for py in 0..gh {
            for px in 0..gw {
                for k in 0..g.channels {
                    for ky in 0..p {
                        for kx in 0..p {
                            let (y, x) = (py * p + ky, px * p + kx);
                            out.push(images[((c * g.channels + k) * g.height + y) * g.width + x]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// The convolution itself, computed directly in f64 (not through patches):
/// `out[c·T + py·gw + px, o] = bias[o] + Σ_{k,ky,kx} weight[o, k, ky, kx]·
/// images[c, k, py·p + ky, px·p + kx]`, with `weight` `[width, ch, p, p]`.
pub fn conv_reference(
    images: &[f32],
    g: PatchGeometry,
    weight: &[f32],
    bias: Option<&[f32]>,
    width: usize,
) -> Vec<f64> {
    let (gh, gw, p, ch) = (g.height / g.patch, g.width / g.patch, g.patch, g.channels);
    let mut out = Vec::with_capacity(g.rows() * width);
    for c in 0..g.images {
        for py in 0..gh {
            for px in 0..gw {
                for o in 0..width {
                    let mut s = bias.map_or(0.0, |b| b[o] as f64);
                    for k in 0..ch {
                        for ky in 0..p {
                            for kx in 0..p {
                                let wv = weight[((o * ch + k) * p + ky) * p + kx] as f64;
                                let iv = images[((c * ch + k) * g.height + py * p + ky) * g.width
                                    + px * p
                                    + kx] as f64;
                                s += wv * iv;
                            }
                        }
                    }
                    out.push(s);
                }
            }
        }
    }
    out
}
