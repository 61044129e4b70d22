//! The parts the model's blocks are made of, each built from the checkpoint
//! by the names the checkpoint uses (candle's way) and *recording*
//! dispatches instead of running them: a [`Linear`], a [`LayerNorm`], the
//! pre-LN [`EncoderLayer`] (SigLIP and the adapter's context) with its
//! [`GeluMlp`], and the attention arguments shared with Gemma's parts
//! ([`super::gemma`]: `GemmaAttention`, `GemmaMlp`, `GemmaLayer`).
//!
//! Weights are [`Tensor`] clones of the engine's uploaded weights (clones
//! share the device buffers); scratch is named per block (`*Scratch`).

use d2vla_kernels::gemm::{self, Epilogue, OutSlice};
use d2vla_kernels::mha::{self, MhaArgs};
use d2vla_kernels::norm;
use d2vla_kernels::{Dispatch, Kernels, Tensor};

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
