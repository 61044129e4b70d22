//! Row normalizations (shader `norm.wgsl`), each over the last dimension of
//! an f32 tensor `x` `[R, W]` into `y` of the same shape:
//! - [`rms_norm`]: Gemma's `y = x·rsqrt(mean(x²)+ε)·(1+w)`;
//! - [`ada_rms_norm`]: the action expert's adaptive RMSNorm (SPEC §1),
//!   `y = x·rsqrt(mean(x²)+ε)·(1+scale)+shift`, with `scale, shift, gate`
//!   the three `W`-wide thirds of a condition row `m [B, 3W]`. The gate is
//!   not touched here: the gated residual GEMM epilogue reads it in place;
//! - [`layer_norm`]: `y = (x−mean)·rsqrt(var+ε)·w + b` (SigLIP, the adapter).
//!
//! One workgroup per row; its lanes stride over the row and reduce in
//! workgroup memory, so a wide row is spread over many lanes. Two versions
//! of the shader: vec4 loads where the width (and the condition's offset and
//! stride) are multiples of 4 — twice as fast on lavapipe — else scalar loads.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// The ε of every norm in the `pi05` preset.
pub const DEFAULT_EPS: f32 = 1e-6;

uniform! {
    pub(crate) struct Params {
        rows: u32,
        width: u32,
        /// Load units per row: `width`, or `width / 4` in the vec4 version.
        width_v: u32,
        eps: f32,
        rows_per_cond: u32,
        cond_stride: u32,
        cond_offset: u32,
        _pad: u32,
    }
}

/// Lanes per row, for the row kernels (norms, softmax). CPU adapters run a
/// workgroup as a loop over 8-lane batches, so fewer lanes mean fewer
/// reduction steps and barriers there (lavapipe, RMSNorm [968, 2048]:
/// 4.6 ms at 32 lanes, 6.0 at 64, 10.6 at 256); hardware wants enough lanes
/// to keep a row's loads in flight. `row_lanes=` in `D2VLA_KERNELS` (a power
/// of two up to [`MAX_ROW_LANES`]) overrides the choice, so the hardware
/// configuration can be tested on a CPU adapter ([`crate::KernelChoice`]).
pub(crate) fn row_lanes(gpu: &Gpu, forced: Option<&str>) -> Result<u32> {
    if let Some(v) = forced {
        let max = gpu
            .limits()
            .max_compute_invocations_per_workgroup
            .min(MAX_ROW_LANES);
        return match v.parse::<u32>() {
            Ok(n) if n.is_power_of_two() && n <= max => Ok(n),
            _ => Err(Error::version(
                "row_lanes",
                format!("'{v}' is not a power of two up to {max}"),
            )),
        };
    }
    Ok(if gpu.is_software() { 32 } else { 256 })
}

/// Rows per workgroup of the one-lane-per-row entries (`ROWS_WG` in norm.wgsl).
const ROWS_PER_WORKGROUP: u32 = 8;

/// Whether the norms run one lane per row (the `*_rows` entries: CPU
/// adapters, where a reduction tree's barriers cost more than a narrow row)
/// or a workgroup per row; `norm=rows|lanes` in `D2VLA_KERNELS` chooses.
pub(crate) fn norm_rows(gpu: &Gpu, forced: Option<&str>) -> Result<bool> {
    match forced {
        None => Ok(gpu.is_software()),
        Some("rows") => Ok(true),
        Some("lanes") => Ok(false),
        Some(other) => Err(Error::version(
            "norm",
            format!("unknown version '{other}' (rows or lanes)"),
        )),
    }
}

/// The most lanes per row the row kernels are written for (`MAX_WG` in
/// `norm.wgsl` and `softmax.wgsl`: their reduction arrays).
pub(crate) const MAX_ROW_LANES: u32 = 1024;

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// Rows and width (last dimension) of a dense f32 tensor.
pub(crate) fn rows_width(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize)> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    let Some(&width) = t.shape().last() else {
        return Err(Error::shape(
            op,
            format!("{what} must have at least one dimension"),
        ));
    };
    let leading = if t.shape().len() == 1 {
        1
    } else {
        t.shape()[0]
    };
    if t.row_words() * leading != t.len() {
        return Err(Error::Invalid {
            op,
            detail: format!("{what} has padded rows; this kernel reads dense rows"),
        });
    }
    let rows = t.len().checked_div(width).unwrap_or(0);
    Ok((rows, width))
}

pub(crate) fn check_eps(op: &'static str, eps: f32) -> Result<()> {
    if !(eps.is_finite() && eps >= 0.0) {
        return Err(Error::Invalid {
            op,
            detail: format!("eps must be finite and non-negative, got {eps}"),
        });
    }
    Ok(())
}

/// Checks x and y and returns (rows, width).
fn check_xy(op: &'static str, x: &Tensor, y: &Tensor) -> Result<(usize, usize)> {
    let (rows, width) = rows_width(op, "x", x)?;
    rows_width(op, "y", y)?;
    if y.shape() != x.shape() {
        return Err(Error::shape(
            op,
            format!("y must have x's shape {:?}, got {:?}", x.shape(), y.shape()),
        ));
    }
    if width == 0 {
        return Err(Error::shape(op, "rows of width 0 have no norm"));
    }
    if x.buffer("x")? == y.buffer("y")? {
        return Err(Error::Invalid {
            op,
            detail: "x and y must be different tensors".into(),
        });
    }
    Ok((rows, width))
}

fn check_vector(op: &'static str, what: &str, t: &Tensor, width: usize) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    if t.shape() != [width] {
        return Err(Error::shape(
            op,
            format!("{what} must be [{width}], got {:?}", t.shape()),
        ));
    }
    Ok(())
}

/// Picks the version (vec4 loads where every offset allows them), converts
/// the offsets to its load units and builds the dispatch.
fn build(
    k: &Kernels,
    op: &'static str,
    entry: &str,
    mut params: Params,
    buffers: &[&wgpu::Buffer],
) -> Result<Dispatch> {
    let gpu = k.gpu();
    let vec4 = [params.width, params.cond_stride, params.cond_offset]
        .iter()
        .all(|v| v % 4 == 0);
    let (shader, per) = if vec4 { (&NORM_V4, 4) } else { (&NORM, 1) };
    params.width_v = params.width / per;
    params.cond_stride /= per;
    params.cond_offset /= per;
    let (pipeline, groups) = if k.variants().norm_rows {
        (
            k.pipeline(shader, &format!("{entry}_rows"), &[])?,
            params.rows.div_ceil(ROWS_PER_WORKGROUP),
        )
    } else {
        (
            k.pipeline(shader, entry, &[("WG", k.variants().row_lanes as f64)])?,
            params.rows,
        )
    };
    dispatch(
        gpu,
        op,
        pipeline,
        Some(&params),
        buffers,
        grid_1d(gpu, groups),
    )
}

/// `y = x·rsqrt(mean(x²)+eps)·(1+w)` over each row; `w` is f32 `[W]`.
pub fn rms_norm(k: &Kernels, x: &Tensor, w: &Tensor, eps: f32, y: &Tensor) -> Result<Dispatch> {
    const OP: &str = "rms_norm";
    let (rows, width) = check_xy(OP, x, y)?;
    check_vector(OP, "w", w, width)?;
    check_eps(OP, eps)?;
    let params = Params {
        rows: u32_of(OP, rows)?,
        width: u32_of(OP, width)?,
        width_v: 0,
        eps,
        rows_per_cond: 1,
        cond_stride: 0,
        cond_offset: 0,
        _pad: 0,
    };
    build(
        k,
        OP,
        "rms_norm",
        params,
        &[x.buffer("x")?, y.buffer("y")?, w.buffer("w")?],
    )
}

/// Where [`ada_rms_norm`] finds each row's `scale` and `shift`: x row `r`
/// reads `scale[j] = m[offset + (r / rows_per_cond)·row_stride + j]` and
/// `shift[j]` the `W` values after it (the gate follows, for the gated
/// residual). `row_stride` 0 broadcasts one condition row to all rows.
#[derive(Clone, Copy, Debug)]
pub struct Condition<'a> {
    pub m: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
    pub rows_per_cond: usize,
}

impl<'a> Condition<'a> {
    /// `m` `[B, 3W]` as `dense(c)` gives it, each row `[scale | shift | gate]`;
    /// rows `c·rows_per_cond .. (c+1)·rows_per_cond` of x (the expert's tokens
    /// of batch element `c`) use row `c`. A single row (`B = 1`) is broadcast.
    pub fn rows(m: &'a Tensor, rows_per_cond: usize) -> Self {
        let broadcast = m.shape().first() == Some(&1);
        Condition {
            m,
            offset: 0,
            row_stride: if broadcast {
                0
            } else {
                m.shape().get(1).copied().unwrap_or(0)
            },
            rows_per_cond,
        }
    }
}

/// Adaptive RMSNorm: `y = x·rsqrt(mean(x²)+eps)·(1+scale)+shift`, with
/// `scale` and `shift` from `cond` (f32).
pub fn ada_rms_norm(
    k: &Kernels,
    x: &Tensor,
    cond: Condition<'_>,
    eps: f32,
    y: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "ada_rms_norm";
    let (rows, width) = check_xy(OP, x, y)?;
    check_eps(OP, eps)?;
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
    let last_cond = rows.saturating_sub(1) / cond.rows_per_cond;
    let end = cond.offset + last_cond * cond.row_stride + 2 * width;
    if end > m.len() {
        return Err(Error::shape(
            OP,
            format!(
                "condition of {} values cannot give scale and shift of width {width} to {rows} rows \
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
        width_v: 0,
        eps,
        rows_per_cond: u32_of(OP, cond.rows_per_cond)?,
        cond_stride: u32_of(OP, cond.row_stride)?,
        cond_offset: u32_of(OP, cond.offset)?,
        _pad: 0,
    };
    build(
        k,
        OP,
        "ada_rms_norm",
        params,
        &[x.buffer("x")?, y.buffer("y")?, m.buffer("condition")?],
    )
}

/// `y = (x−mean)·rsqrt(var+eps)·w + b` over each row (biased variance, as
/// PyTorch's LayerNorm); `w`, `b` f32 `[W]`.
pub fn layer_norm(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    eps: f32,
    y: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "layer_norm";
    let (rows, width) = check_xy(OP, x, y)?;
    check_vector(OP, "weight", w, width)?;
    check_vector(OP, "bias", b, width)?;
    check_eps(OP, eps)?;
    let params = Params {
        rows: u32_of(OP, rows)?,
        width: u32_of(OP, width)?,
        width_v: 0,
        eps,
        rows_per_cond: 1,
        cond_stride: 0,
        cond_offset: 0,
        _pad: 0,
    };
    build(
        k,
        OP,
        "layer_norm",
        params,
        &[
            x.buffer("x")?,
            y.buffer("y")?,
            w.buffer("weight")?,
            b.buffer("bias")?,
        ],
    )
}

// ------------------------------------------------------------- CPU reference

pub mod backward;
#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/norm/`), and the host constants
// generated into them.

const ROW_CONSTS: &[(&str, u32)] = &[("MAX_WG", MAX_ROW_LANES)];

pub const NORM: Shader = Shader {
    name: "norm",
    files: &[wgsl!("norm/norm_f32.wgsl"), wgsl!("norm/norm.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};

pub const NORM_V4: Shader = Shader {
    name: "norm_v4",
    files: &[wgsl!("norm/norm_vec4.wgsl"), wgsl!("norm/norm.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&NORM, &NORM_V4];
