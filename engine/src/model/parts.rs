//! The parts the model's blocks are made of, each built from the checkpoint
//! by the names the checkpoint uses (candle's way) and *recording*
//! dispatches instead of running them: a [`Linear`], a [`LayerNorm`], the
//! pre-LN [`EncoderLayer`] (SigLIP and the adapter's context) with its
//! [`GeluMlp`], Gemma's [`GemmaAttention`] and [`GemmaMlp`] (GeGLU), and the
//! [`GemmaLayer`] that joins them (the VLM with RMSNorm, the action expert
//! with adaptive RMSNorm).
//!
//! Weights are [`Tensor`] clones of the engine's uploaded weights (clones
//! share the device buffers); scratch is named per block (`*Scratch`).

use d2vla_kernels::attention::{self, AttentionArgs, RingLayout};
use d2vla_kernels::gemm::{self, Epilogue, OutSlice, RowNorm, SplitOut};
use d2vla_kernels::mha::{self, MhaArgs};
use d2vla_kernels::norm::{self, Condition};
use d2vla_kernels::{Dispatch, Kernels, Offset, Tensor};

use super::Model;
use crate::error::Result;

/// Recorded dispatches, each marked with when a replay runs it: always,
/// only where a consumer reads the attention statistics `ā` again (the
/// statistics themselves, and work whose only reader is them), or only where
/// none does (an attention that, with the statistics, is replaced by one
/// that also stores its scores for them).
#[derive(Default)]
pub struct Recorded {
    dispatches: Vec<Dispatch>,
    when: Vec<When>,
}

/// When a replay runs a recorded dispatch (see [`Recorded`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum When {
    Always,
    WithStats,
    WithoutStats,
}

impl When {
    /// `WithStats` if `stats_only`, else `Always`.
    pub fn stats_only(stats_only: bool) -> Self {
        if stats_only {
            When::WithStats
        } else {
            When::Always
        }
    }

    fn runs(self, with_stats: bool) -> bool {
        match self {
            When::Always => true,
            When::WithStats => with_stats,
            When::WithoutStats => !with_stats,
        }
    }
}

impl Recorded {
    pub fn push(&mut self, d: Dispatch, stats_only: bool) {
        self.push_when(d, When::stats_only(stats_only));
    }

    pub fn push_when(&mut self, d: Dispatch, when: When) {
        self.dispatches.push(d);
        self.when.push(when);
    }

    pub fn extend(&mut self, ds: Vec<Dispatch>, stats_only: bool) {
        self.when
            .extend(std::iter::repeat_n(When::stats_only(stats_only), ds.len()));
        self.dispatches.extend(ds);
    }

    pub fn append(&mut self, other: Recorded) {
        self.dispatches.extend(other.dispatches);
        self.when.extend(other.when);
    }

    /// The dispatches to replay, in order, `with_stats` or without.
    pub fn list(&self, with_stats: bool) -> impl Iterator<Item = &Dispatch> {
        self.dispatches
            .iter()
            .zip(&self.when)
            .filter(move |(_, w)| w.runs(with_stats))
            .map(|(d, _)| d)
    }

    /// Dispatches per replay.
    pub fn len(&self, with_stats: bool) -> usize {
        self.list(with_stats).count()
    }

    pub fn is_empty(&self) -> bool {
        self.dispatches.is_empty()
    }
}

/// `y = x·Wᵀ (+ b)`, stored through an epilogue.
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    /// `{name}.weight` and `{name}.bias`.
    pub fn load(model: &Model, name: &str) -> Result<Self> {
        Ok(Linear {
            weight: model.w(&format!("{name}.weight"))?.clone(),
            bias: Some(model.w(&format!("{name}.bias"))?.clone()),
        })
    }

    /// `{name}.weight` alone (Gemma's projections have no bias).
    pub fn load_no_bias(model: &Model, name: &str) -> Result<Self> {
        Ok(Linear {
            weight: model.w(&format!("{name}.weight"))?.clone(),
            bias: None,
        })
    }

    pub fn record(
        &self,
        k: &Kernels,
        x: &Tensor,
        epilogue: Epilogue<'_>,
        y: &Tensor,
    ) -> Result<Vec<Dispatch>> {
        Ok(gemm::gemm(
            k,
            x,
            &self.weight,
            self.bias.as_ref(),
            epilogue,
            y,
        )?)
    }

    pub fn record_into(
        &self,
        k: &Kernels,
        x: &Tensor,
        epilogue: Epilogue<'_>,
        y: OutSlice<'_>,
    ) -> Result<Vec<Dispatch>> {
        Ok(gemm::gemm_into(
            k,
            x,
            &self.weight,
            self.bias.as_ref(),
            epilogue,
            y,
        )?)
    }
}

/// LayerNorm with weight and bias.
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LayerNorm {
    pub fn load(model: &Model, name: &str) -> Result<Self> {
        let Linear { weight, bias } = Linear::load(model, name)?;
        Ok(LayerNorm {
            weight,
            bias: bias.expect("Linear::load loads a bias"),
        })
    }

    pub fn record(&self, k: &Kernels, x: &Tensor, eps: f32, y: &Tensor) -> Result<Dispatch> {
        Ok(norm::layer_norm(k, x, &self.weight, &self.bias, eps, y)?)
    }
}

/// `x += fc2(gelu_tanh(fc1(h)))`: the MLP of a pre-LN encoder layer.
pub struct GeluMlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl GeluMlp {
    pub fn load(model: &Model, pre: &str) -> Result<Self> {
        Ok(GeluMlp {
            fc1: Linear::load(model, &format!("{pre}.fc1"))?,
            fc2: Linear::load(model, &format!("{pre}.fc2"))?,
        })
    }

    /// `hidden ← gelu(fc1(h))`, then `fc2(hidden)` into `x` through `residual`.
    pub fn record(
        &self,
        k: &Kernels,
        h: &Tensor,
        hidden: &Tensor,
        residual: Epilogue<'_>,
        x: &Tensor,
    ) -> Result<Vec<Dispatch>> {
        let mut ds = self.fc1.record(k, h, Epilogue::GeluTanh, hidden)?;
        ds.extend(self.fc2.record(k, hidden, residual, x)?);
        Ok(ds)
    }
}

/// The checkpoint's names inside one pre-LN encoder layer (SigLIP's are
/// Hugging Face's, the adapter's are shorter).
pub struct EncoderNames {
    pub ln1: &'static str,
    pub attn: &'static str,
    pub out_proj: &'static str,
    pub ln2: &'static str,
}

pub const SIGLIP_NAMES: EncoderNames = EncoderNames {
    ln1: "layer_norm1",
    attn: "self_attn",
    out_proj: "out_proj",
    ln2: "layer_norm2",
};

pub const ADAPTER_NAMES: EncoderNames = EncoderNames {
    ln1: "ln1",
    attn: "attn",
    out_proj: "o_proj",
    ln2: "ln2",
};

/// How a self-attention's rows split: `segments` independent sequences of
/// `rows` rows each (SigLIP: one per camera), `heads` heads over the width.
#[derive(Clone, Copy)]
pub struct Segments {
    pub segments: usize,
    pub rows: usize,
    pub heads: usize,
}

/// Multi-head attention arguments over row-major `[rows, width]` Q, K, V and
/// output (one `head_dim = width/heads` slice per head), scale `1/√head_dim`.
#[allow(clippy::too_many_arguments)]
pub fn mha_args<'a>(
    q: &'a Tensor,
    k: &'a Tensor,
    v: &'a Tensor,
    key_valid: Option<&'a Tensor>,
    segments: usize,
    nq: usize,
    nk: usize,
    heads: usize,
    width: usize,
    out: &'a Tensor,
) -> MhaArgs<'a> {
    let dh = width / heads;
    MhaArgs {
        q,
        q_offset: 0.into(),
        q_stride: width,
        k,
        k_offset: 0.into(),
        k_stride: width,
        v,
        v_offset: 0.into(),
        v_stride: width,
        key_valid,
        segments,
        nq,
        nk,
        heads,
        head_dim: dh,
        scale: 1.0 / (dh as f32).sqrt(),
        out,
        out_offset: 0.into(),
        out_stride: width,
    }
}

/// Multi-head attention arguments over a joined `[rows, 3·width]` Q|K|V
/// tensor (one joined projection's output), output `[rows, width]`.
pub fn qkv_args<'a>(
    qkv: &'a Tensor,
    key_valid: Option<&'a Tensor>,
    shape: Segments,
    width: usize,
    out: &'a Tensor,
) -> MhaArgs<'a> {
    let mut args = mha_args(
        qkv,
        qkv,
        qkv,
        key_valid,
        shape.segments,
        shape.rows,
        shape.rows,
        shape.heads,
        width,
        out,
    );
    (args.q_stride, args.k_stride, args.v_stride) = (3 * width, 3 * width, 3 * width);
    (args.k_offset, args.v_offset) = (width.into(), (2 * width).into());
    args
}

/// Scratch of a pre-LN encoder layer over `[rows, width]`.
pub struct EncoderScratch {
    pub h: Tensor,
    /// The joined projection's output `[rows, 3·width]`: Q | K | V per row.
    pub qkv: Tensor,
    pub attn: Tensor,
    pub mlp: Tensor,
}

impl EncoderScratch {
    pub fn new(model: &Model, rows: usize, width: usize, mlp: usize) -> Result<Self> {
        Ok(EncoderScratch {
            h: model.f32(&[rows, width])?,
            qkv: model.f32(&[rows, 3 * width])?,
            attn: model.f32(&[rows, width])?,
            mlp: model.f32(&[rows, mlp])?,
        })
    }

    pub fn bytes(&self) -> u64 {
        [&self.h, &self.qkv, &self.attn, &self.mlp]
            .iter()
            .map(|t| t.bytes())
            .sum()
    }
}

/// A pre-LN transformer encoder layer:
/// `x += o(Attn(ln1(x)))`, `x += mlp(ln2(x))`, with `q | k | v` joined
/// (`…attn.qkv`, see [`super::weights::joined_name`]).
pub struct EncoderLayer {
    pub ln1: LayerNorm,
    pub qkv: Linear,
    pub out_proj: Linear,
    pub ln2: LayerNorm,
    pub mlp: GeluMlp,
}

impl EncoderLayer {
    pub fn load(model: &Model, pre: &str, names: &EncoderNames) -> Result<Self> {
        let attn = format!("{pre}.{}", names.attn);
        Ok(EncoderLayer {
            ln1: LayerNorm::load(model, &format!("{pre}.{}", names.ln1))?,
            qkv: Linear::load(model, &format!("{attn}.qkv"))?,
            out_proj: Linear::load(model, &format!("{attn}.{}", names.out_proj))?,
            ln2: LayerNorm::load(model, &format!("{pre}.{}", names.ln2))?,
            mlp: GeluMlp::load(model, &format!("{pre}.mlp"))?,
        })
    }

    /// Records the layer over `x` (`[segments·rows, width]`), keys masked by
    /// `key_valid` where given.
    pub fn record(
        &self,
        model: &Model,
        x: &Tensor,
        shape: Segments,
        key_valid: Option<&Tensor>,
        s: &EncoderScratch,
    ) -> Result<Vec<Dispatch>> {
        let (k, eps) = (&model.kernels, model.eps());
        let width = x.shape()[1];
        let mut ds = vec![self.ln1.record(k, x, eps, &s.h)?];
        ds.extend(self.qkv.record(k, &s.h, Epilogue::None, &s.qkv)?);
        let args = qkv_args(&s.qkv, key_valid, shape, width, &s.attn);
        ds.push(mha::mha(k, &args)?);
        ds.extend(self.out_proj.record(k, &s.attn, Epilogue::Residual, x)?);
        ds.push(self.ln2.record(k, x, eps, &s.h)?);
        ds.extend(self.mlp.record(k, &s.h, &s.mlp, Epilogue::Residual, x)?);
        Ok(ds)
    }
}

/// Gemma's GeGLU MLP: `mlp = gelu(h·Wgᵀ)·(h·Wuᵀ)` by one GEMM over the joined
/// `gate_up` weight, then `down_proj` into the residual stream.
pub struct GemmaMlp {
    pub gate_up: Tensor,
    pub down_proj: Linear,
}

impl GemmaMlp {
    pub fn load(model: &Model, pre: &str) -> Result<Self> {
        Ok(GemmaMlp {
            gate_up: model.w(&format!("{pre}.mlp.gate_up"))?.clone(),
            down_proj: Linear::load_no_bias(model, &format!("{pre}.mlp.down_proj"))?,
        })
    }

    /// `hidden ← geglu(norm(x))`, then `down_proj(hidden)` into `x` through `residual`.
    pub fn record(
        &self,
        k: &Kernels,
        h: NormedInput<'_>,
        hidden: &Tensor,
        residual: Epilogue<'_>,
        x: &Tensor,
    ) -> Result<Vec<Dispatch>> {
        let out = OutSlice {
            tensor: hidden,
            offset: 0.into(),
            stride: hidden.row_words(),
        };
        let mut ds = h.gemm_into(k, &self.gate_up, Epilogue::GeGlu, out)?;
        ds.extend(self.down_proj.record(k, hidden, residual, x)?);
        Ok(ds)
    }
}

/// What the first GEMM of a sub-block after a norm reads: the norm's
/// output, written by a norm kernel before it, or the residual stream with
/// the norm fused into the GEMM ([`RowNorm`]; the norm's output has no
/// other reader, so it costs no dispatch).
#[derive(Clone, Copy)]
pub enum NormedInput<'a> {
    Normed(&'a Tensor),
    Fused { x: &'a Tensor, norm: RowNorm<'a> },
}

impl NormedInput<'_> {
    pub fn gemm_into(
        &self,
        k: &Kernels,
        w: &Tensor,
        epilogue: Epilogue<'_>,
        out: OutSlice<'_>,
    ) -> Result<Vec<Dispatch>> {
        Ok(match *self {
            NormedInput::Normed(h) => gemm::gemm_into(k, h, w, None, epilogue, out)?,
            NormedInput::Fused { x, norm } => gemm::gemm_normed(k, x, norm, w, epilogue, out)?,
        })
    }

    pub fn gemm_split(&self, k: &Kernels, w: &Tensor, out: SplitOut<'_>) -> Result<Vec<Dispatch>> {
        Ok(match *self {
            NormedInput::Normed(h) => gemm::gemm_split(k, h, w, None, out)?,
            NormedInput::Fused { x, norm } => gemm::gemm_split_normed(k, x, norm, w, out)?,
        })
    }
}

/// Where a Gemma attention writes its own keys and values: `K [n, kv]` at
/// `k_offset` and `V` at `v_offset` of `tensor` (the VLM: the ring slot of
/// the call, read from its slot table; the expert: a scratch buffer).
#[derive(Clone, Copy)]
pub struct OwnKv<'a> {
    pub tensor: &'a Tensor,
    pub k_offset: Offset<'a>,
    pub v_offset: Offset<'a>,
}

/// What a Gemma attention attends to besides its own tokens: the read view
/// (u32 `[capacity, 2]` of (slot, token) into `ring`, length `len[0]`).
#[derive(Clone, Copy)]
pub struct ViewKeys<'a> {
    pub ring: &'a Tensor,
    pub layout: RingLayout,
    pub entries: &'a Tensor,
    pub len: &'a Tensor,
    pub capacity: usize,
}

/// Scratch of a Gemma layer over `n` query rows.
pub struct GemmaScratch {
    pub h: Tensor,
    pub q: Tensor,
    pub attn: Tensor,
    pub lse: Tensor,
    pub mlp: Tensor,
    /// RoPE table over `view capacity + n` compact positions.
    pub rope: Tensor,
    /// `own_rank[i]`: rank of own row i among the valid ones (or INVALID).
    pub own_rank: Tensor,
    /// Where the attention stores its scores for the statistics
    /// ([`attention::score_layout`]), if this adapter's version does.
    pub scores: Option<Tensor>,
}

impl GemmaScratch {
    pub fn bytes(&self) -> u64 {
        [
            &self.h,
            &self.q,
            &self.attn,
            &self.lse,
            &self.mlp,
            &self.rope,
            &self.own_rank,
        ]
        .into_iter()
        .chain(&self.scores)
        .map(|t| t.bytes())
        .sum()
    }

    /// The score scratch for `nq` queries of `heads` heads over a view of up
    /// to `view_capacity` entries, where `wanted` and the adapter's
    /// attention stores scores at this size.
    pub fn scores_for(
        model: &Model,
        wanted: bool,
        nq: usize,
        (heads, kv_heads, head_dim): (usize, usize, usize),
        view_capacity: usize,
    ) -> Result<Option<Tensor>> {
        if !wanted {
            return Ok(None);
        }
        attention::score_layout(&model.kernels, nq, heads, kv_heads, head_dim, view_capacity)
            .map(|l| model.f32(&[l.len()]))
            .transpose()
    }
}

/// A Gemma attention's projections, joined along the output dim when the
/// weights are uploaded ([`super::weights`]): `q_proj | k_proj | v_proj` as
/// one GEMM whose columns go to Q and to the own K/V ([`gemm::SplitOut`]);
/// the VLM's last layer keeps `q_proj` apart from `k_proj | v_proj`, since
/// its K/V are always read and its Q only by the statistics.
pub enum QkvWeights {
    Joined(Tensor),
    Apart { q: Tensor, kv: Tensor },
}

/// Gemma's attention: `q, k, v` projections (K/V raw, into [`OwnKv`]),
/// attention over the view and the own tokens with RoPE at compact
/// positions, its statistics `ā` into `a_sum`, and `o_proj`.
pub struct GemmaAttention {
    pub qkv: QkvWeights,
    pub o_proj: Linear,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl GemmaAttention {
    pub fn load(
        model: &Model,
        pre: &str,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
    ) -> Result<Self> {
        let name = |p: &str| format!("{pre}.self_attn.{p}");
        let qkv = match model.w(&name("qkv.weight")) {
            Ok(w) => QkvWeights::Joined(w.clone()),
            Err(_) => QkvWeights::Apart {
                q: model.w(&name("q_proj.weight"))?.clone(),
                kv: model.w(&name("kv.weight"))?.clone(),
            },
        };
        Ok(GemmaAttention {
            qkv,
            o_proj: Linear::load_no_bias(model, &name("o_proj"))?,
            heads,
            kv_heads,
            head_dim,
        })
    }

    /// Projections of `h` (the input norm's output, or the residual stream
    /// with the norm fused in), attention and its statistics (`a_sum` from
    /// element `a_offset`), leaving the attention output in `s.attn`. Without
    /// `output` (the VLM's last layer) the K/V are what later reads use:
    /// the Q projection and the attention are marked as needed by the
    /// statistics only.
    #[allow(clippy::too_many_arguments)]
    pub fn record_attend<'a>(
        &self,
        k: &Kernels,
        h: NormedInput<'_>,
        s: &'a GemmaScratch,
        own: OwnKv<'a>,
        view: ViewKeys<'_>,
        state_first: bool,
        (a_sum, a_offset): (&Tensor, usize),
        output: bool,
    ) -> Result<Recorded> {
        let kv = self.kv_heads * self.head_dim;
        let q_cols = self.heads * self.head_dim;
        let q_out = OutSlice {
            tensor: &s.q,
            offset: 0.into(),
            stride: q_cols,
        };
        let split = |q: Option<OutSlice<'a>>| SplitOut {
            q_cols: if q.is_some() { q_cols } else { 0 },
            q,
            kv_tensor: own.tensor,
            kv,
            k_offset: own.k_offset,
            v_offset: own.v_offset,
        };
        let mut ds = Recorded::default();
        match &self.qkv {
            QkvWeights::Joined(w) => ds.extend(h.gemm_split(k, w, split(Some(q_out)))?, false),
            QkvWeights::Apart { q, kv: w } => {
                ds.extend(h.gemm_split(k, w, split(None))?, false);
                ds.extend(h.gemm_into(k, q, Epilogue::None, q_out)?, !output);
            }
        }
        let args = AttentionArgs {
            q: &s.q,
            ring: view.ring,
            ring_layout: view.layout,
            own: own.tensor,
            own_k_offset: own.k_offset,
            own_v_offset: own.v_offset,
            view: view.entries,
            view_len: view.len,
            view_capacity: view.capacity,
            own_rank: &s.own_rank,
            rope: &s.rope,
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
            state_first,
            out: &s.attn,
            lse: &s.lse,
            scores: None,
        };
        match &s.scores {
            // With the statistics, an attention that stores its scores for
            // them; without, the plain one (the VLM's last layer needs none).
            Some(scores) => {
                let storing = AttentionArgs {
                    scores: Some(scores),
                    ..args
                };
                if output {
                    ds.push_when(attention::attention(k, &args)?, When::WithoutStats);
                }
                ds.push(attention::attention(k, &storing)?, true);
                ds.push(
                    attention::attention_stats(k, &storing, a_sum, a_offset)?,
                    true,
                );
            }
            None => {
                ds.push(attention::attention(k, &args)?, !output);
                ds.push(attention::attention_stats(k, &args, a_sum, a_offset)?, true);
            }
        }
        Ok(ds)
    }
}

/// A Gemma layer's normalization: the VLM's RMSNorm (residual adds), or
/// the expert's adaptive RMSNorm with the `[steps, 3W]` (scale | shift |
/// gate) table computed once from τ (gated residuals). Fused into the GEMM
/// after it, the adaptive norm's shift reaches the output through that
/// GEMM's weight: `through` is `shift·Wᵀ (+ b)` per step, `[steps, N]`.
pub enum GemmaNorm {
    Rms(Tensor),
    Ada {
        table: Tensor,
        width: usize,
        through: Option<Tensor>,
    },
}

impl GemmaNorm {
    /// `y ← norm(x)` at Euler step `step` (ignored by RMSNorm).
    pub fn record(
        &self,
        k: &Kernels,
        x: &Tensor,
        step: usize,
        eps: f32,
        y: &Tensor,
    ) -> Result<Dispatch> {
        Ok(match self {
            GemmaNorm::Rms(w) => norm::rms_norm(k, x, w, eps, y)?,
            GemmaNorm::Ada { table, width, .. } => {
                let cond = Condition {
                    m: table,
                    offset: step * 3 * width,
                    row_stride: 0,
                    rows_per_cond: 1,
                };
                norm::ada_rms_norm(k, x, cond, eps, y)?
            }
        })
    }

    /// The norm of `x` at Euler step `step`, fused into the GEMM after it
    /// (the adaptive norm needs its `through` table for that GEMM).
    pub fn fused<'a>(&'a self, x: &'a Tensor, step: usize, eps: f32) -> Result<NormedInput<'a>> {
        let norm = match self {
            GemmaNorm::Rms(w) => RowNorm {
                gain: w,
                gain_offset: 0,
                eps,
                bias: None,
            },
            GemmaNorm::Ada {
                table,
                width,
                through,
            } => {
                let through = through.as_ref().ok_or_else(|| {
                    crate::error::EngineError::Config(
                        "an adaptive norm fused into a GEMM needs its shift through that GEMM"
                            .into(),
                    )
                })?;
                let n = through.shape().last().copied().unwrap_or(0);
                RowNorm {
                    gain: table,
                    gain_offset: step * 3 * width,
                    eps,
                    bias: Some((through, step * n)),
                }
            }
        };
        Ok(NormedInput::Fused { x, norm })
    }

    /// The norm as the next GEMM reads it: fused into it where the kernels
    /// fuse norms, else a norm kernel into `h` (pushed onto `ds`).
    pub fn input<'a>(
        &'a self,
        k: &Kernels,
        x: &'a Tensor,
        step: usize,
        eps: f32,
        h: &'a Tensor,
        ds: &mut Recorded,
    ) -> Result<NormedInput<'a>> {
        if k.variants().fuse_norms {
            return self.fused(x, step, eps);
        }
        ds.push(self.record(k, x, step, eps, h)?, false);
        Ok(NormedInput::Normed(h))
    }

    /// How the sub-block after this norm joins the residual stream.
    pub fn residual(&self, step: usize) -> Epilogue<'_> {
        match self {
            GemmaNorm::Rms(_) => Epilogue::Residual,
            GemmaNorm::Ada { table, width, .. } => Epilogue::GatedResidual {
                gate: table,
                offset: step * 3 * width + 2 * width,
                row_stride: 0,
            },
        }
    }
}

/// A Gemma decoder layer: `x += attn(norm₁(x))`, `x += mlp(norm₂(x))` (the
/// expert's residuals gated by its adaptive norms).
pub struct GemmaLayer {
    pub input_layernorm: GemmaNorm,
    pub self_attn: GemmaAttention,
    pub post_attention_layernorm: GemmaNorm,
    pub mlp: GemmaMlp,
}

impl GemmaLayer {
    /// Records the layer over `x` at Euler step `step`; with `attend_only`
    /// it stops after the attention and its statistics (the VLM's last
    /// layer: its K/V are read, and its `ā` where scores are kept; its
    /// output is not).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        model: &Model,
        x: &Tensor,
        step: usize,
        s: &GemmaScratch,
        own: OwnKv<'_>,
        view: ViewKeys<'_>,
        state_first: bool,
        a_sum: (&Tensor, usize),
        attend_only: bool,
    ) -> Result<Recorded> {
        let (k, eps) = (&model.kernels, model.eps());
        let mut ds = Recorded::default();
        let h = self.input_layernorm.input(k, x, step, eps, &s.h, &mut ds)?;
        ds.append(self.self_attn.record_attend(
            k,
            h,
            s,
            own,
            view,
            state_first,
            a_sum,
            !attend_only,
        )?);
        if attend_only {
            return Ok(ds);
        }
        let residual = self.input_layernorm.residual(step);
        ds.extend(
            self.self_attn.o_proj.record(k, &s.attn, residual, x)?,
            false,
        );
        let h = self
            .post_attention_layernorm
            .input(k, x, step, eps, &s.h, &mut ds)?;
        let residual = self.post_attention_layernorm.residual(step);
        ds.extend(self.mlp.record(k, h, &s.mlp, residual, x)?, false);
        Ok(ds)
    }
}
