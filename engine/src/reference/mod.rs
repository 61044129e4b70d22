//! The CPU reference model: SigLIP + projector (`E_img`), the Gemma VLM
//! prefill (`Φ`), the action expert's velocity and Euler solve (`v_θ`) and
//! the dynamic feature adapter (SPEC §6), in plain Rust, reading every weight
//! by its checkpoint name from a [`HostWeights`]. It is the yardstick the GPU
//! blocks are tested against: slow, simple, and written to SPEC line by line.
//!
//! Arithmetic. Every matmul, norm, softmax and attention accumulates in f64
//! (through the kernels' CPU references where one exists: [`gemm::reference`],
//! [`norm`], [`attention::reference`], [`patch::conv_reference`],
//! [`time::sinusoid_reference`], [`embed::embed_reference`],
//! [`kv_residual::reference`]); activations are rounded to f32 between
//! operations, where the GPU stores them, and each operation rounds once (a
//! Linear layer's bias, activation and residual are applied in f64 before
//! the rounding, as the GPU's fused GEMM epilogues do). `ā` is returned in
//! f64.
//!
//! Choices SPEC leaves open, and what this model does:
//! - LayerNorms (SigLIP, adapter) use eps [`LAYER_NORM_EPS`] = 1e-6 as SPEC's
//!   tables fix it; RMSNorm and adaptive RMSNorm use the config's `norm_eps`.
//!   Both reach the norms as f32, as the GPU receives them.
//! - Invalid slots of a block (unavailable cameras, instruction padding) are
//!   carried through the VLM like any token, except in attention: they get no
//!   position, are never keys, and as queries output zeros (the GPU attention
//!   kernel writes zeros for invalid queries too), so their residual stream
//!   evolves through the MLPs only. Their stored K/V are the projections of
//!   that stream, not zeros: the GPU stores what this model stores. They are
//!   never read (views hold valid slots only).
//! - An unavailable camera's image tokens enter the block as SigLIP computed
//!   them (every camera is encoded); instruction padding slots are zero rows.
//! - `ā` of a call with no valid query (no valid current token) is 0.
//! - The VLM's last layer computes its K/V and attention probabilities only:
//!   its attention output, MLP and the final norm feed nothing.
//! - Expert: the time condition `c` is computed once per velocity from τ
//!   (f32) and broadcast to all suffix tokens; the suffix is all valid; its
//!   tokens' positions are `len(view) + j`, RoPE with the VLM's `rope_theta`
//!   (the config has no expert θ). In π0.5 mode (`state_token` false) the
//!   `state` argument is ignored and may have any length.
//! - Euler update in f32: `X ← X − (1/N)·v`, with `1/N` rounded to f32.
//! - Adapter: the visual tokens of cameras unavailable in the current call are
//!   masked as keys in the context layers and in the pool; as queries they are
//!   computed like the others (nothing reads them). The editor attention is
//!   single-head over the full width `d_e = d_a`, scale `1/sqrt(d_a)`; `Dl` is
//!   computed at every slot (its residual is zeroed at invalid ones). An
//!   anchor without valid slots gives `R = 0`.
//! - Read views are checked: each entry must name an existing block and one of
//!   its valid slots. Duplicate entries are not rejected (each is a key).

mod adapter;
pub mod backward;
pub mod episode;
mod expert;
mod rtc;
mod siglip;
mod vjp;
mod vlm;

#[cfg(test)]
mod tests;

pub use vjp::ExpertTape;

use d2vla_kernels::gemm::{self, RefEpilogue};
use d2vla_kernels::norm;

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::layout::HostWeights;

#[allow(unused_imports)] // named in the module docs
use d2vla_kernels::{attention, embed, kv_residual, patch, time};

/// The eps of every LayerNorm (SigLIP, adapter): SPEC §1, §6.
pub const LAYER_NORM_EPS: f64 = 1e-6;

/// One stored observation block: per layer, the raw (pre-RoPE) keys and
/// values of all `P` slots, and the slots' validity.
#[derive(Clone, Debug, PartialEq)]
pub struct RefBlock {
    /// `[L][P · kv]`, `kv = nkv·dh`; row `p` is slot `p`.
    pub k: Vec<Vec<f32>>,
    /// `[L][P · kv]`, as `k`.
    pub v: Vec<Vec<f32>>,
    /// `[P]`
    pub valid: Vec<bool>,
}

impl RefBlock {
    /// The block's complete read-view entries `(block, slot)` for its valid
    /// slots, in physical order.
    pub fn complete_view(&self, block: usize) -> Vec<(usize, usize)> {
        self.valid
            .iter()
            .enumerate()
            .filter(|(_, &v)| v)
            .map(|(s, _)| (block, s))
            .collect()
    }
}

/// The expert's condition: a read view over stored blocks. For consumers `s`
/// and `f` the view already contains the current block's entries, appended
/// complete.
#[derive(Clone, Copy, Debug)]
pub struct Condition<'a> {
    pub blocks: &'a [RefBlock],
    /// `(index into blocks, slot)` in view order, valid slots only.
    pub view: &'a [(usize, usize)],
}

/// What a VLM prefill returns.
#[derive(Clone, Debug)]
pub struct PrefillOut {
    /// The current block's raw K/V per layer; validity = the `valid` argument.
    pub block: RefBlock,
    /// `ā` of the view's entries, `[L][view.len()]`.
    pub abar_view: Vec<Vec<f64>>,
    /// `ā` of the block's own slots, `[L][P]`, 0 at invalid slots.
    pub abar_block: Vec<Vec<f64>>,
}

/// One expert velocity.
#[derive(Clone, Debug)]
pub struct VelocityOut {
    /// `[H, D]`
    pub v: Vec<f32>,
    /// `ā` of the condition's view entries, `[L][view.len()]`.
    pub abar: Vec<Vec<f64>>,
}

/// An Euler solve.
#[derive(Clone, Debug)]
pub struct SolveOut {
    /// `X_N`, `[H, D]` (model space).
    pub actions: Vec<f32>,
    /// `ā` of the view entries averaged over the steps, `[L][view.len()]`.
    pub abar: Vec<Vec<f64>>,
}

/// The reference model over a set of host weights (config included).
pub struct RefModel<'a> {
    w: &'a HostWeights,
    cfg: &'a ModelConfig,
}

/// A Linear layer's activation, applied in f64 before the rounding.
#[derive(Clone, Copy, Debug)]
enum Act {
    None,
    Gelu,
    Silu,
}

pub(crate) fn input_err(msg: impl Into<String>) -> EngineError {
    EngineError::Input(msg.into())
}

/// A prompt fits the instruction slots and the vocabulary.
pub(crate) fn check_prompt(cfg: &ModelConfig, prompt: &[u32]) -> Result<()> {
    if prompt.len() > cfg.instruction_slots {
        return Err(input_err(format!(
            "prompt has {} tokens, more than the {} instruction slots",
            prompt.len(),
            cfg.instruction_slots
        )));
    }
    if let Some((i, &id)) = prompt
        .iter()
        .enumerate()
        .find(|(_, &id)| id as usize >= cfg.vlm.vocab)
    {
        return Err(input_err(format!(
            "prompt token {i} is id {id}, outside the vocabulary of {}",
            cfg.vlm.vocab
        )));
    }
    Ok(())
}

fn round(x: Vec<f64>) -> Vec<f32> {
    x.into_iter().map(|v| v as f32).collect()
}

impl<'a> RefModel<'a> {
    pub fn new(w: &'a HostWeights) -> Self {
        RefModel { w, cfg: &w.config }
    }

    pub fn config(&self) -> &ModelConfig {
        self.cfg
    }

    /// A tensor's data by name, checked against the shape the model expects.
    fn tensor(&self, name: &str, shape: &[usize]) -> Result<&'a [f32]> {
        let t = self.w.get(name)?;
        let numel: usize = shape.iter().product();
        if t.shape != shape || t.data.len() != numel {
            return Err(EngineError::Tensor {
                path: "<host weights>".into(),
                tensor: name.into(),
                detail: format!(
                    "expected shape {shape:?}, found {:?} ({} values)",
                    t.shape,
                    t.data.len()
                ),
            });
        }
        Ok(&t.data)
    }

    /// `act(x · Wᵀ + b)` for `x` `[rows, inp]` and the Linear `prefix` `[out, inp]`.
    #[allow(clippy::too_many_arguments)]
    fn linear(
        &self,
        prefix: &str,
        x: &[f32],
        rows: usize,
        inp: usize,
        out: usize,
        bias: bool,
        act: Act,
    ) -> Result<Vec<f32>> {
        let (w, b) = self.linear_weights(prefix, inp, out, bias)?;
        let epilogue = match act {
            Act::None => RefEpilogue::None,
            Act::Gelu => RefEpilogue::GeluTanh,
            Act::Silu => RefEpilogue::Silu,
        };
        let mut y = vec![0.0; rows * out];
        gemm::reference(x, w, b, rows, out, inp, epilogue, &mut y);
        Ok(y)
    }

    /// `y += x · Wᵀ + b`, or `y += gate ⊙ (x · Wᵀ + b)` with one gate row
    /// `gate[..out]` broadcast to every row (the expert's gated residual).
    #[allow(clippy::too_many_arguments)]
    fn linear_residual(
        &self,
        prefix: &str,
        x: &[f32],
        rows: usize,
        inp: usize,
        out: usize,
        bias: bool,
        gate: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<()> {
        let (w, b) = self.linear_weights(prefix, inp, out, bias)?;
        let epilogue = match gate {
            None => RefEpilogue::Residual,
            Some(g) => RefEpilogue::GatedResidual {
                gate: g,
                offset: 0,
                row_stride: 0,
            },
        };
        gemm::reference(x, w, b, rows, out, inp, epilogue, y);
        Ok(())
    }

    fn linear_weights(
        &self,
        prefix: &str,
        inp: usize,
        out: usize,
        bias: bool,
    ) -> Result<(&'a [f32], Option<&'a [f32]>)> {
        let w = self.tensor(&format!("{prefix}.weight"), &[out, inp])?;
        let b = if bias {
            Some(self.tensor(&format!("{prefix}.bias"), &[out])?)
        } else {
            None
        };
        Ok((w, b))
    }

    /// Gemma's GeGLU MLP without the down projection:
    /// `gelu_tanh(gate_proj x) · up_proj x`, `[rows, mlp]`.
    fn geglu(
        &self,
        prefix: &str,
        x: &[f32],
        rows: usize,
        width: usize,
        mlp: usize,
    ) -> Result<Vec<f32>> {
        let gate = self.tensor(&format!("{prefix}.gate_proj.weight"), &[mlp, width])?;
        let up = self.tensor(&format!("{prefix}.up_proj.weight"), &[mlp, width])?;
        let w = gemm::geglu_interleave(gate, up, width);
        let mut y = vec![0.0; rows * mlp];
        gemm::reference(
            x,
            &w,
            None,
            rows,
            2 * mlp,
            width,
            RefEpilogue::GeGlu,
            &mut y,
        );
        Ok(y)
    }

    /// LayerNorm `prefix` (weight and bias) over rows of `width`, eps 1e-6.
    fn layer_norm(&self, prefix: &str, x: &[f32], width: usize) -> Result<Vec<f32>> {
        let w = self.tensor(&format!("{prefix}.weight"), &[width])?;
        let b = self.tensor(&format!("{prefix}.bias"), &[width])?;
        Ok(round(norm::layer_norm_reference(
            x,
            w,
            b,
            width,
            LAYER_NORM_EPS as f32,
        )))
    }

    /// Gemma's RMSNorm `x·rsqrt(mean(x²)+eps)·(1+w)`.
    fn rms_norm(&self, name: &str, x: &[f32], width: usize) -> Result<Vec<f32>> {
        let w = self.tensor(name, &[width])?;
        Ok(round(norm::rms_norm_reference(
            x,
            w,
            width,
            self.cfg.norm_eps as f32,
        )))
    }
}

/// Adaptive RMSNorm of SPEC §1: `m = [scale | shift | gate]` (`3·width`, one
/// condition row for all rows of `x`); returns `rmsnorm(x)·(1+scale)+shift`.
fn ada_rms_norm(x: &[f32], m: &[f32], width: usize, eps: f64) -> Vec<f32> {
    let rows = x.len() / width;
    round(norm::ada_rms_norm_reference(
        x,
        m,
        0,
        0,
        rows.max(1),
        width,
        eps as f32,
    ))
}

/// Multi-head attention without positions (SigLIP, adapter): `q` `[nq, width]`,
/// `k`, `v` `[nk, width]`, heads of `width/heads` contiguous columns, scale
/// `1/sqrt(width/heads)`, keys with `key_valid[j] == false` left out. A query
/// with no visible key outputs zeros.
#[allow(clippy::too_many_arguments)]
fn mha(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    nq: usize,
    nk: usize,
    heads: usize,
    width: usize,
    key_valid: Option<&[bool]>,
) -> Vec<f32> {
    let hd = width / heads;
    let scale = 1.0 / (hd as f64).sqrt();
    let keys: Vec<usize> = (0..nk)
        .filter(|&j| key_valid.is_none_or(|m| m[j]))
        .collect();
    let mut out = vec![0.0f32; nq * width];
    let mut scores = vec![0.0f64; keys.len()];
    for i in 0..nq {
        for h in 0..heads {
            let qr = &q[i * width + h * hd..i * width + (h + 1) * hd];
            for (s, &j) in scores.iter_mut().zip(&keys) {
                let kr = &k[j * width + h * hd..j * width + (h + 1) * hd];
                *s = qr
                    .iter()
                    .zip(kr)
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum::<f64>()
                    * scale;
            }
            let p = softmax(&scores);
            for d in 0..hd {
                let acc: f64 = keys
                    .iter()
                    .zip(&p)
                    .map(|(&j, &pj)| pj * v[j * width + h * hd + d] as f64)
                    .sum();
                out[i * width + h * hd + d] = acc as f32;
            }
        }
    }
    out
}

/// Softmax in f64 with the maximum subtracted; empty in, empty out.
fn softmax(s: &[f64]) -> Vec<f64> {
    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = s.iter().map(|&x| (x - m).exp()).collect();
    let l: f64 = e.iter().sum();
    e.into_iter().map(|x| x / l).collect()
}

/// Checks stored blocks (`L` layers of `[P, kv]` K and V, `P` validity flags)
/// and a read view over them (existing blocks, valid slots).
fn check_view(
    cfg: &ModelConfig,
    what: &str,
    blocks: &[RefBlock],
    view: &[(usize, usize)],
) -> Result<()> {
    for (b, block) in blocks.iter().enumerate() {
        check_block(cfg, &format!("{what} block {b}"), block)?;
    }
    for (i, &(b, s)) in view.iter().enumerate() {
        let block = blocks.get(b).ok_or_else(|| {
            input_err(format!(
                "{what} view entry {i} names block {b}, but there are {}",
                blocks.len()
            ))
        })?;
        match block.valid.get(s) {
            None => {
                return Err(input_err(format!(
                    "{what} view entry {i} names slot {s}, past P = {}",
                    block.valid.len()
                )))
            }
            Some(false) => {
                return Err(input_err(format!(
                    "{what} view entry {i} names slot {s} of block {b}, which is invalid"
                )))
            }
            Some(true) => {}
        }
    }
    Ok(())
}

fn check_block(cfg: &ModelConfig, what: &str, block: &RefBlock) -> Result<()> {
    let (layers, p, kv) = (cfg.vlm.depth, cfg.block_len(), cfg.kv_width());
    if block.valid.len() != p {
        return Err(input_err(format!(
            "{what}: {} validity flags, expected P = {p}",
            block.valid.len()
        )));
    }
    for (name, t) in [("K", &block.k), ("V", &block.v)] {
        if t.len() != layers {
            return Err(input_err(format!(
                "{what}: {name} has {} layers, expected {layers}",
                t.len()
            )));
        }
        if let Some((l, x)) = t.iter().enumerate().find(|(_, x)| x.len() != p * kv) {
            return Err(input_err(format!(
                "{what}: layer {l} {name} has {} values, expected P·kv = {}",
                x.len(),
                p * kv
            )));
        }
    }
    Ok(())
}

/// Per layer ring of stored blocks as [`attention::reference`] reads it:
/// `[blocks, P, nkv, dh]` K and V of layer `l`.
fn ring(blocks: &[RefBlock], l: usize) -> (Vec<f32>, Vec<f32>) {
    let k = blocks.iter().flat_map(|b| b.k[l].iter().copied()).collect();
    let v = blocks.iter().flat_map(|b| b.v[l].iter().copied()).collect();
    (k, v)
}

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(input_err(format!(
            "{what} has {got} values, expected {want}"
        )));
    }
    Ok(())
}
