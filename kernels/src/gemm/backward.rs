//! The GEMM's input gradient (shader `gemm_backward.wgsl`): for the forward
//! `y = x·Wᵀ (+ b)` with `W` `[N, K]` fixed, [`gemm_input_grad`] computes
//! `dX = dY·W` `[M, K]` from `dY` `[M, N]` — real-time chunking's
//! vector–Jacobian product through every Linear layer of the action expert
//! (SPEC §10). The bias and every epilogue but the activation are constants
//! or identities here; an activation's derivative is a separate kernel.
//!
//! Versions ([`subgroup_version`], the `gemm_backward` family of
//! [`crate::choice`]): `portable` (no subgroups, no f16; every adapter, GL
//! too) and `sg` (8-lane subgroups: a lane loads the `dY` values of one
//! weight row in 8 and the others receive them by broadcast), each in four
//! modules by weight dtype, f32, bf16, int8 and int4 (SPEC §11: each weight
//! value dequantized to `q · scale` as the forward's load of W does). They
//! read the weights as every forward version stores them. Each invocation
//! computes four columns of `dX` for up to [`BACKWARD_ROWS`] rows (`M` split
//! into even blocks), reading each weight value once for them. A weight stored in several parts is one dispatch per part,
//! the later ones accumulating; `accumulate` makes the first one add too
//! (`dX += dY·W`, the sum of several branches' gradients).
//!
//! Fusions, each one dispatch where it would be two or three (same
//! pipeline, chosen by the uniform): [`gemm_input_grad_members`] sums the
//! members of a joined projection (Q, K, V), [`gemm_input_grad_geglu`]
//! writes GeGLU's pre-activation gradient instead of `dX`, and
//! [`gemm_input_grad_rtc_update`] the guided solve's Euler step.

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
        n2: u32,
        n3: u32,
        out_mode: u32,
        t: f32,
        dt: f32,
        wg: f32,
        q_scales: u32,
        q_group: u32,
        _pad: [u32; 2],
    }
}

/// The most rows of `dX` an invocation computes (`MAX_ROWS` in the shader;
/// its `ROWS` is `M` split into even blocks of at most this many).
pub const BACKWARD_ROWS: u32 = 16;

/// Columns of `dX` an invocation computes (a vec4).
const BACKWARD_COLS: usize = 4;

/// Invocations per workgroup: 8 on a CPU adapter, one SIMD program, so that
/// a narrow `dX` (64 columns) still spreads over two workgroups (cores), and
/// in the subgroup version (a workgroup is one subgroup); 64 elsewhere.
fn backward_wg(k: &Kernels) -> usize {
    if k.gpu().is_software() || k.choice().gemm_backward_sg {
        8
    } else {
        64
    }
}

/// Whether the input gradient runs the subgroup version on `gpu`: by
/// default where subgroups have exactly 8 lanes; `forced` (`sg` or
/// `portable`, as `D2VLA_KERNELS="gemm_backward=…"` gives it) over that.
pub fn subgroup_version(gpu: &crate::gpu::Gpu, forced: Option<&str>) -> Result<bool> {
    let sg8 = gpu.subgroup_size() == Some(8);
    match forced {
        None => Ok(sg8),
        Some("portable") => Ok(false),
        Some("sg") if sg8 => Ok(true),
        Some("sg") => Err(Error::Invalid {
            op: "gemm_backward",
            detail: "the subgroup version needs subgroups of exactly 8 lanes".into(),
        }),
        Some(other) => Err(Error::Invalid {
            op: "gemm_backward",
            detail: format!("unknown version '{other}' (sg or portable)"),
        }),
    }
}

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
    let o = Opts {
        accumulate,
        scale: Some((scale, offset)),
        ..Opts::default()
    };
    input_grad(k, dy, w, 0..n, dx, o)
}

/// The gated MLP's backward through its down projection and activation in
/// one dispatch: `da = (dY ⊙ c)·W` as [`gemm_input_grad_scaled`], then
/// [`crate::elementwise::backward::geglu_backward`]'s `dpre` from `pre`
/// (`[M, 2K]`, the interleaved gate and up pre-activation) and `da`,
/// written to `dpre` (`[M, 2K]`). `w` must be in one part (an activation
/// cannot follow partial sums); `Ok(None)` where it is not.
pub fn gemm_input_grad_geglu(
    k: &Kernels,
    dy: &Tensor,
    (scale, offset): (&Tensor, usize),
    w: &Tensor,
    pre: &Tensor,
    dpre: &Tensor,
) -> Result<Option<Vec<Dispatch>>> {
    const OP: &str = "gemm_input_grad";
    if w.parts().len() != 1 {
        return Ok(None);
    }
    let n = w.shape().first().copied().unwrap_or(0);
    let kk = w.shape().get(1).copied().unwrap_or(0);
    let (m, _) = dense_2d(OP, "dY", dy)?;
    let (pm, pc) = dense_2d(OP, "pre", pre)?;
    let (dm, dc) = dense_2d(OP, "dpre", dpre)?;
    if (pm, pc) != (m, 2 * kk) || (dm, dc) != (m, 2 * kk) {
        return Err(Error::shape(
            OP,
            format!(
                "pre {:?} and dpre {:?} must be [M, 2K] for dY {:?} and W {:?}",
                pre.shape(),
                dpre.shape(),
                dy.shape(),
                w.shape()
            ),
        ));
    }
    let out = dpre.buffer("dpre")?;
    if [pre.buffer("pre")?, scale.buffer("scale")?, dy.buffer("dY")?].contains(&out) {
        return Err(Error::Invalid {
            op: OP,
            detail: "dpre must be a tensor other than dY, pre and the scale".into(),
        });
    }
    if scale.dtype() != DType::F32 || offset + n > scale.len() {
        return Err(Error::shape(
            OP,
            format!(
                "a scale of {} values cannot give {n} columns from offset {offset}",
                scale.len()
            ),
        ));
    }
    let o = Opts {
        scale: Some((scale, offset)),
        out: Out::Geglu(pre),
        ..Opts::default()
    };
    input_grad(k, dy, w, 0..n, dpre, o).map(Some)
}

/// The guided solve's Euler step (SPEC §10) fused into the gradient through
/// `action_in_proj`: with `d = dY·W` (`[M, K]`, not written),
/// `x ← (x − dt·v) + dt·wg·(r − t·d)` — [`gemm_input_grad`] then
/// [`crate::elementwise::backward::rtc_update`] in one dispatch. `v`, `r`
/// and `x` are f32 `[M, K]`, dense. `w` must be in one part (the update
/// cannot follow partial sums); `Ok(None)` where it is not.
pub fn gemm_input_grad_rtc_update(
    k: &Kernels,
    dy: &Tensor,
    w: &Tensor,
    (v, r): (&Tensor, &Tensor),
    (t, dt, wg): (f32, f32, f32),
    x: &Tensor,
) -> Result<Option<Vec<Dispatch>>> {
    const OP: &str = "gemm_input_grad";
    if w.parts().len() != 1 {
        return Ok(None);
    }
    let shape = dense_2d(OP, "x", x)?;
    for (what, t) in [("v", v), ("r", r)] {
        if dense_2d(OP, what, t)? != shape {
            return Err(Error::shape(
                OP,
                format!("{what} {:?} must have x's shape {:?}", t.shape(), x.shape()),
            ));
        }
        if t.buffer(what)? == x.buffer("x")? {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("x must be a tensor other than {what}"),
            });
        }
    }
    let n = w.shape().first().copied().unwrap_or(0);
    let o = Opts {
        out: Out::Update { v, r, t, dt, wg },
        ..Opts::default()
    };
    input_grad(k, dy, w, 0..n, x, o).map(Some)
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
    let o = Opts {
        accumulate,
        ..Opts::default()
    };
    input_grad(k, dy, w, rows, dx, o)
}

/// `dX = Σᵢ dYᵢ·W[rowsᵢ]` (`+=` with `accumulate`) over one to three
/// consecutive row ranges of `w` (each `dYᵢ` `[M, rowsᵢ.len()]`): the
/// gradient through a joined projection from its members' gradients (the Q,
/// K and V of `q_proj | k_proj | v_proj`). One dispatch where the ranges lie
/// in one part of `w`, else one per member, the later ones accumulating.
pub fn gemm_input_grad_members(
    k: &Kernels,
    members: &[(&Tensor, std::ops::Range<usize>)],
    w: &Tensor,
    dx: &Tensor,
    accumulate: bool,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm_input_grad";
    let consecutive = members.windows(2).all(|p| p[0].1.end == p[1].1.start);
    if members.is_empty() || members.len() > 3 || !consecutive {
        return Err(Error::Invalid {
            op: OP,
            detail: format!(
                "one to three consecutive row ranges, got {:?}",
                members.iter().map(|m| m.1.clone()).collect::<Vec<_>>()
            ),
        });
    }
    let (first, last) = (members[0].1.start, members[members.len() - 1].1.end);
    let one_part = w
        .parts()
        .iter()
        .any(|p| p.rows.start <= first && last <= p.rows.end);
    if !one_part {
        let mut out = Vec::new();
        for (i, (dy, rows)) in members.iter().enumerate() {
            out.extend(gemm_input_grad_rows(
                k,
                dy,
                w,
                rows.clone(),
                dx,
                accumulate || i > 0,
            )?);
        }
        return Ok(out);
    }
    let more: Vec<&Tensor> = members[1..].iter().map(|m| m.0).collect();
    for (dy, rows) in &members[1..] {
        check(dy, w, rows, (dx, 1))?;
    }
    let (dy, rows) = &members[0];
    let o = Opts {
        accumulate,
        more: &more,
        ..Opts::default()
    };
    input_grad(k, dy, w, rows.clone(), dx, o)
}

/// What an input gradient adds to `dX = dY·W[rows]`.
#[derive(Default)]
struct Opts<'a> {
    accumulate: bool,
    /// A gate per column of `dY`.
    scale: Option<(&'a Tensor, usize)>,
    /// Members whose rows follow (in one part).
    more: &'a [&'a Tensor],
    /// What is written.
    out: Out<'a>,
}

/// What an input gradient writes (`out_mode` in the shader).
#[derive(Clone, Copy, Default)]
enum Out<'a> {
    /// `dX` itself.
    #[default]
    Dx,
    /// The GeGLU pre-activation's gradient `[M, 2K]` from `pre`.
    Geglu(&'a Tensor),
    /// The guided solve's Euler update of `x` (in `dX`'s place) from `v`,
    /// `r` and `(t, dt, wg)`.
    Update {
        v: &'a Tensor,
        r: &'a Tensor,
        t: f32,
        dt: f32,
        wg: f32,
    },
}

impl<'a> Out<'a> {
    fn code(&self) -> u32 {
        match self {
            Out::Dx => 0,
            Out::Geglu(_) => 1,
            Out::Update { .. } => 2,
        }
    }

    /// `(t, dt, wg)` of the update (zeros otherwise).
    fn update(&self) -> (f32, f32, f32) {
        match *self {
            Out::Update { t, dt, wg, .. } => (t, dt, wg),
            _ => (0.0, 0.0, 0.0),
        }
    }

    /// Bindings 5, 6 and 7: the members' `dY` (the update's `v` and `r`
    /// in their place) and GeGLU's `pre`, `dummy` where unused.
    fn buffers(
        &self,
        more: &[&'a Tensor],
        dummy: &'a wgpu::Buffer,
    ) -> Result<[&'a wgpu::Buffer; 3]> {
        let member = |i: usize| more.get(i).map_or(Ok(dummy), |t| t.buffer("dY"));
        Ok(match *self {
            Out::Dx => [member(0)?, member(1)?, dummy],
            Out::Geglu(pre) => [member(0)?, member(1)?, pre.buffer("pre")?],
            Out::Update { v, r, .. } => [v.buffer("v")?, r.buffer("r")?, dummy],
        })
    }
}

/// The shapes of [`gemm_input_grad_rows`]'s tensors: `(M, N, K)` (`dX`
/// `[M, per·K]`).
fn check(
    dy: &Tensor,
    w: &Tensor,
    rows: &std::ops::Range<usize>,
    (dx, per): (&Tensor, usize),
) -> Result<(usize, usize, usize)> {
    const OP: &str = "gemm_input_grad";
    let (m, n) = dense_2d(OP, "dY", dy)?;
    let (m2, cols) = dense_2d(OP, "dX", dx)?;
    let kk = cols / per;
    let w_rows = w.shape().first().copied().unwrap_or(0);
    if w.shape().len() != 2
        || w.shape()[1] != kk
        || cols != per * kk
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

/// The parts of `w` that hold rows of the range, and which of its rows; an
/// empty range still writes dX (zeros, or leaves it when accumulating).
fn spans<'w>(
    w: &'w Tensor,
    rows: &std::ops::Range<usize>,
) -> Vec<(&'w crate::tensor::Part, usize, usize)> {
    let mut spans: Vec<_> = w
        .parts()
        .iter()
        .filter_map(|p| {
            let (lo, hi) = (rows.start.max(p.rows.start), rows.end.min(p.rows.end));
            (lo < hi).then_some((p, lo, hi))
        })
        .collect();
    if spans.is_empty() {
        let parts = w.parts();
        let part = parts
            .iter()
            .find(|p| p.rows.contains(&rows.start))
            .unwrap_or(&parts[0]);
        spans.push((part, rows.start, rows.start));
    }
    spans
}

/// The version's module for the weight dtype, its pipeline for `M` (rows
/// split evenly into blocks, 4 a vec4 in the subgroup version) and the grid
/// over `dX` `[M, K]`.
fn pipeline_and_grid(
    k: &Kernels,
    dtype: DType,
    m: usize,
    kk: usize,
) -> Result<(wgpu::ComputePipeline, [u32; 3])> {
    const OP: &str = "gemm_input_grad";
    let sg = k.choice().gemm_backward_sg;
    let shader = match (dtype, sg) {
        (DType::F32, false) => &GEMM_BACKWARD_F32,
        (DType::BF16, false) => &GEMM_BACKWARD_BF16,
        (DType::Int8 { .. }, false) => &GEMM_BACKWARD_INT8,
        (DType::Int4 { .. }, false) => &GEMM_BACKWARD_INT4,
        (DType::F32, true) => &GEMM_BACKWARD_SG_F32,
        (DType::BF16, true) => &GEMM_BACKWARD_SG_BF16,
        (DType::Int8 { .. }, true) => &GEMM_BACKWARD_SG_INT8,
        (DType::Int4 { .. }, true) => &GEMM_BACKWARD_SG_INT4,
        (other, _) => {
            return Err(Error::DType {
                op: OP,
                expected: "f32, bf16, int8 or int4 weight".into(),
                found: other.to_string(),
            })
        }
    };
    let wg = backward_wg(k);
    let rows_per = m.div_ceil(m.div_ceil(BACKWARD_ROWS as usize));
    let (consts, rows_per) = match sg {
        true => {
            let r = rows_per.next_multiple_of(4);
            ([("ROWS", r as f64), ("QR", (r / 4) as f64)], r)
        }
        false => ([("WG", wg as f64), ("ROWS", rows_per as f64)], rows_per),
    };
    let pipeline = k.pipeline(shader, "gemm_input_grad", &consts)?;
    let grid = [
        u32_of(OP, kk.div_ceil(wg * BACKWARD_COLS))?,
        u32_of(OP, m.div_ceil(rows_per))?,
        1,
    ];
    Ok((pipeline, grid))
}

fn input_grad(
    k: &Kernels,
    dy: &Tensor,
    w: &Tensor,
    rows: std::ops::Range<usize>,
    dx: &Tensor,
    o: Opts<'_>,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm_input_grad";
    let Opts {
        accumulate,
        scale,
        more,
        out: mode,
    } = o;
    let per = 1 + usize::from(matches!(mode, Out::Geglu(_)));
    let (m, n, kk) = check(dy, w, &rows, (dx, per))?;
    // The members after the first (their rows follow `rows` in one part).
    let widths = more
        .iter()
        .map(|t| Ok(dense_2d(OP, "dY", t)?.1))
        .collect::<Result<Vec<usize>>>()?;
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
    let (pipeline, grid) = pipeline_and_grid(k, w.dtype(), m, kk)?;
    let mut out = Vec::new();
    for (i, &(part, lo, hi)) in spans(w, &rows).iter().enumerate() {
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
            n2: u32_of(OP, widths.first().copied().unwrap_or(0))?,
            n3: u32_of(OP, widths.get(1).copied().unwrap_or(0))?,
            out_mode: mode.code(),
            t: mode.update().0,
            dt: mode.update().1,
            wg: mode.update().2,
            q_scales,
            q_group,
            _pad: [0; 2],
        };
        let dummy = k.dummy.buffer("dummy")?;
        let scale_buf = scale.map_or(Ok(dummy), |(t, _)| t.buffer("scale"))?;
        let [dy2, dy3, pre] = mode.buffers(more, dummy)?;
        let buffers = [
            dy.buffer("dY")?,
            &part.buffer,
            dx.buffer("dX")?,
            scale_buf,
            dy2,
            dy3,
            pre,
        ];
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

const ROWS_CONSTS: &[(&str, u32)] = &[("MAX_ROWS", BACKWARD_ROWS)];

/// A module of the input gradient: the dtype's file, the shared part, the
/// version's entry (the subgroup one after lane.wgsl's broadcasts).
macro_rules! backward_shader {
    ($name:literal, $dtype:literal, portable) => {
        Shader {
            name: $name,
            files: &[
                wgsl!($dtype),
                wgsl!("gemm/gemm_backward.wgsl"),
                wgsl!("gemm/gemm_backward_main.wgsl"),
            ],
            needs_subgroups: false,
            consts: ROWS_CONSTS,
        }
    };
    ($name:literal, $dtype:literal, sg) => {
        Shader {
            name: $name,
            files: &[
                wgsl!($dtype),
                wgsl!("gemm/gemm_backward.wgsl"),
                crate::shader::common::LANE,
                wgsl!("gemm/gemm_backward_sg.wgsl"),
            ],
            needs_subgroups: true,
            consts: ROWS_CONSTS,
        }
    };
}

pub const GEMM_BACKWARD_F32: Shader =
    backward_shader!("gemm_backward_f32", "gemm/gemm_backward_f32.wgsl", portable);
pub const GEMM_BACKWARD_BF16: Shader = backward_shader!(
    "gemm_backward_bf16",
    "gemm/gemm_backward_bf16.wgsl",
    portable
);
pub const GEMM_BACKWARD_INT8: Shader = backward_shader!(
    "gemm_backward_int8",
    "gemm/gemm_backward_int8.wgsl",
    portable
);
pub const GEMM_BACKWARD_INT4: Shader = backward_shader!(
    "gemm_backward_int4",
    "gemm/gemm_backward_int4.wgsl",
    portable
);
pub const GEMM_BACKWARD_SG_F32: Shader =
    backward_shader!("gemm_backward_sg_f32", "gemm/gemm_backward_f32.wgsl", sg);
pub const GEMM_BACKWARD_SG_BF16: Shader =
    backward_shader!("gemm_backward_sg_bf16", "gemm/gemm_backward_bf16.wgsl", sg);
pub const GEMM_BACKWARD_SG_INT8: Shader =
    backward_shader!("gemm_backward_sg_int8", "gemm/gemm_backward_int8.wgsl", sg);
pub const GEMM_BACKWARD_SG_INT4: Shader =
    backward_shader!("gemm_backward_sg_int4", "gemm/gemm_backward_int4.wgsl", sg);

/// The backward modules of this family (for the translation and uniform tests).
pub const BACKWARD_SHADERS: &[&Shader] = &[
    &GEMM_BACKWARD_F32,
    &GEMM_BACKWARD_BF16,
    &GEMM_BACKWARD_INT8,
    &GEMM_BACKWARD_INT4,
    &GEMM_BACKWARD_SG_F32,
    &GEMM_BACKWARD_SG_BF16,
    &GEMM_BACKWARD_SG_INT8,
    &GEMM_BACKWARD_SG_INT4,
];
