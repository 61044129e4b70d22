//! GEMM `Y = epilogue(X·Wᵀ + bias)` (shaders in `shaders/gemm/`: `gemm.wgsl`
//! the bindings and epilogues, `gemm_sg.wgsl` the subgroup version,
//! `gemm_nosplit.wgsl` / `gemm_split.wgsl` the stores, `kv_residual.wgsl`
//! the KV residual's; `common/slot.wgsl`).
//!
//! X is f32 `[M, K]`; W is `[N, K]`, f32 or bf16 packed two per word, rows
//! padded to 16 bytes ([`Tensor::weight`]), or int8 / int4 with f32 group
//! scales ([`quant`], SPEC §11), which every version dequantizes in its
//! load of W; accumulation is f32.
//!
//! Versions (`gemm=` in `D2VLA_KERNELS`; the rule is [`GemmVariant::for_gpu`],
//! the lane block per weight part [`sg_cols_for`] / [`rb_block_for`]):
//! - `sg` (`gemm_sg4`, `gemm_sg8`): lanes of an 8-lane subgroup share X
//!   rows by broadcast, four or eight W rows a lane; wins on CPU adapters
//!   with 8-lane subgroups (lavapipe), sg8 from 512-row weight parts;
//! - `rb` (`gemm_rb`, `gemm_rb16`): register blocks of 8 × 8 or 16 × 16
//!   outputs a lane, no workgroup memory; wins on CPU adapters without
//!   subgroups (llvmpipe through GL), rb16 for f32 from 512-row parts;
//! - `tiled` (`gemm_tiled`): 64 × 64 output tiles staged in workgroup
//!   memory; hardware GPUs.
//!
//! The call: `plan.rs` checks the arguments once into a plan, `launch`
//! encodes one dispatch per weight part.
//!
//! A weight split into parts (larger than one storage binding) is handled by
//! one dispatch per part, each writing its own columns of Y.
//!
//! An RMSNorm whose output only the GEMM reads can be fused into it on the
//! way in ([`RowNorm`], [`gemm_normed`], [`gemm_split_normed`]): the GEMM
//! sums each row's `Σ X²` from the X values it loads anyway and scales the
//! row's outputs, so the norm costs no dispatch and no pass over memory.

use crate::dispatch::{dispatch, Dispatch};
use crate::error::{Error, Result};
use crate::shader::{common, Shader};
use crate::slot::{Offset, SlotRef};
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GemmVariant {
    Subgroup,
    RegisterBlocked,
    Tiled,
}

impl GemmVariant {
    /// What won where we measured (`ADAPTERS.md`): on CPU adapters, register
    /// blocking without workgroup memory, with subgroup sharing of X where
    /// subgroups are 8 wide; on hardware, workgroup-memory tiles.
    pub fn for_gpu(gpu: &crate::Gpu) -> Self {
        if gpu.is_software() {
            if gpu.subgroup_size() == Some(8) {
                GemmVariant::Subgroup
            } else {
                GemmVariant::RegisterBlocked
            }
        } else {
            GemmVariant::Tiled
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "sg" | "subgroup" => Some(GemmVariant::Subgroup),
            "rb" | "register-blocked" => Some(GemmVariant::RegisterBlocked),
            "tiled" => Some(GemmVariant::Tiled),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            GemmVariant::Subgroup => "sg",
            GemmVariant::RegisterBlocked => "rb",
            GemmVariant::Tiled => "tiled",
        }
    }

    /// Output rows × W rows one workgroup covers, for `m` rows and a weight
    /// part of `n_part` rows, `cols` W rows a lane (the register-blocked
    /// version's lanes own `cols` × `cols` outputs).
    fn tile(self, m: usize, n_part: usize, cols: u32) -> (usize, usize) {
        let t = match self {
            GemmVariant::Subgroup => Tile {
                m: 8 * sg_groups(m),
                n: cols * sg_lanes(n_part, cols),
            },
            GemmVariant::RegisterBlocked => Tile {
                m: cols * RB_LANES.m,
                n: cols * RB_LANES.n,
            },
            GemmVariant::Tiled => TILED,
        };
        (t.m as usize, t.n as usize)
    }

    /// The shader's lane counts for this version (its `override`s), for `m`
    /// rows and a weight part of `n_part` rows.
    fn lanes(self, m: usize, n_part: usize, cols: u32) -> Vec<(&'static str, f64)> {
        match self {
            GemmVariant::Subgroup => vec![
                ("SG_WG", sg_lanes(n_part, cols) as f64),
                ("SG_GROUPS", sg_groups(m) as f64),
            ],
            GemmVariant::RegisterBlocked => vec![
                ("RB_WG_X", RB_LANES.n as f64),
                ("RB_WG_Y", RB_LANES.m as f64),
            ],
            GemmVariant::Tiled => Vec::new(),
        }
    }
}

/// The versions `gemm=` takes in `D2VLA_KERNELS`, each with the lane block
/// it forces for every weight part (`None`: the per-part rule,
/// [`sg_cols_for`] / [`rb_block_for`]):
/// - `sg`: subgroup GEMM, 8-lane subgroups share X (CPU adapters with 8-lane
///   subgroups, lavapipe); `sg8`: eight W rows a lane for every part (each X
///   value a lane receives feeds eight dot products), `sg4`: four. (Two, the
///   first version, lost to four and is gone.)
/// - `rb`: register-blocked, no workgroup memory (CPU adapters without
///   subgroups, llvmpipe through GL); `rb16`: 16 × 16 outputs a lane for
///   every part (16 X and 16 W loads a step for four times the FMAs of
///   `rb8`'s 16), `rb8`: 8 × 8.
/// - `tiled`: workgroup-memory tiles (hardware GPUs).
pub(crate) const VERSIONS: &[(&str, GemmVariant, Option<u32>)] = &[
    ("sg", GemmVariant::Subgroup, None),
    ("sg8", GemmVariant::Subgroup, Some(8)),
    ("sg4", GemmVariant::Subgroup, Some(4)),
    ("rb", GemmVariant::RegisterBlocked, None),
    ("rb16", GemmVariant::RegisterBlocked, Some(16)),
    ("rb8", GemmVariant::RegisterBlocked, Some(8)),
    ("tiled", GemmVariant::Tiled, None),
];

/// The GEMM version and lane block `name` (one of [`VERSIONS`]) stands for.
pub(crate) fn version(name: &str) -> Result<(GemmVariant, Option<u32>)> {
    VERSIONS
        .iter()
        .find(|v| v.0 == name)
        .map(|&(_, variant, block)| (variant, block))
        .ok_or_else(|| {
            Error::version(
                "gemm",
                format!("unknown version '{name}' (sg, sg8, sg4, rb, rb16, rb8 or tiled)"),
            )
        })
}

/// Weight-part rows from which the GEMM runs its wide lane blocks by
/// default: eight W rows a lane in the subgroup version, 16 × 16 outputs a
/// lane in the register-blocked one (f32 weights). On llvmpipe every operand
/// load is a loop over the lanes, so loads per FMA set the speed: eight W
/// rows a lane make 12 loads a step for twice the FMAs of four rows' 8 (at
/// 256×1152×4304, f32, GEMM ÷ `matrixmultiply` over 7 runs: median 0.25 →
/// 0.33). A narrower part keeps the small block: a wide tile would pad more
/// rows or leave a core without a workgroup.
pub(crate) const WIDE_MIN_ROWS: usize = 512;

/// W rows a lane of the subgroup version for a weight part of `n_part`
/// rows: the forced count, else 8 from [`WIDE_MIN_ROWS`] rows and 4 below.
pub(crate) fn sg_cols_for(forced: Option<u32>, n_part: usize) -> u32 {
    forced.unwrap_or(if n_part >= WIDE_MIN_ROWS { 8 } else { 4 })
}

/// The register-blocked version's block for a weight part of `n_part` rows:
/// the forced one, else 16 for f32 weights from [`WIDE_MIN_ROWS`] rows, 8
/// otherwise. On llvmpipe through GL at 256×1152×4304, f32: 8.2–8.4 → 13.2
/// GFLOP/s; bf16: 15.6–21.1 → 14.6–15.2, no gain (the same runs), so bf16
/// keeps 8.
pub(crate) fn rb_block_for(forced: Option<u32>, n_part: usize, bf16: bool) -> u32 {
    forced.unwrap_or(if n_part >= WIDE_MIN_ROWS && !bf16 {
        16
    } else {
        8
    })
}

/// Whether RMSNorms are fused into the GEMM after them, from
/// `norm_fusion=` in `D2VLA_KERNELS`: `gemm` (one dispatch fewer a norm) or `apart` (a norm
/// kernel of their own, the first version). By default they are fused
/// except under the register-blocked GEMM (llvmpipe through GL), where the
/// fused norm slowed the GEMM by about a third (10.4 → 6.6 GFLOP/s at
/// 256×1152×4304, bf16) and openpi's tiny config's calls by 4–37%; on
/// lavapipe the calls take the same time either way.
pub(crate) fn fuse_norms(name: Option<&str>, gemm: GemmVariant) -> Result<bool> {
    match name {
        None => Ok(gemm != GemmVariant::RegisterBlocked),
        Some("gemm") => Ok(true),
        Some("apart") => Ok(false),
        Some(other) => Err(Error::version(
            "norm_fusion",
            format!("unknown version '{other}' (gemm or apart)"),
        )),
    }
}

/// Groups of 8 rows per tile of the subgroup version: as many as `m` rows
/// fill, up to 4 (`SG_ROWS`).
pub(crate) fn sg_groups(m: usize) -> u32 {
    m.div_ceil(8).clamp(1, (SG_ROWS / 8) as usize) as u32
}

/// Invocations per workgroup of the subgroup version for a weight part of
/// `n_part` rows (`cols` each): of 64, 32, 16 and 8 lanes, the most that pad
/// the part's rows least. A narrow projection (openpi's tiny config has
/// widths 32 and 64) would otherwise leave most of a 128-row tile idle.
pub(crate) fn sg_lanes(n_part: usize, cols: u32) -> u32 {
    let cols = cols as usize;
    let padded = |lanes: u32| n_part.div_ceil(cols * lanes as usize) * cols * lanes as usize;
    [64, 32, 16, 8]
        .into_iter()
        .min_by_key(|&l| padded(l))
        .unwrap_or(SG_LANES)
}

/// Rows (M) × columns (N) of something: a workgroup's output tile, or its lanes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Tile {
    pub m: u32,
    pub n: u32,
}

/// Subgroup version: rows per workgroup (four groups of eight, one X row
/// per lane of an 8-lane subgroup) and invocations per workgroup, each
/// owning four or eight W rows ([`sg_cols_for`]).
pub(crate) const SG_ROWS: u32 = 32;
const SG_LANES: u32 = 64;
/// Register-blocked version: lanes along M and N, each owning 8 × 8 outputs
/// (16 × 16 in `gemm_rb16`).
const RB_LANES: Tile = Tile { m: 8, n: 8 };
/// Tiled version: the output tile staged in workgroup memory (16 × 16
/// invocations of 4 × 4 outputs) and its K slice.
pub(crate) const TILED: Tile = Tile { m: 64, n: 64 };
pub(crate) const TILED_K: u32 = 16;

/// The shader's epilogue codes (generated into it as `EPI_*` constants): the
/// override `EPILOGUE`, or `UNIFORM` and the code in the uniform `epilogue`,
/// `| BIAS` with a bias (the subgroup versions).
pub(crate) mod epilogue_code {
    pub const NONE: u32 = 0;
    pub const GELU_TANH: u32 = 1;
    pub const SILU: u32 = 2;
    pub const RESIDUAL: u32 = 3;
    pub const GATED_RESIDUAL: u32 = 4;
    pub const GEGLU: u32 = 5;
    pub const KV_RESIDUAL: u32 = 6;
    pub const FIRST_ROW: u32 = 7;
    /// The bits of the code; the bit above them says a bias is added.
    pub const CODE: u32 = 0xff;
    pub const BIAS: u32 = 0x100;
    /// The override's value that says: read the code from the uniform.
    pub const UNIFORM: u32 = 0xff;
}

/// What happens to `a = X·Wᵀ + bias` before it is stored.
#[derive(Clone, Copy, Debug)]
pub enum Epilogue<'a> {
    /// `y = a`
    None,
    /// `y = gelu_tanh(a)`
    GeluTanh,
    /// `y = silu(a)`
    Silu,
    /// `y += a` (Y holds the residual stream)
    Residual,
    /// `y += g·a`, with `g[m][n] = gate[offset + m·row_stride + n]`
    /// (`row_stride` 0 broadcasts one gate row over all M).
    GatedResidual {
        gate: &'a Tensor,
        offset: usize,
        row_stride: usize,
    },
    /// `y[m][j] = gelu_tanh(a[m][2j])·a[m][2j+1]`: W is [`geglu_interleave`]d
    /// gate and up projections, Y is `[M, N/2]`.
    GeGlu,
    /// The adapter's gated KV residual (SPEC §6 step 4), see
    /// [`crate::kv_residual`]: `a = [ΔK | ΔV]` (N = 2·kv) refines the anchor
    /// block into Y.
    KvResidual(KvResidual<'a>),
    /// `y = a`, except that Y's row 0 is `row[offset..offset + N]`, copied
    /// (X's row 0 is not used): the expert writes its state token over the
    /// suffix's first row in the `action_in_proj` GEMM.
    FirstRowFrom { row: &'a Tensor, offset: usize },
}

/// Where the gated KV residual reads its anchor and writes the refined block,
/// in elements; K and V blocks are `[M, kv]` (M = P slots). Each offset may
/// be a ring slot read per call ([`Offset::Slot`]): the anchor's slot and
/// the refined block's slot.
#[derive(Clone, Copy, Debug)]
pub struct KvResidual<'a> {
    pub anchor: &'a Tensor,
    pub anchor_k_offset: Offset<'a>,
    pub anchor_v_offset: Offset<'a>,
    /// Slot validity `[M]` u32: the residual is zero where 0.
    pub valid: &'a Tensor,
    /// Raw gates: `tanh` is applied in the kernel.
    pub gate_k: f32,
    pub gate_v: f32,
    pub out_k_offset: Offset<'a>,
    pub out_v_offset: Offset<'a>,
}

impl Epilogue<'_> {
    fn code(&self) -> u32 {
        use epilogue_code as c;
        match self {
            Epilogue::None => c::NONE,
            Epilogue::GeluTanh => c::GELU_TANH,
            Epilogue::Silu => c::SILU,
            Epilogue::Residual => c::RESIDUAL,
            Epilogue::GatedResidual { .. } => c::GATED_RESIDUAL,
            Epilogue::GeGlu => c::GEGLU,
            Epilogue::KvResidual(_) => c::KV_RESIDUAL,
            Epilogue::FirstRowFrom { .. } => c::FIRST_ROW,
        }
    }
}

uniform! {
    pub(crate) struct Params {
        m: u32,
        n: u32,
        k: u32,
        x_stride: u32,
        w_stride4: u32,
        n0: u32,
        n_part: u32,
        y_stride: u32,
        g_stride: u32,
        g_offset: u32,
        kv: u32,
        gk: f32,
        gv: f32,
        split_q: u32,
        qs: u32,
        gl: u32,
        y_off: SlotRef,
        ak_off: SlotRef,
        av_off: SlotRef,
        kd_off: SlotRef,
        vd_off: SlotRef,
        b_off: u32,
        gain_off: u32,
        eps: f32,
        /// The epilogue's code, `| EPI_BIAS` when a bias is added.
        epilogue: u32,
    }
}

fn dims2(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize)> {
    match t.shape() {
        [a, b] => Ok((*a, *b)),
        s => Err(Error::shape(op, format!("{what} must be 2-D, got {s:?}"))),
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// Where a GEMM writes its `[M, N]` result: row `m` at element
/// `offset + m·stride` of `tensor` — a whole `[M, N]` tensor, or a slice of a
/// larger one (rows of a ring slot, the tail rows of a token sequence, the
/// K half of a fused K/V buffer). The offset may be a ring slot read per
/// call ([`Offset::Slot`]).
#[derive(Clone, Copy, Debug)]
pub struct OutSlice<'a> {
    pub tensor: &'a Tensor,
    pub offset: Offset<'a>,
    pub stride: usize,
}

/// Where a joined `Q | K | V` projection (W rows `[q_cols + 2·kv, K]`, one
/// GEMM) sends its columns: `[0, q_cols)` to `q` as an [`OutSlice`] (none
/// when `q_cols` is 0), `[q_cols, q_cols + kv)` to the `[M, kv]` block of
/// `kv_tensor` at `k_offset` and the last `kv` to the one at `v_offset` —
/// the VLM's K/V straight into a ring slot ([`Offset::Slot`]), the
/// expert's into its own K/V scratch. The values are the plain GEMM's,
/// bit for bit: only where each column is stored differs.
#[derive(Clone, Copy, Debug)]
pub struct SplitOut<'a> {
    pub q: Option<OutSlice<'a>>,
    pub q_cols: usize,
    pub kv_tensor: &'a Tensor,
    pub kv: usize,
    pub k_offset: Offset<'a>,
    pub v_offset: Offset<'a>,
}

/// An RMSNorm of X's rows, fused into the GEMM that reads them (Gemma's
/// RMSNorm, the expert's adaptive RMSNorm; the norm's output has no other
/// reader):
///
/// `a[m][n] = r_m · Σ_k X[m][k]·(1 + gain[gain_offset + k])·W[n][k] + bias[bias_offset + n]`,
/// `r_m = 1 / sqrt(Σ_k X[m][k]² / K + eps)`.
///
/// The result is the unfused norm then GEMM up to f32 rounding: the GEMM
/// scales the sums by `r_m` instead of X by it.
#[derive(Clone, Copy, Debug)]
pub struct RowNorm<'a> {
    /// f32; `1 + gain` multiplies column `k` (Gemma's `(1 + w)`, the
    /// adaptive norm's `(1 + scale)`).
    pub gain: &'a Tensor,
    pub gain_offset: usize,
    pub eps: f32,
    /// f32, `[bias_offset, bias_offset + N)`: the output's bias. The
    /// adaptive norm's shift reaches the output through W, so the caller
    /// passes `shift·Wᵀ` (plus W's own bias), one row per Euler step.
    pub bias: Option<(&'a Tensor, usize)>,
}

/// [`gemm_into`] with the RMSNorm `norm` of X's rows fused in (see
/// [`RowNorm`]; its bias replaces the plain GEMM's).
pub fn gemm_normed(
    k: &Kernels,
    x: &Tensor,
    norm: RowNorm<'_>,
    w: &Tensor,
    epilogue: Epilogue<'_>,
    out: OutSlice<'_>,
) -> Result<Vec<Dispatch>> {
    gemm_impl(
        k,
        x,
        w,
        None,
        epilogue,
        out.tensor,
        Some((out.offset, out.stride)),
        None,
        Some(norm),
    )
}

/// [`gemm_split`] with the RMSNorm `norm` of X's rows fused in (see [`RowNorm`]).
pub fn gemm_split_normed(
    k: &Kernels,
    x: &Tensor,
    norm: RowNorm<'_>,
    w: &Tensor,
    out: SplitOut<'_>,
) -> Result<Vec<Dispatch>> {
    split_impl(k, x, w, None, out, Some(norm))
}

/// [`gemm`] of a joined projection whose columns go to different places
/// (see [`SplitOut`]); no activation (the epilogue is [`Epilogue::None`]).
pub fn gemm_split(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    out: SplitOut<'_>,
) -> Result<Vec<Dispatch>> {
    split_impl(k, x, w, bias, out, None)
}

fn split_impl(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    out: SplitOut<'_>,
    norm: Option<RowNorm<'_>>,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm";
    let n = dims2(OP, "W", w)?.0;
    if out.kv == 0 || out.q_cols + 2 * out.kv != n {
        return Err(Error::shape(
            OP,
            format!(
                "a split output of {} Q columns and 2 × {} K/V columns needs {} W rows, W has {n}",
                out.q_cols,
                out.kv,
                out.q_cols + 2 * out.kv
            ),
        ));
    }
    if out.q.is_some() != (out.q_cols > 0) {
        return Err(Error::Invalid {
            op: OP,
            detail: "a split output has a Q destination exactly when it has Q columns".into(),
        });
    }
    let q = out.q.unwrap_or(OutSlice {
        tensor: out.kv_tensor,
        offset: 0.into(),
        stride: 0,
    });
    gemm_impl(
        k,
        x,
        w,
        bias,
        Epilogue::None,
        q.tensor,
        Some((q.offset, q.stride)),
        Some(out),
        norm,
    )
}

/// Builds the dispatches of one GEMM (one per part of W), writing all of `y`
/// (`[M, N]`, or `[M, N/2]` for GeGLU).
pub fn gemm(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epilogue: Epilogue<'_>,
    y: &Tensor,
) -> Result<Vec<Dispatch>> {
    gemm_impl(k, x, w, bias, epilogue, y, None, None, None)
}

/// [`gemm`] writing into a slice of a larger tensor (see [`OutSlice`]);
/// every epilogue but the KV residual (which has its own offsets).
pub fn gemm_into(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epilogue: Epilogue<'_>,
    out: OutSlice<'_>,
) -> Result<Vec<Dispatch>> {
    gemm_impl(
        k,
        x,
        w,
        bias,
        epilogue,
        out.tensor,
        Some((out.offset, out.stride)),
        None,
        None,
    )
}

#[allow(clippy::too_many_arguments)]
fn gemm_impl(
    k: &Kernels,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epilogue: Epilogue<'_>,
    y: &Tensor,
    slice: Option<(Offset<'_>, usize)>,
    split: Option<SplitOut<'_>>,
    norm: Option<RowNorm<'_>>,
) -> Result<Vec<Dispatch>> {
    let call = plan::Call {
        k,
        x,
        w,
        bias,
        epilogue,
        y,
        slice,
        split,
        norm,
    };
    match plan::plan(&call)? {
        Some(plan) => launch(k, w, plan),
        None => Ok(Vec::new()),
    }
}

/// Encodes one dispatch per weight part: the version's entry for the
/// part's width (its lane block), its lanes and grid.
fn launch(k: &Kernels, w: &Tensor, plan: plan::Plan<'_>) -> Result<Vec<Dispatch>> {
    const OP: &str = "gemm";
    let (m, variant) = (plan.m, plan.variant);
    let mut out = Vec::with_capacity(w.parts().len());
    for part in w.parts() {
        let n_part = part.rows.len();
        // Quantized weights take the narrow register block, as bf16 does.
        let (cols, entry) = entry(k, variant, n_part, w.dtype() != DType::F32);
        let mut constants = plan.constants.clone();
        constants.extend(variant.lanes(m, n_part, cols));
        let pipeline = k.pipeline_with_layout(plan.shader, entry, &constants, plan.layout)?;
        let (tile_m, tile_n) = variant.tile(m, n_part, cols);
        if plan.geglu && part.rows.start % 2 != 0 {
            return Err(Error::Invalid {
                op: OP,
                detail: "GeGLU weight part starts on an odd row".into(),
            });
        }
        let params = Params {
            n0: u32_of(OP, part.rows.start)?,
            n_part: u32_of(OP, part.rows.len())?,
            ..plan.params
        };
        let groups = [
            u32_of(OP, n_part.div_ceil(tile_n))?,
            u32_of(OP, m.div_ceil(tile_m))?,
            1,
        ];
        let mut buffers = plan.buffers.clone();
        buffers[1] = &part.buffer;
        out.push(dispatch(
            k.gpu(),
            "gemm",
            pipeline,
            Some(&params),
            &buffers,
            groups,
        )?);
    }
    Ok(out)
}

/// The lane block and entry point of `variant` for a weight part of
/// `n_part` rows: what the choice forces, else the per-part rule.
fn entry(k: &Kernels, variant: GemmVariant, n_part: usize, bf16: bool) -> (u32, &'static str) {
    match variant {
        GemmVariant::Subgroup => match sg_cols_for(k.variants().gemm_cols, n_part) {
            8 => (8, "gemm_sg8"),
            c => (c, "gemm_sg4"),
        },
        GemmVariant::RegisterBlocked => match rb_block_for(k.variants().gemm_block, n_part, bf16) {
            16 => (16, "gemm_rb16"),
            b => (b, "gemm_rb"),
        },
        GemmVariant::Tiled => (0, "gemm_tiled"),
    }
}

/// FLOPs of one GEMM (multiply and add counted apart).
pub fn flops(m: usize, n: usize, k: usize) -> f64 {
    2.0 * m as f64 * n as f64 * k as f64
}

/// Interleaves the rows of GeGLU's gate and up projections (`[F, K]` each)
/// into one `[2F, K]` weight: row `2j` is gate row `j`, row `2j+1` up row `j`.
pub fn geglu_interleave(gate: &[f32], up: &[f32], k: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(gate.len() * 2);
    for (g, u) in gate.chunks(k).zip(up.chunks(k)) {
        out.extend_from_slice(g);
        out.extend_from_slice(u);
    }
    out
}

// ------------------------------------------------------------- CPU reference

pub mod backward;
mod plan;
pub mod quant;
#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/gemm/`), and the host constants
// generated into them.

const GEMM_CONSTS: &[(&str, u32)] = &[
    ("EPI_NONE", epilogue_code::NONE),
    ("EPI_GELU_TANH", epilogue_code::GELU_TANH),
    ("EPI_SILU", epilogue_code::SILU),
    ("EPI_RESIDUAL", epilogue_code::RESIDUAL),
    ("EPI_GATED_RESIDUAL", epilogue_code::GATED_RESIDUAL),
    ("EPI_GEGLU", epilogue_code::GEGLU),
    ("EPI_KV_RESIDUAL", epilogue_code::KV_RESIDUAL),
    ("EPI_FIRST_ROW", epilogue_code::FIRST_ROW),
    ("EPI_CODE", epilogue_code::CODE),
    ("EPI_BIAS", epilogue_code::BIAS),
    ("EPI_UNIFORM", epilogue_code::UNIFORM),
    ("TM", TILED.m),
    ("TN", TILED.n),
    ("TK", TILED_K),
    ("SG_ROWS", SG_ROWS),
    ("W_Q_INT8", quant_code::INT8),
    ("W_Q_INT4", quant_code::INT4),
];

/// The shader's `W_QUANT` codes (generated into it as `W_Q_*` constants).
pub(crate) mod quant_code {
    pub const NONE: u32 = 0;
    pub const INT8: u32 = 1;
    pub const INT4: u32 = 2;
}

pub const GEMM: Shader = Shader {
    name: "gemm",
    files: &[
        wgsl!("gemm/gemm.wgsl"),
        wgsl!("gemm/gemm_nosplit.wgsl"),
        wgsl!("gemm/kv_residual.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: GEMM_CONSTS,
};

pub const GEMM_SG: Shader = Shader {
    name: "gemm_sg",
    files: &[
        wgsl!("gemm/gemm.wgsl"),
        wgsl!("gemm/gemm_sg.wgsl"),
        wgsl!("gemm/gemm_nosplit.wgsl"),
        wgsl!("gemm/kv_residual.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: GEMM_CONSTS,
};

/// The GEMM with a split output (a joined Q|K|V projection): one storage
/// binding more than the plain modules.
pub const GEMM_SPLIT: Shader = Shader {
    name: "gemm_split",
    files: &[
        wgsl!("gemm/gemm.wgsl"),
        wgsl!("gemm/gemm_split.wgsl"),
        wgsl!("gemm/kv_residual.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: GEMM_CONSTS,
};

pub const GEMM_SG_SPLIT: Shader = Shader {
    name: "gemm_sg_split",
    files: &[
        wgsl!("gemm/gemm.wgsl"),
        wgsl!("gemm/gemm_sg.wgsl"),
        wgsl!("gemm/gemm_split.wgsl"),
        wgsl!("gemm/kv_residual.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: GEMM_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&GEMM, &GEMM_SG, &GEMM_SPLIT, &GEMM_SG_SPLIT];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn norm_placement_defaults_per_gemm_and_names_a_bad_value() {
        assert!(fuse_norms(None, GemmVariant::Subgroup).unwrap());
        assert!(fuse_norms(None, GemmVariant::Tiled).unwrap());
        assert!(!fuse_norms(None, GemmVariant::RegisterBlocked).unwrap());
        assert!(fuse_norms(Some("gemm"), GemmVariant::RegisterBlocked).unwrap());
        assert!(!fuse_norms(Some("apart"), GemmVariant::Subgroup).unwrap());
        let e = fuse_norms(Some("fused"), GemmVariant::Subgroup).unwrap_err();
        assert!(e.to_string().contains("norm_fusion"), "{e}");
        assert!(e.to_string().contains("fused"), "{e}");
    }

    #[test]
    fn w_rows_a_lane_follow_the_part_width_unless_forced() {
        let forced = |name| version(name).unwrap().1;
        assert_eq!(version("sg").unwrap(), (GemmVariant::Subgroup, None));
        assert_eq!(sg_cols_for(None, WIDE_MIN_ROWS - 1), 4);
        assert_eq!(sg_cols_for(None, WIDE_MIN_ROWS), 8);
        assert_eq!(sg_cols_for(forced("sg4"), 4096), 4);
        assert_eq!(sg_cols_for(forced("sg8"), 10), 8);
        for bad in ["sg2", "sg16", "rb4"] {
            let e = version(bad).unwrap_err();
            assert!(e.to_string().contains("D2VLA_KERNELS: gemm"), "{e}");
            assert!(e.to_string().contains(&format!("'{bad}'")), "{e}");
        }
        assert_eq!(version("rb").unwrap(), (GemmVariant::RegisterBlocked, None));
        assert_eq!(rb_block_for(None, WIDE_MIN_ROWS - 1, false), 8);
        assert_eq!(rb_block_for(None, WIDE_MIN_ROWS, false), 16);
        assert_eq!(rb_block_for(None, WIDE_MIN_ROWS, true), 8);
        assert_eq!(rb_block_for(forced("rb8"), 4096, false), 8);
        assert_eq!(rb_block_for(forced("rb16"), 10, true), 16);
    }
}
