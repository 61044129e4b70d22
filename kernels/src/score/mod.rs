//! A consumer's online scores (SPEC §3; shader `score.wgsl`).
//!
//! Each consumer `g` keeps `h[g][block][l][slot]`, stored per source memory
//! as f32 `[R, L, P]` by ring slot, layer and position (the layout
//! [`crate::select::select`] ranks). After each call:
//!
//! - [`ema`]: `h ← ρ·h + (1−ρ)·ā` for every entry of the call's view, where
//!   `ā[l][i] = a_sum[l][i]·scale`: `a_sum` f32 `[L, A]` (`A` ≥ the view's
//!   capacity) holds, per layer and view entry, the sum of the attention
//!   probabilities the entry received over heads, valid queries and flow
//!   steps, and `scale = 1/(heads × valid queries × flow steps)`
//!   ([`mean_scale`]). The view (entries, count) is the select kernel's
//!   output, read on the GPU. Scores outside the view are unchanged.
//!   The attention kernel's `a_sum` rows (`[L, view capacity + own tokens]`,
//!   view entries first) fit as they are.
//! - [`ema_block`]: the same update for the valid positions of a block that
//!   was the call's own tokens, not part of its view: the prefill's current
//!   block, whose `p` scores are updated too (SPEC §5 slow call, step 2);
//!   position `j` takes `a_sum[l][a_offset + j]`.
//! - [`zero_block`]: a new block's scores start at 0 (one ring slot, every
//!   layer), the slot read from a u32 buffer so the dispatch is recorded once.
//! - [`clear`]: every score of the consumer to 0 (the fast FIFO's `f`
//!   scores on a slow call).
//!
//! The scale is either fixed when the dispatch is built or read from a
//! buffer the host writes each call ([`Scale`]): the number of valid
//! queries of a prefill depends on the call's cameras and prompt.
//!
//! Versions: 1. a lane per view entry (resp. block position) looping over
//!    the layers; for zeroing, lanes striding over the scores.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// ρ of SPEC §3.
pub const DEFAULT_RHO: f32 = 0.2;

const WG: u32 = 64;

/// Where [`ema`] takes `scale` from.
#[derive(Clone, Copy, Debug)]
pub enum Scale<'a> {
    /// A constant, fixed when the dispatch is built.
    Fixed(f32),
    /// `values[index]` of an f32 tensor, read when the dispatch runs.
    Tensor { values: &'a Tensor, index: usize },
}

/// `1 / (heads × queries × steps)`: the mean over heads, valid queries and
/// flow steps that turns the attention kernel's sums into `ā`.
pub fn mean_scale(heads: usize, queries: usize, steps: usize) -> Result<f32> {
    let n = heads as f64 * queries as f64 * steps as f64;
    if n == 0.0 {
        return Err(Error::Invalid {
            op: "score scale",
            detail: format!(
                "no queries to average over ({heads} heads × {queries} queries × {steps} steps)"
            ),
        });
    }
    Ok((1.0 / n) as f32)
}

uniform! {
    pub(crate) struct Params {
        ring: u32,
        layers: u32,
        positions: u32,
        capacity: u32,
        a_stride: u32,
        index: u32,
        scale_from_buf: u32,
        scale_index: u32,
        rho: f32,
        scale: f32,
        a_offset: u32,
        _pad: u32,
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// `(R, L, P)` of a dense f32 `[R, L, P]` score tensor.
fn score_dims(op: &'static str, scores: &Tensor) -> Result<(usize, usize, usize)> {
    match (scores.dtype(), scores.shape()) {
        (DType::F32, &[r, l, p]) if u32::try_from(scores.len()).is_ok() => Ok((r, l, p)),
        (d, s) => Err(Error::shape(
            op,
            format!("scores must be f32 [R, L, P], got {d} {s:?}"),
        )),
    }
}

fn check_u32(op: &'static str, what: &str, t: &Tensor) -> Result<()> {
    if t.dtype() != DType::U32 {
        return Err(Error::DType {
            op,
            expected: format!("u32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    Ok(())
}

fn params(r: usize, l: usize, p: usize, capacity: usize) -> Result<Params> {
    const OP: &str = "score";
    Ok(Params {
        ring: u32_of(OP, r)?,
        layers: u32_of(OP, l)?,
        positions: u32_of(OP, p)?,
        capacity: u32_of(OP, capacity)?,
        a_stride: 0,
        index: 0,
        scale_from_buf: 0,
        scale_index: 0,
        rho: 0.0,
        scale: 0.0,
        a_offset: 0,
        _pad: 0,
    })
}

/// Scores per lane zero_block and clear are sized for.
const PER: usize = 8;

fn groups(k: &Kernels, items: usize, per: usize) -> Result<[u32; 3]> {
    Ok(grid_1d(
        k.gpu(),
        u32_of("score", items.div_ceil(WG as usize * per))?,
    ))
}

/// Sets ρ and the scale in `prm`; returns the buffer the scale is read from.
fn set_rho_scale<'a>(
    op: &'static str,
    k: &'a Kernels,
    prm: &mut Params,
    rho: f32,
    scale: Scale<'a>,
) -> Result<&'a wgpu::Buffer> {
    if !(rho.is_finite() && (0.0..=1.0).contains(&rho)) {
        return Err(Error::Invalid {
            op,
            detail: format!("rho must be in [0, 1], got {rho}"),
        });
    }
    prm.rho = rho;
    match scale {
        Scale::Fixed(s) => {
            if !s.is_finite() {
                return Err(Error::Invalid {
                    op,
                    detail: format!("scale must be finite, got {s}"),
                });
            }
            prm.scale = s;
            k.dummy.buffer("dummy")
        }
        Scale::Tensor { values, index } => {
            if values.dtype() != DType::F32 || index >= values.len() {
                return Err(Error::shape(
                    op,
                    format!(
                        "scale index {index} into {} {:?}",
                        values.dtype(),
                        values.shape()
                    ),
                ));
            }
            prm.scale_from_buf = 1;
            prm.scale_index = u32_of(op, index)?;
            values.buffer("scale")
        }
    }
}

/// The row length of `a_sum`, f32 `[L, A]` with `A ≥ min_cols`.
fn a_stride(op: &'static str, a_sum: &Tensor, layers: usize, min_cols: usize) -> Result<usize> {
    match (a_sum.dtype(), a_sum.shape()) {
        (DType::F32, &[al, a])
            if al == layers && a >= min_cols && u32::try_from(a_sum.len()).is_ok() =>
        {
            Ok(a)
        }
        (d, s) => Err(Error::shape(
            op,
            format!("a_sum must be f32 [{layers}, ≥{min_cols}], got {d} {s:?}"),
        )),
    }
}

/// Builds `entry` (`ema` or `ema_block`) over the explicit seven-binding layout.
fn ema_dispatch(
    k: &Kernels,
    op: &'static str,
    entry: &str,
    prm: &Params,
    buffers: &[&wgpu::Buffer; 6],
    lanes: usize,
) -> Result<Dispatch> {
    use crate::dispatch::Binding::{Read, ReadWrite, Uniform};
    let layout = [Uniform, ReadWrite, Read, Read, Read, Read, Read];
    let pipeline = k.pipeline_with_layout(&SCORE, entry, &[("WG", WG as f64)], &layout)?;
    dispatch(
        k.gpu(),
        op,
        pipeline,
        Some(prm),
        buffers,
        groups(k, lanes, 1)?,
    )
}

/// `h ← ρ·h + (1−ρ)·a_sum·scale` over the view `entries` (u32
/// `[capacity, 2]`, (ring slot, position) pairs) `[0, count[0])`: entry `i`
/// of the view takes `a_sum[l][i]`, `a_sum` f32 `[L, A ≥ capacity]`.
pub fn ema(
    k: &Kernels,
    scores: &Tensor,
    a_sum: &Tensor,
    entries: &Tensor,
    count: &Tensor,
    rho: f32,
    scale: Scale<'_>,
) -> Result<Dispatch> {
    const OP: &str = "score ema";
    let (r, l, p) = score_dims(OP, scores)?;
    check_u32(OP, "entries", entries)?;
    let capacity = match entries.shape() {
        [n, 2] => *n,
        s => {
            return Err(Error::shape(
                OP,
                format!("entries must be [n, 2], got {s:?}"),
            ))
        }
    };
    check_u32(OP, "count", count)?;
    if count.is_empty() {
        return Err(Error::shape(OP, "count must hold one word"));
    }
    let stride = a_stride(OP, a_sum, l, capacity)?;
    let mut prm = params(r, l, p, capacity)?;
    prm.a_stride = u32_of(OP, stride)?;
    let scale_buf = set_rho_scale(OP, k, &mut prm, rho, scale)?;
    let buffers = [
        scores.buffer("scores")?,
        entries.buffer("entries")?,
        count.buffer("count")?,
        a_sum.buffer("a_sum")?,
        scale_buf,
        k.dummy.buffer("dummy")?,
    ];
    ema_dispatch(k, OP, "ema", &prm, &buffers, capacity)
}

/// The same update for a block that was the call's own tokens rather than
/// part of its view (the prefill's current block, whose `p` scores SPEC §5
/// updates too): ring slot `slots[index]`, position `j` takes
/// `a_sum[l][a_offset + j]` (the attention kernel puts own token `j` after
/// the view's capacity), valid positions only (`validity` u32 `[R, P]`);
/// invalid ones keep their score.
#[allow(clippy::too_many_arguments)]
pub fn ema_block(
    k: &Kernels,
    scores: &Tensor,
    a_sum: &Tensor,
    a_offset: usize,
    validity: &Tensor,
    slots: &Tensor,
    index: usize,
    rho: f32,
    scale: Scale<'_>,
) -> Result<Dispatch> {
    const OP: &str = "score ema_block";
    let (r, l, p) = score_dims(OP, scores)?;
    check_u32(OP, "validity", validity)?;
    if validity.shape() != [r, p] {
        return Err(Error::shape(
            OP,
            format!("validity must be [{r}, {p}], got {:?}", validity.shape()),
        ));
    }
    check_u32(OP, "slots", slots)?;
    if index >= slots.len() {
        return Err(Error::shape(
            OP,
            format!("slot index {index} into {:?}", slots.shape()),
        ));
    }
    let stride = a_stride(OP, a_sum, l, a_offset.saturating_add(p))?;
    let mut prm = params(r, l, p, 0)?;
    prm.a_stride = u32_of(OP, stride)?;
    prm.a_offset = u32_of(OP, a_offset)?;
    prm.index = u32_of(OP, index)?;
    let scale_buf = set_rho_scale(OP, k, &mut prm, rho, scale)?;
    let buffers = [
        scores.buffer("scores")?,
        slots.buffer("slots")?,
        k.dummy.buffer("dummy")?,
        a_sum.buffer("a_sum")?,
        scale_buf,
        validity.buffer("validity")?,
    ];
    ema_dispatch(k, OP, "ema_block", &prm, &buffers, p)
}

/// Zeroes ring slot `slots[index]` of `scores` (every layer and position);
/// a slot `≥ R` zeroes nothing. `slots` is any u32 tensor, e.g. the select
/// kernel's `blocks` buffer, whose word 1 is the current block.
pub fn zero_block(k: &Kernels, scores: &Tensor, slots: &Tensor, index: usize) -> Result<Dispatch> {
    const OP: &str = "score zero_block";
    let (r, l, p) = score_dims(OP, scores)?;
    check_u32(OP, "slots", slots)?;
    if index >= slots.len() {
        return Err(Error::shape(
            OP,
            format!("slot index {index} into {:?}", slots.shape()),
        ));
    }
    let mut prm = params(r, l, p, l * p)?;
    prm.index = u32_of(OP, index)?;
    let pipeline = k.pipeline(&SCORE, "zero_block", &[("WG", WG as f64)])?;
    let buffers = [scores.buffer("scores")?, slots.buffer("slots")?];
    dispatch(
        k.gpu(),
        OP,
        pipeline,
        Some(&prm),
        &buffers,
        groups(k, l * p, PER)?,
    )
}

/// Zeroes every score.
pub fn clear(k: &Kernels, scores: &Tensor) -> Result<Dispatch> {
    const OP: &str = "score clear";
    let (r, l, p) = score_dims(OP, scores)?;
    let prm = params(r, l, p, r * l * p)?;
    let pipeline = k.pipeline(&SCORE, "clear", &[("WG", WG as f64)])?;
    dispatch(
        k.gpu(),
        OP,
        pipeline,
        Some(&prm),
        &[scores.buffer("scores")?],
        groups(k, r * l * p, PER)?,
    )
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/score/`), and the host constants
// generated into them.

pub const SCORE: Shader = Shader {
    name: "score",
    files: &[wgsl!("score/score.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&SCORE];
