//! Backward passes of the action expert's elementwise steps (shader
//! `elementwise_backward.wgsl`), for real-time chunking's vector–Jacobian
//! product (SPEC §10), the modulation fixed:
//! - [`geglu_backward`]: `a = gelu_tanh(gate)·up` from the GEMM's
//!   pre-activation `pre` `[R, 2F]` in the interleaved GeGLU weight's column
//!   order (`gate` of unit `j` at `2j`, `up` at `2j + 1`), `da` `[R, F]` →
//!   `dpre` `[R, 2F]` in the same order, so `dpre·W` (the GEMM's input
//!   gradient with the interleaved weight) is the MLP input's gradient;
//! - [`gate_rows`]: the gated residual `h + gate ⊙ f`'s branch gradient
//!   `df = dh ⊙ gate`, the gate a row of the adaRMS modulation.
//!
//! Versions: one, portable (one invocation per unit, no subgroups, no f16).

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

uniform! {
    pub(crate) struct Params {
        n: u32,
        width: u32,
        rows_per_cond: u32,
        cond_stride: u32,
        cond_offset: u32,
        _pad: [u32; 3],
    }
}

const BACKWARD_WG: u32 = 64;

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// `[rows, cols]` of a dense 2-D f32 tensor in one buffer.
fn dense_2d(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize)> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    let &[rows, cols] = t.shape() else {
        return Err(Error::shape(
            op,
            format!("{what} must be 2-D, got {:?}", t.shape()),
        ));
    };
    if t.row_words() != cols || t.parts().len() != 1 {
        return Err(Error::Invalid {
            op,
            detail: format!("{what} must be dense, in one buffer"),
        });
    }
    Ok((rows, cols))
}

fn build(
    k: &Kernels,
    op: &'static str,
    entry: &str,
    params: Params,
    buffers: [&wgpu::Buffer; 3],
) -> Result<Dispatch> {
    let gpu = k.gpu();
    let pipeline = k.pipeline(&ELEMENTWISE_BACKWARD, entry, &[("WG", BACKWARD_WG as f64)])?;
    let groups = u32_of(op, (params.n as usize).div_ceil(BACKWARD_WG as usize))?;
    dispatch(
        gpu,
        op,
        pipeline,
        Some(&params),
        &buffers,
        grid_1d(gpu, groups),
    )
}

/// `dpre` `[R, 2F]` from `pre` `[R, 2F]` (interleaved gate, up) and `da` `[R, F]`.
pub fn geglu_backward(k: &Kernels, pre: &Tensor, da: &Tensor, dpre: &Tensor) -> Result<Dispatch> {
    const OP: &str = "geglu_backward";
    let (r, f2) = dense_2d(OP, "pre", pre)?;
    let (r2, f) = dense_2d(OP, "da", da)?;
    dense_2d(OP, "dpre", dpre)?;
    if f2 != 2 * f || r2 != r || dpre.shape() != pre.shape() {
        return Err(Error::shape(
            OP,
            format!(
                "pre {:?}, da {:?}, dpre {:?}: want pre and dpre [R, 2F], da [R, F]",
                pre.shape(),
                da.shape(),
                dpre.shape()
            ),
        ));
    }
    let out = dpre.buffer("dpre")?;
    if out == pre.buffer("pre")? || out == da.buffer("da")? {
        return Err(Error::Invalid {
            op: OP,
            detail: "dpre must be a tensor other than pre and da".into(),
        });
    }
    let params = Params {
        n: u32_of(OP, r * f)?,
        width: u32_of(OP, f)?,
        rows_per_cond: 1,
        cond_stride: 0,
        cond_offset: 0,
        _pad: [0; 3],
    };
    build(
        k,
        OP,
        "geglu_backward",
        params,
        [pre.buffer("pre")?, da.buffer("da")?, out],
    )
}

/// `df = dh ⊙ gate` for `dh` `[R, W]`: row `i`'s gate at
/// `m[offset + (i / rows_per_cond)·row_stride ..]` (row stride 0 broadcasts).
pub fn gate_rows(
    k: &Kernels,
    dh: &Tensor,
    m: &Tensor,
    offset: usize,
    row_stride: usize,
    rows_per_cond: usize,
    df: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "gate_rows";
    let (r, w) = dense_2d(OP, "dh", dh)?;
    dense_2d(OP, "df", df)?;
    if df.shape() != dh.shape() {
        return Err(Error::shape(
            OP,
            format!("df {:?} must have dh's shape {:?}", df.shape(), dh.shape()),
        ));
    }
    if m.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 modulation".into(),
            found: m.dtype().to_string(),
        });
    }
    if rows_per_cond == 0 {
        return Err(Error::shape(OP, "rows_per_cond must be at least 1"));
    }
    let last = r.saturating_sub(1) / rows_per_cond;
    if r > 0 && offset + last * row_stride + w > m.len() {
        return Err(Error::shape(
            OP,
            format!(
                "modulation of {} values cannot give a gate of width {w} to {r} rows (offset {offset}, row stride {row_stride})",
                m.len()
            ),
        ));
    }
    let out = df.buffer("df")?;
    if out == dh.buffer("dh")? || out == m.buffer("m")? {
        return Err(Error::Invalid {
            op: OP,
            detail: "df must be a tensor other than dh and m".into(),
        });
    }
    let params = Params {
        n: u32_of(OP, r * w)?,
        width: u32_of(OP, w.max(1))?,
        rows_per_cond: u32_of(OP, rows_per_cond)?,
        cond_stride: u32_of(OP, row_stride)?,
        cond_offset: u32_of(OP, offset)?,
        _pad: [0; 3],
    };
    build(
        k,
        OP,
        "gate_rows",
        params,
        [dh.buffer("dh")?, m.buffer("m")?, out],
    )
}

uniform! {
    pub(crate) struct RtcParams {
        n: u32,
        width: u32,
        t: f32,
        dt: f32,
        wg: f32,
        _pad: [u32; 3],
    }
}

/// Checks that every tensor is f32, dense and of `shape`.
fn same_f32(op: &'static str, shape: &[usize], ts: &[(&str, &Tensor)]) -> Result<()> {
    for (what, t) in ts {
        let leading = if shape.len() <= 1 { 1 } else { shape[0] };
        if t.dtype() != DType::F32 || t.shape() != shape || t.row_words() * leading != t.len() {
            return Err(Error::shape(
                op,
                format!(
                    "{what} must be dense f32 {shape:?}, got {} {:?}",
                    t.dtype(),
                    t.shape()
                ),
            ));
        }
    }
    Ok(())
}

fn rtc_dispatch(
    k: &Kernels,
    op: &'static str,
    shader: &Shader,
    params: RtcParams,
    buffers: &[&wgpu::Buffer],
) -> Result<Dispatch> {
    let gpu = k.gpu();
    let pipeline = k.pipeline(shader, op, &[("WG", BACKWARD_WG as f64)])?;
    let groups = u32_of(op, (params.n as usize).div_ceil(BACKWARD_WG as usize))?;
    dispatch(
        gpu,
        op,
        pipeline,
        Some(&params),
        buffers,
        grid_1d(gpu, groups),
    )
}

/// Real-time chunking's weighted error at flow time `t` (SPEC §10):
/// `r = w[row]·(y − (x − t·v))` for `x`, `v`, `y`, `r` `[rows, D]` and the
/// prefix weights `w` `[rows]`.
pub fn rtc_error(
    k: &Kernels,
    x: &Tensor,
    v: &Tensor,
    y: &Tensor,
    w: &Tensor,
    t: f32,
    r: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "rtc_error";
    let (rows, width) = dense_2d(OP, "x", x)?;
    same_f32(OP, x.shape(), &[("v", v), ("y", y), ("r", r)])?;
    same_f32(OP, &[rows], &[("w", w)])?;
    let out = r.buffer("r")?;
    for (what, t) in [("x", x), ("v", v), ("y", y), ("w", w)] {
        if t.buffer(what)? == out {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("r must be a tensor other than {what}"),
            });
        }
    }
    let params = RtcParams {
        n: u32_of(OP, rows * width)?,
        width: u32_of(OP, width.max(1))?,
        t,
        dt: 0.0,
        wg: 0.0,
        _pad: [0; 3],
    };
    rtc_dispatch(
        k,
        OP,
        &RTC_ERROR,
        params,
        &[
            x.buffer("x")?,
            v.buffer("v")?,
            y.buffer("y")?,
            w.buffer("w")?,
            out,
        ],
    )
}

/// Real-time chunking's guided Euler update (SPEC §10):
/// `x ← x − dt·v + dt·wg·(r − t·dx)`, all `[rows, D]`.
#[allow(clippy::too_many_arguments)]
pub fn rtc_update(
    k: &Kernels,
    v: &Tensor,
    r: &Tensor,
    dx: &Tensor,
    t: f32,
    dt: f32,
    wg: f32,
    x: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "rtc_update";
    let (rows, width) = dense_2d(OP, "x", x)?;
    same_f32(OP, x.shape(), &[("v", v), ("r", r), ("dx", dx)])?;
    let out = x.buffer("x")?;
    for (what, t) in [("v", v), ("r", r), ("dx", dx)] {
        if t.buffer(what)? == out {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("x must be a tensor other than {what}"),
            });
        }
    }
    let params = RtcParams {
        n: u32_of(OP, rows * width)?,
        width: u32_of(OP, width.max(1))?,
        t,
        dt,
        wg,
        _pad: [0; 3],
    };
    rtc_dispatch(
        k,
        OP,
        &RTC_UPDATE,
        params,
        &[v.buffer("v")?, r.buffer("r")?, dx.buffer("dx")?, out],
    )
}

/// [`geglu_backward`]'s CPU reference in f64.
#[cfg(any(test, feature = "reference"))]
pub fn geglu_backward_reference(pre: &[f32], da: &[f32]) -> Vec<f64> {
    use crate::gemm::gelu_tanh;
    let c = (2.0 / std::f64::consts::PI).sqrt();
    pre.chunks(2)
        .zip(da)
        .flat_map(|(gu, &d)| {
            let (g, u, d) = (gu[0] as f64, gu[1] as f64, d as f64);
            let t = (c * (g + 0.044715 * g * g * g)).tanh();
            let dgelu =
                0.5 * (1.0 + t) + 0.5 * g * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * g * g);
            [d * u * dgelu, d * gelu_tanh(g)]
        })
        .collect()
}

/// [`gate_rows`]'s CPU reference in f64.
#[cfg(any(test, feature = "reference"))]
pub fn gate_rows_reference(
    dh: &[f32],
    m: &[f32],
    offset: usize,
    row_stride: usize,
    rows_per_cond: usize,
    width: usize,
) -> Vec<f64> {
    dh.iter()
        .enumerate()
        .map(|(i, &v)| {
            let (row, j) = (i / width, i % width);
            v as f64 * m[offset + (row / rows_per_cond) * row_stride + j] as f64
        })
        .collect()
}

pub const ELEMENTWISE_BACKWARD: Shader = Shader {
    name: "elementwise_backward",
    files: &[wgsl!("elementwise/elementwise_backward.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const RTC_ERROR: Shader = Shader {
    name: "rtc_error",
    files: &[wgsl!("elementwise/rtc_error.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const RTC_UPDATE: Shader = Shader {
    name: "rtc_update",
    files: &[wgsl!("elementwise/rtc_update.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// The backward modules of this family (for the translation and uniform tests).
pub const BACKWARD_SHADERS: &[&Shader] = &[&ELEMENTWISE_BACKWARD, &RTC_ERROR, &RTC_UPDATE];
