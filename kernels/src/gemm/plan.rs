//! A GEMM call's arguments, checked once into a [`Plan`]: shapes, dtypes,
//! offsets and the bindings every weight part's dispatch shares. The checks
//! run in one fixed order (the first failing one is the error), each a
//! small helper.

use super::{dims2, u32_of, Epilogue, GemmVariant, Params, RowNorm, SplitOut};
use super::{GEMM, GEMM_SG, GEMM_SG_SPLIT, GEMM_SPLIT};
use crate::dispatch::Binding::{self, Read, ReadWrite, Uniform};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::slot::{check_whole, Offset, SlotRef, SlotTable};
use crate::tensor::{DType, Tensor};
use crate::Kernels;

const OP: &str = "gemm";

/// The bindings of the split GEMM; the plain one stops before y2 (binding
/// 9), so it stays within WebGPU's default 8 storage buffers per stage.
const LAYOUT: [Binding; 10] = [
    Uniform, Read, Read, Read, Read, ReadWrite, Read, Read, Read, ReadWrite,
];

/// One GEMM call as the entry points pass it.
pub(super) struct Call<'a> {
    pub k: &'a Kernels,
    pub x: &'a Tensor,
    pub w: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    pub epilogue: Epilogue<'a>,
    pub y: &'a Tensor,
    /// Y's offset and row stride when Y is a slice of a larger tensor.
    pub slice: Option<(Offset<'a>, usize)>,
    pub split: Option<SplitOut<'a>>,
    pub norm: Option<RowNorm<'a>>,
}

/// What every weight part's dispatch shares, checked.
pub(super) struct Plan<'a> {
    pub m: usize,
    pub geglu: bool,
    pub variant: GemmVariant,
    pub shader: &'static Shader,
    pub layout: &'static [Binding],
    /// The override constants of every part (the lanes come per part).
    pub constants: Vec<(&'static str, f64)>,
    /// The uniform of every part, `n0` and `n_part` set per part.
    pub params: Params,
    /// Bindings 1.. in order; binding 2 (W) is set per part.
    pub buffers: Vec<&'a wgpu::Buffer>,
}

/// The second output of a split or the KV residual: its parameters.
#[derive(Default)]
struct KvParams {
    kv: u32,
    /// Anchor K, anchor V, destination K, destination V offsets.
    offsets: [SlotRef; 4],
}

/// Checks the call; `None` when there is nothing to compute (M or N is 0).
pub(super) fn plan<'a>(c: &Call<'a>) -> Result<Option<Plan<'a>>> {
    let (x, w, y, k) = (c.x, c.w, c.y, c.k);
    let (m, kd, n) = check_operands(x, w, y)?;
    let geglu = matches!(c.epilogue, Epilogue::GeGlu);
    let n_out = output_cols(geglu, n)?;
    // Columns stored through Y's offset and stride (a split sends the rest elsewhere).
    let y_cols = c.split.map_or(n_out, |s| s.q_cols);
    let mut slots = SlotTable::default();
    let mut kv = KvParams::default();
    let mut y2_buf = y.buffer("gemm Y")?;
    if let Some(sp) = &c.split {
        kv = check_split(sp, m, &mut slots)?;
        y2_buf = sp.kv_tensor.buffer("gemm K/V")?;
    }
    let (mut gk, mut gv) = (0.0, 0.0);
    let mut valid_buf = k.dummy.buffer("dummy")?;
    let (mut gain_off, mut eps) = (0, 0.0);
    if let Some(r) = &c.norm {
        check_norm(&c.epilogue, r, kd)?;
        (gain_off, eps) = (u32_of(OP, r.gain_offset)?, r.eps);
        valid_buf = r.gain.buffer("gemm norm gain")?;
    }
    if let Some(residual) = check_output(c, (m, n, n_out, y_cols), &mut slots)? {
        kv = residual;
        if let Epilogue::KvResidual(r) = &c.epilogue {
            (gk, gv) = (r.gate_k, r.gate_v);
            valid_buf = r.valid.buffer("KV residual validity")?;
        }
    }
    let (y_off, y_stride) = c.slice.unwrap_or((Offset::Fixed(0), y.row_words()));
    let y_off = slots.encode(OP, "Y offset", y_off, 1)?;
    let (bias, b_off) = check_bias(c.bias, c.norm.as_ref(), n)?;
    let (gate_buf, g_offset, g_stride) = gate(k, &c.epilogue, m, n)?;
    let x_buf = x.buffer("gemm X")?;
    let y_buf = y.buffer("gemm Y")?;
    let bias_buf = match bias {
        Some(b) => b.buffer("gemm bias")?,
        None => k.dummy.buffer("dummy")?,
    };
    if m == 0 || n == 0 {
        return Ok(None);
    }
    let variant = k.gemm_variant();
    let constants = constants(c, bias.is_some(), &slots);
    let shader = match (variant, c.split.is_some()) {
        (GemmVariant::Subgroup, false) => &GEMM_SG,
        (GemmVariant::Subgroup, true) => &GEMM_SG_SPLIT,
        (_, false) => &GEMM,
        (_, true) => &GEMM_SPLIT,
    };
    let layout = &LAYOUT[..if c.split.is_some() { 10 } else { 9 }];
    check_storage(k, layout)?;
    let slot_buf = slots.buffer(k.dummy.buffer("dummy")?)?;
    let params = Params {
        m: u32_of(OP, m)?,
        n: u32_of(OP, n)?,
        k: u32_of(OP, kd)?,
        x_stride: u32_of(OP, x.row_words())?,
        w_stride4: u32_of(OP, w.row_words() / 4)?,
        n0: 0,
        n_part: 0,
        y_stride: u32_of(OP, y_stride)?,
        g_stride: u32_of(OP, g_stride)?,
        g_offset: u32_of(OP, g_offset)?,
        kv: kv.kv,
        gk,
        gv,
        split_q: u32_of(OP, c.split.map_or(0, |s| s.q_cols))?,
        qs: u32_of(OP, w.dtype().quant_loads(kd))?,
        gl: quant_loads_per_group(w.dtype()),
        y_off,
        ak_off: kv.offsets[0],
        av_off: kv.offsets[1],
        kd_off: kv.offsets[2],
        vd_off: kv.offsets[3],
        b_off: u32_of(OP, b_off)?,
        gain_off,
        eps,
        epilogue: c.epilogue.code()
            | if bias.is_some() {
                super::epilogue_code::BIAS
            } else {
                0
            },
    };
    let buffers = vec![
        x_buf, x_buf, bias_buf, gate_buf, y_buf, x_buf, valid_buf, slot_buf, y2_buf,
    ];
    Ok(Some(Plan {
        m,
        geglu,
        variant,
        shader,
        layout,
        constants,
        params,
        buffers: buffers[..layout.len() - 1].to_vec(),
    }))
}

/// The shader's `W_QUANT` code of a weight dtype.
fn quant_code(dtype: DType) -> u32 {
    use super::quant_code as q;
    match dtype {
        DType::Int8 { .. } => q::INT8,
        DType::Int4 { .. } => q::INT4,
        _ => q::NONE,
    }
}

/// Loads of W a quantized weight's group spans (0 for f32 and bf16).
fn quant_loads_per_group(dtype: DType) -> u32 {
    match super::quant::Scheme::of(dtype) {
        Some((scheme, group)) => group / scheme.load_values(),
        None => 0,
    }
}

/// The override constants every part shares.
fn constants(c: &Call<'_>, bias: bool, slots: &SlotTable<'_>) -> Vec<(&'static str, f64)> {
    use super::epilogue_code as EPI;
    let uniform = c.k.gemm_variant() == GemmVariant::Subgroup;
    vec![
        ("W_BF16", (c.w.dtype() == DType::BF16) as u32 as f64),
        ("W_QUANT", quant_code(c.w.dtype()) as f64),
        // The subgroup versions read the epilogue from the uniform (one
        // pipeline for every epilogue but these two; see gemm.wgsl).
        (
            "EPILOGUE",
            if uniform {
                EPI::UNIFORM
            } else {
                c.epilogue.code()
            } as f64,
        ),
        ("HAS_BIAS", (!uniform && bias) as u32 as f64),
        ("GEGLU", matches!(c.epilogue, Epilogue::GeGlu) as u32 as f64),
        (
            "KV_RESIDUAL",
            matches!(c.epilogue, Epilogue::KvResidual(_)) as u32 as f64,
        ),
        ("X_VEC4", c.x.row_words().is_multiple_of(4) as u32 as f64),
        ("SPLIT", c.split.is_some() as u32 as f64),
        ("NORM", c.norm.is_some() as u32 as f64),
        slots.constant(),
    ]
}

/// Where the output goes: the KV residual's own offsets (its parameters
/// returned), a slice of Y, or all of Y as `[M, N_out]`.
fn check_output<'a>(
    c: &Call<'a>,
    (m, n, n_out, y_cols): (usize, usize, usize, usize),
    slots: &mut SlotTable<'a>,
) -> Result<Option<KvParams>> {
    let y = c.y;
    let mut kv = None;
    if let Epilogue::KvResidual(r) = &c.epilogue {
        kv = Some(check_kv_residual(r, m, n, y, slots)?);
    } else if let Some((offset, stride)) = c.slice {
        check_slice(y, offset, stride, m, y_cols)?;
    } else {
        let (ym, yn) = dims2(OP, "Y", y)?;
        if (ym, yn) != (m, n_out) {
            return Err(Error::shape(
                OP,
                format!("Y must be [{m}, {n_out}], got [{ym}, {yn}]"),
            ));
        }
    }
    if c.slice.is_some() && matches!(c.epilogue, Epilogue::KvResidual(_)) {
        return Err(Error::Invalid {
            op: OP,
            detail: "the KV residual places its output by its own offsets".into(),
        });
    }
    Ok(kv)
}

/// X `[M, K]` and Y f32, W `[N, K]` f32, bf16, int8 or int4 with rows
/// padded to 16 bytes: `(M, K, N)`.
fn check_operands(x: &Tensor, w: &Tensor, y: &Tensor) -> Result<(usize, usize, usize)> {
    let (m, kd) = dims2(OP, "X", x)?;
    let (n, wk) = dims2(OP, "W", w)?;
    if x.dtype() != DType::F32 || y.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 X and Y".into(),
            found: format!("X {}, Y {}", x.dtype(), y.dtype()),
        });
    }
    if w.dtype() == DType::U32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32, bf16, int8 or int4 W".into(),
            found: "u32".into(),
        });
    }
    if let Some((scheme, group)) = super::quant::Scheme::of(w.dtype()) {
        scheme.check_group(group)?;
        if w.row_words() != w.dtype().words(wk) {
            return Err(Error::Invalid {
                op: OP,
                detail: format!(
                    "W rows of {} words, a [{n}, {wk}] {} weight has {} (build it with gemm::quant)",
                    w.row_words(),
                    w.dtype(),
                    w.dtype().words(wk)
                ),
            });
        }
    }
    if wk != kd {
        return Err(Error::shape(
            OP,
            format!("X is [{m}, {kd}] but W is [{n}, {wk}]"),
        ));
    }
    if !w.row_words().is_multiple_of(4) {
        return Err(Error::Invalid {
            op: OP,
            detail: "W rows must be padded to 16 bytes (build it with Tensor::weight)".into(),
        });
    }
    Ok((m, kd, n))
}

/// Output columns: N, or N / 2 under GeGLU (which needs N even).
fn output_cols(geglu: bool, n: usize) -> Result<usize> {
    if !geglu {
        return Ok(n);
    }
    if !n.is_multiple_of(2) {
        return Err(Error::shape(
            OP,
            format!("GeGLU needs an even number of W rows, got {n}"),
        ));
    }
    Ok(n / 2)
}

/// A split's K/V destination: f32, both `[M, kv]` blocks inside it at
/// every slot.
fn check_split<'a>(sp: &SplitOut<'a>, m: usize, slots: &mut SlotTable<'a>) -> Result<KvParams> {
    let t = sp.kv_tensor;
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 K/V destination".into(),
            found: t.dtype().to_string(),
        });
    }
    let block = m * sp.kv;
    sp.k_offset.check_fits(OP, "K block", block, t.len())?;
    sp.v_offset.check_fits(OP, "V block", block, t.len())?;
    check_whole(OP, "the K/V destination", t, &[sp.k_offset, sp.v_offset])?;
    Ok(KvParams {
        kv: u32_of(OP, sp.kv)?,
        offsets: [
            SlotRef::default(),
            SlotRef::default(),
            slots.encode(OP, "K offset", sp.k_offset, 1)?,
            slots.encode(OP, "V offset", sp.v_offset, 1)?,
        ],
    })
}

/// A fused norm: not with the KV residual, a valid eps, an f32 gain of K
/// values at its offset.
fn check_norm(epilogue: &Epilogue<'_>, r: &RowNorm<'_>, kd: usize) -> Result<()> {
    if matches!(epilogue, Epilogue::KvResidual(_)) {
        return Err(Error::Invalid {
            op: OP,
            detail: "a fused norm does not go with the KV residual".into(),
        });
    }
    crate::norm::check_eps(OP, r.eps)?;
    if r.gain.dtype() != DType::F32 || r.gain_offset + kd > r.gain.len() {
        return Err(Error::shape(
            OP,
            format!(
                "the norm's gain needs f32 values [{}, {}), got {} of {}",
                r.gain_offset,
                r.gain_offset + kd,
                r.gain.len(),
                r.gain.dtype()
            ),
        ));
    }
    Ok(())
}

/// The KV residual: N = 2·kv, an f32 anchor and Y holding both `[M, kv]`
/// blocks at every slot, a u32 validity of M values.
fn check_kv_residual<'a>(
    r: &super::KvResidual<'a>,
    m: usize,
    n: usize,
    y: &Tensor,
    slots: &mut SlotTable<'a>,
) -> Result<KvParams> {
    if !n.is_multiple_of(2) {
        return Err(Error::shape(
            OP,
            format!("the KV residual needs N = 2·kv, got N = {n}"),
        ));
    }
    let kv = n / 2;
    let block = m * kv;
    if r.anchor.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 anchor".into(),
            found: r.anchor.dtype().to_string(),
        });
    }
    r.anchor_k_offset
        .check_fits(OP, "anchor K", block, r.anchor.len())?;
    r.anchor_v_offset
        .check_fits(OP, "anchor V", block, r.anchor.len())?;
    r.out_k_offset
        .check_fits(OP, "refined K in Y", block, y.len())?;
    r.out_v_offset
        .check_fits(OP, "refined V in Y", block, y.len())?;
    check_whole(
        OP,
        "the anchor",
        r.anchor,
        &[r.anchor_k_offset, r.anchor_v_offset],
    )?;
    check_whole(OP, "Y", y, &[r.out_k_offset, r.out_v_offset])?;
    if r.valid.dtype() != DType::U32 || r.valid.len() < m {
        return Err(Error::shape(
            OP,
            format!(
                "validity must be u32 with {m} values, got {} {:?}",
                r.valid.dtype(),
                r.valid.shape()
            ),
        ));
    }
    Ok(KvParams {
        kv: u32_of(OP, kv)?,
        offsets: [
            slots.encode(OP, "anchor K offset", r.anchor_k_offset, 1)?,
            slots.encode(OP, "anchor V offset", r.anchor_v_offset, 1)?,
            slots.encode(OP, "refined K offset", r.out_k_offset, 1)?,
            slots.encode(OP, "refined V offset", r.out_v_offset, 1)?,
        ],
    })
}

/// Y as a slice: f32, a stride of at least the row, every row inside it at
/// every slot.
fn check_slice(
    y: &Tensor,
    offset: Offset<'_>,
    stride: usize,
    m: usize,
    y_cols: usize,
) -> Result<()> {
    if y.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 Y".into(),
            found: y.dtype().to_string(),
        });
    }
    if stride < y_cols {
        return Err(Error::shape(
            OP,
            format!("Y row stride {stride} is below the row length {y_cols}"),
        ));
    }
    if m > 0 && y_cols > 0 {
        let extent = (m - 1) * stride + y_cols;
        offset.check_fits(
            OP,
            &format!("Y rows [{m}, {y_cols}] at stride {stride}"),
            extent,
            y.len(),
        )?;
    }
    check_whole(OP, "Y", y, &[offset])
}

/// The bias and its start: W's `[N]` bias, or a fused norm's row of a table
/// (`b_off` its start), never both.
fn check_bias<'a>(
    bias: Option<&'a Tensor>,
    norm: Option<&RowNorm<'a>>,
    n: usize,
) -> Result<(Option<&'a Tensor>, usize)> {
    if let Some(b) = bias {
        if b.dtype() != DType::F32 || b.shape() != [n] {
            return Err(Error::shape(
                OP,
                format!("bias must be f32 [{n}], got {} {:?}", b.dtype(), b.shape()),
            ));
        }
    }
    match norm.and_then(|r| r.bias) {
        Some((table, offset)) => {
            if bias.is_some() {
                return Err(Error::Invalid {
                    op: OP,
                    detail: "a fused norm brings its own bias (fold W's bias into it)".into(),
                });
            }
            if table.dtype() != DType::F32 || offset + n > table.len() {
                return Err(Error::shape(
                    OP,
                    format!(
                        "the norm's bias needs f32 values [{offset}, {}), got {} of {}",
                        offset + n,
                        table.len(),
                        table.dtype()
                    ),
                ));
            }
            Ok((Some(table), offset))
        }
        None => Ok((bias, 0)),
    }
}

/// The epilogue's second input (binding 4) with its offset and row stride:
/// the KV anchor, the gate, the first row, or nothing.
fn gate<'a>(
    k: &'a Kernels,
    epilogue: &Epilogue<'a>,
    m: usize,
    n: usize,
) -> Result<(&'a wgpu::Buffer, usize, usize)> {
    Ok(match *epilogue {
        Epilogue::KvResidual(r) => (r.anchor.buffer("KV residual anchor")?, 0, 0),
        Epilogue::GatedResidual {
            gate,
            offset,
            row_stride,
        } => {
            let last = offset + m.saturating_sub(1) * row_stride + n;
            if gate.dtype() != DType::F32 || last > gate.len() {
                return Err(Error::shape(
                    OP,
                    format!("gate of {} values cannot serve offset {offset}, stride {row_stride} over [{m}, {n}]", gate.len()),
                ));
            }
            (gate.buffer("gemm gate")?, offset, row_stride)
        }
        Epilogue::FirstRowFrom { row, offset } => {
            if row.dtype() != DType::F32 || offset + n > row.len() {
                return Err(Error::shape(
                    OP,
                    format!(
                        "first row of {} {} values cannot serve offset {offset} over {n} columns (needs f32)",
                        row.len(),
                        row.dtype()
                    ),
                ));
            }
            (row.buffer("gemm first row")?, offset, 0)
        }
        _ => (k.dummy.buffer("dummy")?, 0, 0),
    })
}

/// The device allows the storage buffers the layout binds.
fn check_storage(k: &Kernels, layout: &[Binding]) -> Result<()> {
    let needed = layout.len() as u32 - 1;
    let storage = k.gpu().limits().max_storage_buffers_per_shader_stage;
    if storage < needed {
        return Err(Error::Invalid {
            op: OP,
            detail: format!(
                "needs {needed} storage buffers per shader stage, the device allows {storage}"
            ),
        });
    }
    Ok(())
}
