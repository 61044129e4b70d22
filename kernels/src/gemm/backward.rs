//! The GEMM's input gradient (shader `gemm_backward.wgsl`): for the forward
//! `y = x·Wᵀ (+ b)` with `W` `[N, K]` fixed, [`gemm_input_grad`] computes
//! `dX = dY·W` `[M, K]` from `dY` `[M, N]` — real-time chunking's
//! vector–Jacobian product through every Linear layer of the action expert
//! (SPEC §10). The bias and every epilogue but the activation are constants
//! or identities here; an activation's derivative is a separate kernel.
//!
//! Versions: one, portable (no subgroups, no f16; every adapter, GL too),
//! in four modules by weight dtype, f32, bf16, int8 and int4 (SPEC §11:
//! each weight value dequantized to `q · scale` as the forward's load of W
//! does). Each invocation computes
//! one column of `dX` for [`BACKWARD_ROWS`] rows, reading each weight value
//! once for them. A weight stored in several parts is one dispatch per part,
//! the later ones accumulating; `accumulate` makes the first one add too
//! (`dX += dY·W`, the sum of several branches' gradients).

use crate::dispatch::{dispatch, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

uniform! {
    pub(crate) struct Params {
        m: u32,
        n: u32,
        k: u32,
        w_row_words: u32,
        n_first: u32,
        n_rows: u32,
        w_first: u32,
        accumulate: u32,
        scaled: u32,
        scale_off: u32,
        q_scales: u32,
        q_group: u32,
    }
}

/// Rows of `dX` per invocation (`ROWS` in the shader).
pub const BACKWARD_ROWS: u32 = 4;

/// Columns per workgroup.
const BACKWARD_WG: u32 = 64;

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// Rows (the leading dimension) and columns (the rest, flattened) of a
/// dense f32 tensor of rank ≥ 2.
fn dense_2d(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize)> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    let (rows, cols) = match t.shape() {
        [rows, rest @ ..] if !rest.is_empty() => (*rows, rest.iter().product::<usize>()),
        _ => {
            return Err(Error::shape(
                op,
                format!(
                    "{what} must have at least 2 dimensions, got {:?}",
                    t.shape()
                ),
            ))
        }
    };
    if t.row_words() != cols || t.parts().len() != 1 {
        return Err(Error::Invalid {
            op,
            detail: format!("{what} must be dense, in one buffer"),
        });
    }
    Ok((rows, cols))
}

/// `dX = dY·W` (or `dX += dY·W` with `accumulate`): `dy` f32 `[M, N]`, `w`
/// a GEMM weight `[N, K]` (f32, bf16, int8 or int4, as [`Tensor::weight`]
/// or `gemm::quant` stores it, in
/// any number of parts), `dx` f32 `[M, K]`, all dense but the weight (`dy`
/// and `dx` may have more dimensions: `[M, …]`, the rest flattened).
pub fn gemm_input_grad(
    k: &Kernels,
    dy: &Tensor,
    w: &Tensor,
    dx: &Tensor,
    accumulate: bool,
) -> Result<Vec<Dispatch>> {
    let n = w.shape().first().copied().unwrap_or(0);
    gemm_input_grad_rows(k, dy, w, 0..n, dx, accumulate)
}

/// `dX = (dY ⊙ c)·W` (`+=` with `accumulate`), `c[o] = scale[offset + o]`
/// per column of `dY`: the gradient of a gated residual `h + c ⊙ (x·Wᵀ)`
/// through its GEMM, the gate folded in.
pub fn gemm_input_grad_scaled(
    k: &Kernels,
    dy: &Tensor,
    (scale, offset): (&Tensor, usize),
    w: &Tensor,
    dx: &Tensor,
    accumulate: bool,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm_input_grad";
    let n = w.shape().first().copied().unwrap_or(0);
    if scale.dtype() != DType::F32 || offset + n > scale.len() {
        return Err(Error::shape(
            OP,
            format!(
                "a scale of {} values cannot give {n} columns from offset {offset}",
                scale.len()
            ),
        ));
    }
    if scale.buffer("scale")? == dx.buffer("dX")? {
        return Err(Error::Invalid {
            op: OP,
            detail: "the scale and dX must be different tensors".into(),
        });
    }
    input_grad(k, dy, w, 0..n, dx, accumulate, Some((scale, offset)))
}

/// [`gemm_input_grad`] through rows `rows` of `w` only (`dy` `[M, rows.len()]`):
/// one member of a joined weight (the Q, K or V rows of `q_proj | k_proj |
/// v_proj`).
pub fn gemm_input_grad_rows(
    k: &Kernels,
    dy: &Tensor,
    w: &Tensor,
    rows: std::ops::Range<usize>,
    dx: &Tensor,
    accumulate: bool,
) -> Result<Vec<Dispatch>> {
    input_grad(k, dy, w, rows, dx, accumulate, None)
}

/// The shapes of [`gemm_input_grad_rows`]'s tensors: `(M, N, K)`.
fn check(
    dy: &Tensor,
    w: &Tensor,
    rows: &std::ops::Range<usize>,
    dx: &Tensor,
) -> Result<(usize, usize, usize)> {
    const OP: &str = "gemm_input_grad";
    let (m, n) = dense_2d(OP, "dY", dy)?;
    let (m2, kk) = dense_2d(OP, "dX", dx)?;
    let w_rows = w.shape().first().copied().unwrap_or(0);
    if w.shape().len() != 2
        || w.shape()[1] != kk
        || rows.end > w_rows
        || rows.start > rows.end
        || rows.len() != n
        || m2 != m
    {
        return Err(Error::shape(
            OP,
            format!(
                "dY {:?} · W {:?} (rows {rows:?}) does not give dX {:?} (W's rows must be N for dY [M, N], dX [M, K])",
                dy.shape(),
                w.shape(),
                dx.shape()
            ),
        ));
    }
    if dy.buffer("dY")? == dx.buffer("dX")? {
        return Err(Error::Invalid {
            op: OP,
            detail: "dY and dX must be different tensors".into(),
        });
    }
    Ok((m, n, kk))
}

fn input_grad(
    k: &Kernels,
    dy: &Tensor,
    w: &Tensor,
    rows: std::ops::Range<usize>,
    dx: &Tensor,
    accumulate: bool,
    scale: Option<(&Tensor, usize)>,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm_input_grad";
    let (m, n, kk) = check(dy, w, &rows, dx)?;
    let shader = match w.dtype() {
        DType::F32 => &GEMM_BACKWARD_F32,
        DType::BF16 => &GEMM_BACKWARD_BF16,
        DType::Int8 { .. } => &GEMM_BACKWARD_INT8,
        DType::Int4 { .. } => &GEMM_BACKWARD_INT4,
        other => {
            return Err(Error::DType {
                op: OP,
                expected: "f32, bf16, int8 or int4 weight".into(),
                found: other.to_string(),
            })
        }
    };
    // A quantized row's scales follow its values (gemm::quant's layout).
    let (q_scales, q_group) = match w.dtype() {
        DType::Int8 { group } | DType::Int4 { group } => {
            (u32_of(OP, 4 * w.dtype().quant_loads(kk))?, group.max(1))
        }
        _ => (0, 1),
    };
    if m == 0 || kk == 0 {
        return Ok(Vec::new());
    }
    let gpu = k.gpu();
    let pipeline = k.pipeline(shader, "gemm_input_grad", &[("WG", BACKWARD_WG as f64)])?;
    let grid = [
        u32_of(OP, kk.div_ceil(BACKWARD_WG as usize))?,
        u32_of(OP, m.div_ceil(BACKWARD_ROWS as usize))?,
        1,
    ];
    // The parts that hold rows of the range, and which of its rows; an empty
    // range still writes dX (zeros, or leaves it when accumulating).
    let mut spans: Vec<(&crate::tensor::Part, usize, usize)> = w
        .parts()
        .iter()
        .filter_map(|p| {
            let (lo, hi) = (rows.start.max(p.rows.start), rows.end.min(p.rows.end));
            (lo < hi).then_some((p, lo, hi))
        })
        .collect();
    if spans.is_empty() {
        spans.push((&w.parts()[0], rows.start, rows.start));
    }
    let mut out = Vec::new();
    for (i, &(part, lo, hi)) in spans.iter().enumerate() {
        let params = Params {
            m: u32_of(OP, m)?,
            n: u32_of(OP, n)?,
            k: u32_of(OP, kk)?,
            w_row_words: u32_of(OP, w.row_words())?,
            n_first: u32_of(OP, lo - rows.start)?,
            n_rows: u32_of(OP, hi - lo)?,
            w_first: u32_of(OP, lo.saturating_sub(part.rows.start))?,
            accumulate: u32::from(accumulate || i > 0),
            scaled: u32::from(scale.is_some()),
            scale_off: u32_of(OP, scale.map_or(0, |s| s.1))?,
            q_scales,
            q_group,
        };
        let scale_buf = match scale {
            Some((t, _)) => t.buffer("scale")?,
            None => k.dummy.buffer("dummy")?,
        };
        let buffers = [dy.buffer("dY")?, &part.buffer, dx.buffer("dX")?, scale_buf];
        out.push(dispatch(
            gpu,
            OP,
            pipeline.clone(),
            Some(&params),
            &buffers,
            grid,
        )?);
    }
    Ok(out)
}

/// The CPU reference: `dX = dY·W` (`+ dX` with `accumulate`) in f64, `w`
/// `[N, K]` as f32 values (bf16 weights: their rounded values).
#[cfg(any(test, feature = "reference"))]
pub fn gemm_input_grad_reference(
    dy: &[f32],
    w: &[f32],
    m: usize,
    n: usize,
    k: usize,
    dx: Option<&[f32]>,
) -> Vec<f64> {
    (0..m * k)
        .map(|i| {
            let (r, c) = (i / k, i % k);
            let s: f64 = (0..n)
                .map(|o| dy[r * n + o] as f64 * w[o * k + c] as f64)
                .sum();
            s + dx.map_or(0.0, |d| d[i] as f64)
        })
        .collect()
}

const ROWS_CONSTS: &[(&str, u32)] = &[("ROWS", BACKWARD_ROWS)];

pub const GEMM_BACKWARD_F32: Shader = Shader {
    name: "gemm_backward_f32",
    files: &[
        wgsl!("gemm/gemm_backward_f32.wgsl"),
        wgsl!("gemm/gemm_backward.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROWS_CONSTS,
};

pub const GEMM_BACKWARD_BF16: Shader = Shader {
    name: "gemm_backward_bf16",
    files: &[
        wgsl!("gemm/gemm_backward_bf16.wgsl"),
        wgsl!("gemm/gemm_backward.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROWS_CONSTS,
};

/// The backward modules of this family (for the translation and uniform tests).
pub const GEMM_BACKWARD_INT8: Shader = Shader {
    name: "gemm_backward_int8",
    files: &[
        wgsl!("gemm/gemm_backward_int8.wgsl"),
        wgsl!("gemm/gemm_backward.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROWS_CONSTS,
};

pub const GEMM_BACKWARD_INT4: Shader = Shader {
    name: "gemm_backward_int4",
    files: &[
        wgsl!("gemm/gemm_backward_int4.wgsl"),
        wgsl!("gemm/gemm_backward.wgsl"),
    ],
    needs_subgroups: false,
    consts: ROWS_CONSTS,
};

pub const BACKWARD_SHADERS: &[&Shader] = &[
    &GEMM_BACKWARD_F32,
    &GEMM_BACKWARD_BF16,
    &GEMM_BACKWARD_INT8,
    &GEMM_BACKWARD_INT4,
];
