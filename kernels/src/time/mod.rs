//! Sinusoidal embedding of the flow time τ (shader `time.wgsl`), the input
//! of the time MLP (SPEC §1): for τ `[B]`, `out [B, dim]` holds
//! `[sin(2πτ/period_i) for i < dim/2, then cos(…) for i < dim/2]`, with
//! `period_i = min_period·(max_period/min_period)^(i/(dim/2 − 1))` (openpi's
//! `create_sinusoidal_pos_embedding`; the `pi05` preset uses dim 1024 and
//! periods 4e-3 … 4.0).
//!
//! The frequencies `1/period_i` are a constant of the model: build their
//! table once with [`frequency_table`] (computed in f64, as openpi does), and
//! record [`sinusoid`] over it.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// The shortest period of the `pi05` time embedding.
pub const MIN_PERIOD: f64 = 4e-3;
/// The longest period of the `pi05` time embedding.
pub const MAX_PERIOD: f64 = 4.0;

const WG: u32 = 64;

uniform! {
    pub(crate) struct Params {
        n: u32,
        half: u32,
        _pad: [u32; 2],
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// `period_i` for `i < dim/2`, in f64: `linspace(0, 1, dim/2)` exponents,
/// as `torch.linspace` gives them (a single exponent 0 when dim = 2).
pub fn periods(dim: usize, min_period: f64, max_period: f64) -> Result<Vec<f64>> {
    const OP: &str = "time embedding";
    if dim == 0 || !dim.is_multiple_of(2) {
        return Err(Error::shape(
            OP,
            format!("the dimension must be even and positive, got {dim}"),
        ));
    }
    if !(min_period > 0.0 && max_period > 0.0 && min_period.is_finite() && max_period.is_finite()) {
        return Err(Error::Invalid {
            op: OP,
            detail: format!(
                "periods must be positive and finite, got {min_period} and {max_period}"
            ),
        });
    }
    let half = dim / 2;
    Ok((0..half)
        .map(|i| {
            let fraction = if half == 1 {
                0.0
            } else {
                i as f64 / (half - 1) as f64
            };
            min_period * (max_period / min_period).powf(fraction)
        })
        .collect())
}

/// The frequency table `1/period_i` (f32 `[dim/2]`) that [`sinusoid`] reads.
pub fn frequency_table(gpu: &Gpu, dim: usize, min_period: f64, max_period: f64) -> Result<Tensor> {
    let freqs: Vec<f32> = periods(dim, min_period, max_period)?
        .iter()
        .map(|p| (1.0 / p) as f32)
        .collect();
    Tensor::from_f32(gpu, &[freqs.len()], &freqs)
}

/// `out[b] = [sin(2π·τ[b]·f), cos(2π·τ[b]·f)]` with `f` from
/// [`frequency_table`]; `tau` f32 `[B]`, `out` f32 `[B, 2·len(f)]`.
pub fn sinusoid(k: &Kernels, tau: &Tensor, freqs: &Tensor, out: &Tensor) -> Result<Dispatch> {
    const OP: &str = "time embedding";
    for (what, t) in [("tau", tau), ("frequency table", freqs), ("out", out)] {
        if t.dtype() != DType::F32 {
            return Err(Error::DType {
                op: OP,
                expected: format!("f32 {what}"),
                found: t.dtype().to_string(),
            });
        }
    }
    let &[b] = tau.shape() else {
        return Err(Error::shape(
            OP,
            format!("tau must be [B], got {:?}", tau.shape()),
        ));
    };
    let &[half] = freqs.shape() else {
        return Err(Error::shape(
            OP,
            format!("the frequency table must be 1-D, got {:?}", freqs.shape()),
        ));
    };
    if out.shape() != [b, 2 * half] {
        return Err(Error::shape(
            OP,
            format!("out must be [{b}, {}], got {:?}", 2 * half, out.shape()),
        ));
    }
    let gpu = k.gpu();
    let pipeline = k.pipeline(&TIME, "sinusoid", &[("WG", WG as f64)])?;
    let n = b * half;
    let params = Params {
        n: u32_of(OP, n)?,
        half: u32_of(OP, half)?,
        _pad: [0; 2],
    };
    let groups = u32_of(OP, n.div_ceil(WG as usize))?;
    dispatch(
        gpu,
        OP,
        pipeline,
        Some(&params),
        &[
            tau.buffer("tau")?,
            freqs.buffer("frequency table")?,
            out.buffer("out")?,
        ],
        grid_1d(gpu, groups),
    )
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/time/`), and the host constants
// generated into them.

pub const TIME: Shader = Shader {
    name: "time",
    files: &[wgsl!("time/time.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&TIME];
