//! Masked row softmax (shader `softmax.wgsl`): over each row of x `[R, C]`
//! f32, `y = softmax(scale·x)` restricted to the valid columns, where a
//! column is valid when the optional column mask (u32 `[C]`, 0 = masked)
//! allows it and it lies below the row's optional valid length (u32 `[R]`).
//! Masked entries are exactly 0; a row with no valid column is all zeros.
//!
//! One workgroup per row, with an online max/sum in each lane merged in
//! workgroup memory. `y` may be `x` itself (in place). Where C is a multiple
//! of 4 the vec4 version runs (a quarter of the loads).

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

uniform! {
    pub(crate) struct Params {
        rows: u32,
        cols: u32,
        scale: f32,
        _pad: u32,
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

fn check_u32(op: &'static str, what: &str, t: &Tensor, len: usize) -> Result<()> {
    if t.dtype() != DType::U32 {
        return Err(Error::DType {
            op,
            expected: format!("u32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    if t.shape() != [len] {
        return Err(Error::shape(
            op,
            format!("{what} must be [{len}], got {:?}", t.shape()),
        ));
    }
    Ok(())
}

/// `y = masked_softmax(scale·x)` over each row (the last dimension) of x.
/// `column_mask` u32 `[C]` (0 masks the column in every row), `row_lens`
/// u32 `[R]` (row r keeps columns `< row_lens[r]`). `y` has x's shape and
/// may be x (in place).
pub fn softmax(
    k: &Kernels,
    x: &Tensor,
    scale: f32,
    column_mask: Option<&Tensor>,
    row_lens: Option<&Tensor>,
    y: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "softmax";
    let (rows, cols) = crate::norm::rows_width(OP, "x", x)?;
    crate::norm::rows_width(OP, "y", y)?;
    if y.shape() != x.shape() {
        return Err(Error::shape(
            OP,
            format!("y must have x's shape {:?}, got {:?}", x.shape(), y.shape()),
        ));
    }
    if !scale.is_finite() {
        return Err(Error::Invalid {
            op: OP,
            detail: format!("scale must be finite, got {scale}"),
        });
    }
    if let Some(m) = column_mask {
        check_u32(OP, "column mask", m, cols)?;
    }
    if let Some(l) = row_lens {
        check_u32(OP, "row lengths", l, rows)?;
    }
    let gpu = k.gpu();
    let dummy = k.dummy.buffer("dummy")?;
    let (xb, yb) = (x.buffer("x")?, y.buffer("y")?);
    let in_place = xb == yb;
    let vec4 = cols % 4 == 0;
    let (shader, per) = if vec4 {
        (&SOFTMAX_V4, 4)
    } else {
        (&SOFTMAX, 1)
    };
    let wg = k.variants().row_lanes;
    let constants = [
        ("WG", wg as f64),
        ("HAS_MASK", column_mask.is_some() as u32 as f64),
        ("HAS_LEN", row_lens.is_some() as u32 as f64),
        ("IN_PLACE", in_place as u32 as f64),
    ];
    let pipeline = k.pipeline(shader, "softmax", &constants)?;
    let params = Params {
        rows: u32_of(OP, rows)?,
        cols: u32_of(OP, cols / per)?,
        scale,
        _pad: 0,
    };
    let buffers = [
        if in_place { dummy } else { xb },
        yb,
        match column_mask {
            Some(m) => m.buffer("column mask")?,
            None => dummy,
        },
        match row_lens {
            Some(l) => l.buffer("row lengths")?,
            None => dummy,
        },
    ];
    dispatch(
        gpu,
        OP,
        pipeline,
        Some(&params),
        &buffers,
        grid_1d(gpu, params.rows),
    )
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/softmax/`), and the host constants
// generated into them.

const ROW_CONSTS: &[(&str, u32)] = &[("MAX_WG", crate::norm::MAX_ROW_LANES)];

pub const SOFTMAX: Shader = Shader {
    name: "softmax",
    files: &[
        wgsl!("softmax/softmax_f32.wgsl"),
        wgsl!("softmax/softmax.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};

pub const SOFTMAX_V4: Shader = Shader {
    name: "softmax_v4",
    files: &[
        wgsl!("softmax/softmax_vec4.wgsl"),
        wgsl!("softmax/softmax.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&SOFTMAX, &SOFTMAX_V4];
