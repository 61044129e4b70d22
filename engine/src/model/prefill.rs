//! VLM prefill of one observation block (SPEC §1, §2, §5 slow step 2): the
//! block's `P` tokens through the Gemma layers, attending to a read view of
//! earlier blocks and to each other, each layer's raw K/V written straight
//! into a ring slot by its projection, and the attention statistics `ā`
//! summed per key.
//!
//! Work whose result nobody reads is not recorded: the last layer needs its
//! K/V and its attention probabilities (for `ā`), not its attention output,
//! MLP or the final norm.

use d2vla_kernels::attention::{self, own_ranks, rope_table, AttentionArgs};
use d2vla_kernels::gemm::{self, Epilogue, OutSlice};
use d2vla_kernels::{elementwise, embed, norm, Tensor};

use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};
use crate::layout::VLM;

/// A recorded prefill into one ring slot.
pub struct Prefill {
    /// The block's input embeddings `[P, W]`: written by the embedding
    /// dispatches (when built with image tokens) or directly.
    pub x: Tensor,
    /// Instruction ids `[S]` (padding slots hold 0; they are invalid).
    pub ids: Tensor,
    /// `own_rank[p]`: rank of slot p among the valid ones, or INVALID.
    pub own_rank: Tensor,
    /// `Σ p` per key, per layer: `[L, view_capacity + P]`, view entries then the block's slots.
    pub a_sum: Tensor,
    pub view_capacity: usize,
    pub slot: usize,
    embed: Pass,
    layers: Pass,
    zeros: Vec<f32>,
    _scratch: Vec<Tensor>,
}

impl Prefill {
    /// Records the prefill of the block into `ring` slot `slot`, attending to
    /// the view (`view` u32 `[capacity, 2]` of (slot, token), `view_len` u32
    /// `[1]`). With `image_tokens` (`[C·T, W]`, a SigLIP output), the run
    /// starts by building `x` from them and the instruction ids.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: &Model,
        ring: &KvRing,
        slot: usize,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        image_tokens: Option<&Tensor>,
    ) -> Result<Self> {
        Self::build(
            model,
            ring,
            slot,
            view,
            view_len,
            view_capacity,
            image_tokens,
            None,
        )
    }

    /// The same prefill into another ring slot, sharing `other`'s buffers
    /// (inputs, scratch, statistics): only one of the two runs at a time, so
    /// an episode keeps one set of prefill buffers for all its slow slots.
    pub fn sharing(
        other: &Prefill,
        model: &Model,
        ring: &KvRing,
        slot: usize,
        view: &Tensor,
        view_len: &Tensor,
        image_tokens: Option<&Tensor>,
    ) -> Result<Self> {
        Self::build(
            model,
            ring,
            slot,
            view,
            view_len,
            other.view_capacity,
            image_tokens,
            Some(other),
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn build(
        model: &Model,
        ring: &KvRing,
        slot: usize,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        image_tokens: Option<&Tensor>,
        share: Option<&Prefill>,
    ) -> Result<Self> {
        let cfg = &model.config;
        let k = &model.kernels;
        let g = &cfg.vlm;
        let (p, w, kv) = (cfg.block_len(), g.width, cfg.kv_width());
        if slot >= ring.slots {
            return Err(EngineError::Input(format!(
                "prefill slot {slot} out of range (ring of {})",
                ring.slots
            )));
        }
        if ring.positions != p || ring.kv != kv || ring.layers.len() != g.depth {
            return Err(EngineError::Input(
                "the ring was built for another model".into(),
            ));
        }
        let keys = view_capacity + p;
        let (x, ids, own_rank, a_sum, [h, q, attn, lse, mlp, rope]) = match share {
            Some(o) => (
                o.x.clone(),
                o.ids.clone(),
                o.own_rank.clone(),
                o.a_sum.clone(),
                std::array::from_fn(|i| o._scratch[i].clone()),
            ),
            None => (
                model.f32(&[p, w])?,
                model.u32(&[cfg.instruction_slots])?,
                model.u32(&[p])?,
                model.f32(&[g.depth, keys])?,
                [
                    model.f32(&[p, w])?,
                    model.f32(&[p, g.heads, g.head_dim])?,
                    model.f32(&[p, g.heads * g.head_dim])?,
                    model.f32(&[p, g.heads])?,
                    model.f32(&[p, g.mlp])?,
                    Tensor::from_f32(
                        model.gpu(),
                        &[keys, g.head_dim],
                        &rope_table(g.rope_theta, g.head_dim, keys),
                    )?,
                ],
            ),
        };

        let mut embed_pass = Pass::default();
        if let Some(tokens) = image_tokens {
            let n_img = cfg.cameras * cfg.tokens_per_camera();
            if tokens.shape() != [n_img, w] {
                return Err(EngineError::Input(format!(
                    "image tokens must be [{n_img}, {w}], got {:?}",
                    tokens.shape()
                )));
            }
            embed_pass.push(elementwise::copy(k, tokens, 0, &x, 0, n_img * w)?);
            let scale = (w as f32).sqrt();
            embed_pass.extend(embed::embed(
                k,
                &ids,
                model.w(super::weights::TOKEN_TABLE)?,
                scale,
                &x,
                n_img,
            )?);
        }

        let mut layers = Pass::default();
        let last = g.depth - 1;
        for l in 0..g.depth {
            let pre = format!("{VLM}.layers.{l}");
            let ring_l = &ring.layers[l];
            layers.push(norm::rms_norm(
                k,
                &x,
                model.w(&format!("{pre}.input_layernorm.weight"))?,
                model.eps(),
                &h,
            )?);
            let qw = model.w(&format!("{pre}.self_attn.q_proj.weight"))?;
            layers.extend(gemm::gemm_into(
                k,
                &h,
                qw,
                None,
                Epilogue::None,
                OutSlice {
                    tensor: &q,
                    offset: 0.into(),
                    stride: g.heads * g.head_dim,
                },
            )?);
            for (proj, offset) in [
                ("k_proj", ring.k_offset(slot)),
                ("v_proj", ring.v_offset(slot)),
            ] {
                let wt = model.w(&format!("{pre}.self_attn.{proj}.weight"))?;
                layers.extend(gemm::gemm_into(
                    k,
                    &h,
                    wt,
                    None,
                    Epilogue::None,
                    OutSlice {
                        tensor: ring_l,
                        offset: offset.into(),
                        stride: kv,
                    },
                )?);
            }
            let args = AttentionArgs {
                q: &q,
                ring: ring_l,
                ring_layout: ring.layout(),
                own: ring_l,
                own_k_offset: ring.k_offset(slot).into(),
                own_v_offset: ring.v_offset(slot).into(),
                view,
                view_len,
                view_capacity,
                own_rank: &own_rank,
                rope: &rope,
                heads: g.heads,
                kv_heads: g.kv_heads,
                head_dim: g.head_dim,
                state_first: false,
                out: &attn,
                lse: &lse,
            };
            layers.push(attention::attention(k, &args)?);
            layers.push(attention::attention_stats(k, &args, &a_sum, l * keys)?);
            if l == last {
                break;
            }
            let ow = model.w(&format!("{pre}.self_attn.o_proj.weight"))?;
            layers.extend(gemm::gemm(k, &attn, ow, None, Epilogue::Residual, &x)?);
            layers.push(norm::rms_norm(
                k,
                &x,
                model.w(&format!("{pre}.post_attention_layernorm.weight"))?,
                model.eps(),
                &h,
            )?);
            layers.extend(super::gemma_mlp(
                model,
                &pre,
                &h,
                &mlp,
                Epilogue::Residual,
                &x,
            )?);
        }
        Ok(Prefill {
            x,
            ids,
            own_rank,
            zeros: vec![0.0; a_sum.len()],
            a_sum,
            view_capacity,
            slot,
            embed: embed_pass,
            layers,
            _scratch: vec![h, q, attn, lse, mlp, rope],
        })
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.x.bytes()
            + self.ids.bytes()
            + self.own_rank.bytes()
            + self.a_sum.bytes()
            + self._scratch.iter().map(|t| t.bytes()).sum::<u64>()
    }
    /// Sets which of the block's slots are valid (SPEC §1) and the prompt.
    pub fn set_block(&self, model: &Model, valid: &[bool], prompt: &[u32]) -> Result<()> {
        let cfg = &model.config;
        if valid.len() != cfg.block_len() {
            return Err(EngineError::Input(format!(
                "validity has {} slots, the block has {}",
                valid.len(),
                cfg.block_len()
            )));
        }
        if prompt.len() > cfg.instruction_slots {
            return Err(EngineError::Input(format!(
                "{} prompt tokens do not fit {} instruction slots",
                prompt.len(),
                cfg.instruction_slots
            )));
        }
        let mut ids = prompt.to_vec();
        ids.resize(cfg.instruction_slots, 0);
        embed::write_ids(model.gpu(), &self.ids, &ids, cfg.vlm.vocab)?;
        self.own_rank.write_u32(model.gpu(), &own_ranks(valid))?;
        Ok(())
    }

    /// Zeroes the statistics (before a pass that contains the prefill).
    pub fn clear_stats(&self, model: &Model) -> Result<()> {
        Ok(self.a_sum.write_f32(model.gpu(), &self.zeros)?)
    }

    /// The recorded dispatches, embedding first, for a larger pass.
    pub fn dispatch_list(&self) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.embed
            .dispatches
            .iter()
            .chain(self.layers.dispatches.iter())
    }

    /// Zeroes the statistics and runs the prefill.
    pub fn run(&self, model: &Model) -> Result<()> {
        self.a_sum.write_f32(model.gpu(), &self.zeros)?;
        let refs: Vec<_> = self
            .embed
            .refs()
            .into_iter()
            .chain(self.layers.refs())
            .collect();
        Ok(d2vla_kernels::run(model.gpu(), &refs)?)
    }

    /// Dispatches per run.
    pub fn dispatches(&self) -> usize {
        self.embed.len() + self.layers.len()
    }
}
