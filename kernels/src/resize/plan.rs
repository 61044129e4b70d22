//! The host side of the resize: each axis's taps and weights, the tree
//! sums XLA's resize makes, and the plan a [`super::Resize`] records.

use super::*;

/// The weights of one axis: output `j` reads inputs `start[j] ..
/// start[j] + taps` with weights `weights[j·taps ..][..taps]` (zeros past
/// the input's end; zero weights are skipped, which adds nothing).
#[derive(Clone, Debug, PartialEq)]
pub struct AxisWeights {
    pub start: Vec<u32>,
    pub taps: usize,
    pub weights: Vec<f32>,
}

impl AxisWeights {
    /// An axis jax skips (its size does not change): each output is its input.
    pub(super) fn identity(n: usize) -> Self {
        AxisWeights {
            start: (0..n as u32).collect(),
            taps: 1,
            weights: vec![1.0; n],
        }
    }

    /// jax's `compute_weight_mat(input, output, scale = output/input,
    /// translation 0, triangle kernel, antialias)`, as XLA:CPU computes it.
    pub(super) fn linear(input: usize, output: usize) -> Self {
        if input == output {
            return Self::identity(output);
        }
        // jax: the scale is a Python float made f32; everything after is f32.
        let scale = (output as f64 / input as f64) as f32;
        let inv_scale = 1.0f32 / scale;
        let kernel_scale = inv_scale.max(1.0);
        // XLA rewrites `x / kernel_scale` (a constant) as `x · (1/kernel_scale)`.
        let recip = 1.0f32 / kernel_scale;
        let threshold = 1000.0 * f32::EPSILON;
        let mut cols: Vec<(usize, Vec<f32>)> = Vec::with_capacity(output);
        for j in 0..output {
            let sample = (j as f32 + 0.5) * inv_scale + -0.5;
            // The kernel reaches inputs within kernel_scale of the sample
            // (one more each side for the rounding).
            let lo = ((sample - kernel_scale).floor() as i64 - 1).max(0) as usize;
            let hi =
                ((sample + kernel_scale).ceil() as i64 + 1).clamp(0, input as i64 - 1) as usize;
            let dist = |i: usize| (sample - i as f32).abs();
            // The column sum (XLA contracts this loop into an FMA) and the
            // weights divided by it (this one it does not).
            let summed: Vec<f32> = (lo..=hi)
                .map(|i| (-dist(i)).mul_add(recip, 1.0).max(0.0))
                .collect();
            let total = xla_tree_sum(input, lo, &summed);
            let inside = sample >= -0.5 && sample <= input as f32 - 0.5;
            let mut w: Vec<f32> = (lo..=hi)
                .map(|i| {
                    let x = (dist(i) * recip).abs();
                    let v = (1.0 - x).max(0.0);
                    if inside && total.abs() > threshold {
                        v / total
                    } else {
                        0.0
                    }
                })
                .collect();
            // Keep the nonzero span.
            let first = w.iter().position(|&v| v != 0.0).unwrap_or(0);
            let last = w.iter().rposition(|&v| v != 0.0).map_or(first, |p| p + 1);
            w = w[first..last.max(first)].to_vec();
            cols.push((lo + first, w));
        }
        let taps = cols.iter().map(|(_, w)| w.len()).max().unwrap_or(0).max(1);
        let mut start = Vec::with_capacity(output);
        let mut weights = vec![0.0f32; output * taps];
        for (j, (s, w)) in cols.into_iter().enumerate() {
            start.push(s as u32);
            weights[j * taps..j * taps + w.len()].copy_from_slice(&w);
        }
        AxisWeights {
            start,
            taps,
            weights,
        }
    }
}

/// XLA:CPU's sum of a column of `len` weights, of which `values` are the
/// ones from index `first` on (the rest are 0): above 64 values it adds
/// windows of 32 (the column padded with zeros, centred, to whole windows),
/// then sums the window totals the same way while more than 32 remain, then
/// in order. Zeros add nothing, so only the given values are visited.
fn xla_tree_sum(len: usize, first: usize, values: &[f32]) -> f32 {
    let mut level: Vec<(usize, f32)> = values
        .iter()
        .enumerate()
        .map(|(k, &v)| (first + k, v))
        .collect();
    let mut n = len;
    let mut limit = 64;
    while n > limit {
        let padded = n.div_ceil(32) * 32;
        let lo = (padded - n) / 2;
        let mut next: Vec<(usize, f32)> = Vec::new();
        for (i, v) in level {
            let window = (i + lo) / 32;
            match next.last_mut() {
                Some((w, s)) if *w == window => *s += v,
                _ => next.push((window, v)),
            }
        }
        level = next;
        n = padded / 32;
        limit = 32;
    }
    level.iter().fold(0.0f32, |s, &(_, v)| s + v)
}

/// openpi's geometry and jax's weights for frames of `height × width` to
/// `side × side`.
#[derive(Clone, Debug, PartialEq)]
pub struct ResizePlan {
    pub height: usize,
    pub width: usize,
    pub side: usize,
    /// The resized image inside the padding (either may be 0: all padding).
    pub resized_height: usize,
    pub resized_width: usize,
    pub pad_top: usize,
    pub pad_left: usize,
    /// jax contracts the rows (H) first, then the columns.
    pub rows_first: bool,
    pub rows: AxisWeights,
    pub cols: AxisWeights,
}

pub(super) fn check_sizes(height: usize, width: usize, side: usize) -> Result<()> {
    for (what, v) in [
        ("frame height", height),
        ("frame width", width),
        ("side", side),
    ] {
        if v == 0 || v > MAX_SIDE {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("{what} {v} is outside 1..={MAX_SIDE}"),
            });
        }
    }
    Ok(())
}

pub(super) fn check_data(data: &[u8], height: usize, width: usize) -> Result<()> {
    let want = height * width * 3;
    if data.len() != want {
        return Err(Error::shape(
            OP,
            format!(
                "a {height}×{width} RGB uint8 frame is {want} bytes, got {}",
                data.len()
            ),
        ));
    }
    Ok(())
}

impl ResizePlan {
    /// Refuses sizes of 0 or above [`MAX_SIDE`].
    pub fn new(height: usize, width: usize, side: usize) -> Result<Self> {
        check_sizes(height, width, side)?;
        // Python: ratio = max(w / side, h / side); int(h / ratio), int(w / ratio).
        let (h, w, s) = (height as f64, width as f64, side as f64);
        let ratio = (w / s).max(h / s);
        let rh = ((h / ratio) as usize).min(side);
        let rw = ((w / ratio) as usize).min(side);
        let rows = if rh == 0 {
            AxisWeights {
                start: vec![],
                taps: 1,
                weights: vec![],
            }
        } else {
            AxisWeights::linear(height, rh)
        };
        let cols = if rw == 0 {
            AxisWeights {
                start: vec![],
                taps: 1,
                weights: vec![],
            }
        } else {
            AxisWeights::linear(width, rw)
        };
        // jnp.einsum's path (opt_einsum, cheapest first, rows on a tie); it
        // matters only when both axes change.
        let cost_rows = width * rh * (height + rw);
        let cost_cols = height * rw * (width + rh);
        Ok(ResizePlan {
            height,
            width,
            side,
            resized_height: rh,
            resized_width: rw,
            pad_top: (side - rh) / 2,
            pad_left: (side - rw) / 2,
            rows_first: cost_rows <= cost_cols,
            rows,
            cols,
        })
    }

    /// The input rows output row `y` (of the side×side image) reads, or
    /// `None` for a padding row.
    pub(super) fn rows_read(&self, y: usize) -> Option<std::ops::Range<usize>> {
        let ry = y.checked_sub(self.pad_top)?;
        if ry >= self.resized_height {
            return None;
        }
        let a = &self.rows;
        let w = &a.weights[ry * a.taps..(ry + 1) * a.taps];
        let used = w.iter().rposition(|&v| v != 0.0).map_or(1, |p| p + 1);
        let s = a.start[ry] as usize;
        Some(s..(s + used).min(self.height))
    }

    /// The resized uint8 image `[side, side, 3]` on the host (the reference).
    #[cfg(any(test, feature = "reference"))]
    pub(super) fn apply(&self, data: &[u8]) -> Vec<u8> {
        let (side, w) = (self.side, self.width);
        let mut out = vec![0u8; side * side * 3];
        let (r, c) = (&self.rows, &self.cols);
        for ry in 0..self.resized_height {
            let rw_ = &r.weights[ry * r.taps..(ry + 1) * r.taps];
            let r0 = r.start[ry] as usize;
            for rx in 0..self.resized_width {
                let cw = &c.weights[rx * c.taps..(rx + 1) * c.taps];
                let c0 = c.start[rx] as usize;
                let px = |row: usize, col: usize, ch: usize| data[(row * w + col) * 3 + ch] as f32;
                let mut acc = [0.0f32; 3];
                for (ch, acc) in acc.iter_mut().enumerate() {
                    if self.rows_first {
                        for (tc, &a) in cw.iter().enumerate().filter(|(_, &a)| a != 0.0) {
                            let mut s = 0.0f32;
                            for (tr, &b) in rw_.iter().enumerate().filter(|(_, &b)| b != 0.0) {
                                s += b * px(r0 + tr, c0 + tc, ch);
                            }
                            *acc += a * s;
                        }
                    } else {
                        for (tr, &b) in rw_.iter().enumerate().filter(|(_, &b)| b != 0.0) {
                            let mut s = 0.0f32;
                            for (tc, &a) in cw.iter().enumerate().filter(|(_, &a)| a != 0.0) {
                                s += a * px(r0 + tr, c0 + tc, ch);
                            }
                            *acc += b * s;
                        }
                    }
                }
                let o = ((self.pad_top + ry) * side + self.pad_left + rx) * 3;
                for ch in 0..3 {
                    out[o + ch] = acc[ch].round_ties_even().clamp(0.0, 255.0) as u8;
                }
            }
        }
        out
    }
}
