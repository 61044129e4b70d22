//! Gemma's parts (the VLM and the action expert): the [`GemmaAttention`]
//! over the block's own K/V and a read view, the [`GemmaMlp`] (GeGLU), the
//! norms before them ([`GemmaNorm`]: RMSNorm, or the expert's adaptive
//! RMSNorm) and the [`GemmaLayer`] that joins them; built from the
//! checkpoint by its names, recording dispatches (see [`super::parts`]).

use d2vla_kernels::attention::{self, AttentionArgs, RingLayout};
use d2vla_kernels::gemm::{self, Epilogue, OutSlice, RowNorm, SplitOut};
use d2vla_kernels::norm::{self, Condition};
use d2vla_kernels::{Dispatch, Kernels, Offset, Tensor};

use super::parts::{Linear, Recorded, When};
use super::Model;
use crate::error::Result;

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
