//! The adaptive RMSNorm's input gradient (shader
//! `ada_rms_norm_backward.wgsl`), the modulation fixed: for
//! `y = x·r·(1 + scale) + shift`, `r = (mean(x²) + ε)^−½`,
//! [`ada_rms_norm_backward`] computes `dx = r·(g − x̂·mean(g ⊙ x̂))` with
//! `g = dy ⊙ (1 + scale)`, `x̂ = x·r` — real-time chunking's VJP through the
//! action expert's norms (SPEC §10). It reads the norm's saved input `x`
//! and the same condition rows as [`super::ada_rms_norm`].
//!
//! Versions: one, portable (a row per invocation, no workgroup memory, no
//! subgroups, no f16). `accumulate` adds to `dx` (`dh += …`: the residual
//! stream's gradient gathers the branch's).

use super::{check_eps, rows_width, Condition};
use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::tensor::DType;
use crate::tensor::Tensor;
use crate::wgsl;
use crate::Kernels;

uniform! {
    pub(crate) struct Params {
        rows: u32,
        width: u32,
        eps: f32,
        rows_per_cond: u32,
        cond_stride: u32,
        cond_offset: u32,
        accumulate: u32,
        _pad: u32,
    }
}

/// Rows per workgroup.
const BACKWARD_WG: u32 = 64;

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// `dx = r·(g − x̂·mean(g ⊙ x̂))` (`dx +=` with `accumulate`) over the rows
/// of `x`, `dy` and `dx` (f32, one shape, dense), the condition as the
/// forward's.
pub fn ada_rms_norm_backward(
    k: &Kernels,
    x: &Tensor,
    dy: &Tensor,
    cond: Condition<'_>,
    eps: f32,
    dx: &Tensor,
    accumulate: bool,
) -> Result<Dispatch> {
    const OP: &str = "ada_rms_norm_backward";
    let (rows, width) = rows_width(OP, "x", x)?;
    rows_width(OP, "dy", dy)?;
    rows_width(OP, "dx", dx)?;
    if dy.shape() != x.shape() || dx.shape() != x.shape() {
        return Err(Error::shape(
            OP,
            format!(
                "x {:?}, dy {:?} and dx {:?} must have one shape",
                x.shape(),
                dy.shape(),
                dx.shape()
            ),
        ));
    }
    if width == 0 {
        return Err(Error::shape(OP, "rows of width 0 have no norm"));
    }
    check_eps(OP, eps)?;
    let out = dx.buffer("dx")?;
    if out == x.buffer("x")? || out == dy.buffer("dy")? {
        return Err(Error::Invalid {
            op: OP,
            detail: "dx must be a tensor other than x and dy".into(),
        });
    }
    let m = cond.m;
    if m.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 condition".into(),
            found: m.dtype().to_string(),
        });
    }
    if cond.rows_per_cond == 0 {
        return Err(Error::shape(OP, "rows_per_cond must be at least 1"));
    }
    let last = rows.saturating_sub(1) / cond.rows_per_cond;
    if cond.offset + last * cond.row_stride + width > m.len() {
        return Err(Error::shape(
            OP,
            format!(
                "condition of {} values cannot give a scale of width {width} to {rows} rows \
                 (offset {}, row stride {}, {} rows per condition row)",
                m.len(),
                cond.offset,
                cond.row_stride,
                cond.rows_per_cond
            ),
        ));
    }
    let params = Params {
        rows: u32_of(OP, rows)?,
        width: u32_of(OP, width)?,
        eps,
        rows_per_cond: u32_of(OP, cond.rows_per_cond)?,
        cond_stride: u32_of(OP, cond.row_stride)?,
        cond_offset: u32_of(OP, cond.offset)?,
        accumulate: u32::from(accumulate),
        _pad: 0,
    };
    let gpu = k.gpu();
    let pipeline = k.pipeline(
        &ADA_RMS_NORM_BACKWARD,
        "ada_rms_norm_backward",
        &[("WG", BACKWARD_WG as f64)],
    )?;
    let groups = u32_of(OP, rows.div_ceil(BACKWARD_WG as usize))?;
    dispatch(
        gpu,
        OP,
        pipeline,
        Some(&params),
        &[
            x.buffer("x")?,
            dy.buffer("dy")?,
            m.buffer("condition")?,
            out,
        ],
        grid_1d(gpu, groups),
    )
}

/// The CPU reference in f64: rows of `x` and `dy` `[R, W]`, `scale` of row
/// `i` at `m[offset + (i / rows_per_cond)·row_stride ..]`, plus `dx` when
/// accumulating.
#[cfg(any(test, feature = "reference"))]
#[allow(clippy::too_many_arguments)]
pub fn ada_rms_norm_backward_reference(
    x: &[f32],
    dy: &[f32],
    m: &[f32],
    offset: usize,
    row_stride: usize,
    rows_per_cond: usize,
    width: usize,
    eps: f32,
    dx: Option<&[f32]>,
) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    for (i, (row, drow)) in x.chunks(width).zip(dy.chunks(width)).enumerate() {
        let s = offset + (i / rows_per_cond) * row_stride;
        let ms = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / width as f64;
        let r = 1.0 / (ms + eps as f64).sqrt();
        let g: Vec<f64> = (0..width)
            .map(|j| drow[j] as f64 * (1.0 + m[s + j] as f64))
            .collect();
        let mean = (0..width).map(|j| g[j] * row[j] as f64 * r).sum::<f64>() / width as f64;
        for j in 0..width {
            let acc = dx.map_or(0.0, |d| d[i * width + j] as f64);
            out.push(acc + r * (g[j] - row[j] as f64 * r * mean));
        }
    }
    out
}

pub const ADA_RMS_NORM_BACKWARD: Shader = Shader {
    name: "ada_rms_norm_backward",
    files: &[wgsl!("norm/ada_rms_norm_backward.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// The backward modules of this family (for the translation and uniform tests).
pub const BACKWARD_SHADERS: &[&Shader] = &[&ADA_RMS_NORM_BACKWARD];
