//! VLM prefill of one observation block (SPEC §1, §2, §5 slow step 2): the
//! block's `P` tokens through the Gemma layers, attending to a read view of
//! earlier blocks and to each other, each layer's raw K/V written straight
//! into a ring slot by its projection, and the attention statistics `ā`
//! summed per key.
//!
//! Work whose result nobody reads is not recorded: the last layer needs its
//! K/V and its attention probabilities (for `ā`), not its attention output,
//! MLP or the final norm. Where no consumer reads the `p` scores again
//! ([`Prefill::dispatch_list`] without statistics) the statistics are left
//! out, and with them the last layer's Q projection and attention: its
//! K/V projection is all that layer runs.

use d2vla_kernels::attention::{own_ranks, rope_table};
use d2vla_kernels::{elementwise, embed, Tensor};

use super::gemma::{
    GemmaAttention, GemmaLayer, GemmaMlp, GemmaNorm, GemmaScratch, OwnKv, ViewKeys,
};
use super::parts::Recorded;
use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};
use crate::layout::VLM;

/// A prefill recorded once, into the ring slot its slot table names per call.
pub struct Prefill {
    /// The block's input embeddings `[P, W]`: written by the embedding
    /// dispatches (when built with image tokens) or directly.
    pub x: Tensor,
    /// Row indices `[S]` into `rows`: `0..S`, written once.
    pub ids: Tensor,
    /// The prompt's token-table rows `[S, W]` f32 (padding slots: id 0's),
    /// gathered on the host per block ([`super::weights::TokenTable`]).
    pub rows: Tensor,
    /// `Σ p` per key, per layer: `[L, view_capacity + P]`, view entries then the block's slots.
    pub a_sum: Tensor,
    pub view_capacity: usize,
    /// u32 `[1]`: the ring slot the next run writes, set with the block.
    slot_table: Tensor,
    slots: usize,
    embed: Pass,
    layers: Recorded,
    zeros: Vec<f32>,
    scratch: GemmaScratch,
}

/// The VLM's layers, by checkpoint name.
fn vlm_layers(model: &Model) -> Result<Vec<GemmaLayer>> {
    let g = &model.config.vlm;
    (0..g.depth)
        .map(|l| {
            let pre = format!("{VLM}.layers.{l}");
            let norm = |n: &str| -> Result<GemmaNorm> {
                Ok(GemmaNorm::Rms(
                    model.w(&format!("{pre}.{n}.weight"))?.clone(),
                ))
            };
            Ok(GemmaLayer {
                input_layernorm: norm("input_layernorm")?,
                self_attn: GemmaAttention::load(model, &pre, g.heads, g.kv_heads, g.head_dim)?,
                post_attention_layernorm: norm("post_attention_layernorm")?,
                mlp: GemmaMlp::load(model, &pre)?,
            })
        })
        .collect()
}

impl Prefill {
    /// Records the prefill of a block into a slot of `ring` (chosen per call
    /// by [`Prefill::set_block`]), attending to the view (`view` u32
    /// `[capacity, 2]` of (slot, token), `view_len` u32 `[1]`). With
    /// `image_tokens` (`[C·T, W]`, a SigLIP output), the run starts by
    /// building `x` from them and the instruction ids. With `store_scores`
    /// (a later read uses the statistics), the attention stores its scores
    /// for them where the adapter's version can; otherwise the statistics,
    /// if a trace asks for them, compute the scores again.
    pub fn new(
        model: &Model,
        ring: &KvRing,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        image_tokens: Option<&Tensor>,
        store_scores: bool,
    ) -> Result<Self> {
        let cfg = &model.config;
        let g = &cfg.vlm;
        let (p, w) = (cfg.block_len(), g.width);
        if ring.positions != p || ring.kv != cfg.kv_width() || ring.layers.len() != g.depth {
            return Err(EngineError::Input(
                "the ring was built for another model".into(),
            ));
        }
        let keys = view_capacity + p;
        let x = model.f32(&[p, w])?;
        let s_len = cfg.instruction_slots;
        let ids = model.u32(&[s_len])?;
        ids.write_u32(model.gpu(), &(0..s_len as u32).collect::<Vec<_>>())?;
        let rows = model.f32(&[s_len, w])?;
        let a_sum = model.f32(&[g.depth, keys])?;
        let scratch = GemmaScratch {
            h: model.f32(&[p, w])?,
            q: model.f32(&[p, g.heads, g.head_dim])?,
            attn: model.f32(&[p, g.heads * g.head_dim])?,
            lse: model.f32(&[p, g.heads])?,
            mlp: model.f32(&[p, g.mlp])?,
            rope: Tensor::from_f32(
                model.gpu(),
                &[keys, g.head_dim],
                &rope_table(g.rope_theta, g.head_dim, keys),
            )?,
            own_rank: model.u32(&[p])?,
            scores: GemmaScratch::scores_for(
                model,
                store_scores,
                p,
                (g.heads, g.kv_heads, g.head_dim),
                view_capacity,
            )?,
        };
        let embed = match image_tokens {
            Some(tokens) => Self::record_embed(model, tokens, &ids, &rows, &x)?,
            None => Pass::default(),
        };

        // Each layer's K/V go straight into the call's ring slot, where the
        // attention reads them back as the block's own keys.
        let slot_table = model.u32(&[1])?;
        let mut layers = Recorded::default();
        let last = g.depth - 1;
        for (l, layer) in vlm_layers(model)?.iter().enumerate() {
            let ring_l = &ring.layers[l];
            let own = OwnKv {
                tensor: ring_l,
                k_offset: ring.k_at(&slot_table, 0),
                v_offset: ring.v_at(&slot_table, 0),
            };
            let view = ViewKeys {
                ring: ring_l,
                layout: ring.layout(),
                entries: view,
                len: view_len,
                capacity: view_capacity,
            };
            layers.append(layer.record(
                model,
                &x,
                0,
                &scratch,
                own,
                view,
                false,
                (&a_sum, l * keys),
                l == last,
            )?);
        }
        Ok(Prefill {
            x,
            ids,
            rows,
            zeros: vec![0.0; a_sum.len()],
            a_sum,
            view_capacity,
            slot_table,
            slots: ring.slots,
            embed,
            layers,
            scratch,
        })
    }

    /// The block's embeddings: the image tokens, then the instruction ids'
    /// rows of the token table (gathered into `rows`) scaled by `√W`.
    fn record_embed(
        model: &Model,
        tokens: &Tensor,
        ids: &Tensor,
        rows: &Tensor,
        x: &Tensor,
    ) -> Result<Pass> {
        let (cfg, k) = (&model.config, &model.kernels);
        let w = cfg.vlm.width;
        let n_img = cfg.cameras * cfg.tokens_per_camera();
        if tokens.shape() != [n_img, w] {
            return Err(EngineError::Input(format!(
                "image tokens must be [{n_img}, {w}], got {:?}",
                tokens.shape()
            )));
        }
        let mut pass = Pass::default();
        pass.push(elementwise::copy(k, tokens, 0, x, 0, n_img * w)?);
        let scale = (w as f32).sqrt();
        pass.extend(embed::embed(k, ids, rows, scale, x, n_img)?);
        Ok(pass)
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.x.bytes()
            + self.ids.bytes()
            + self.rows.bytes()
            + self.a_sum.bytes()
            + self.slot_table.bytes()
            + self.scratch.bytes()
    }
    /// Sets the ring slot the block goes into, which of the block's
    /// positions are valid (SPEC §1) and the prompt.
    pub fn set_block(
        &self,
        model: &Model,
        slot: usize,
        valid: &[bool],
        prompt: &[u32],
    ) -> Result<()> {
        let cfg = &model.config;
        if slot >= self.slots {
            return Err(EngineError::Internal(format!(
                "prefill slot {slot} out of range (ring of {})",
                self.slots
            )));
        }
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
        let rows = model.weights.token_table.rows(&ids)?;
        self.rows.write_f32(model.gpu(), &rows)?;
        self.scratch
            .own_rank
            .write_u32(model.gpu(), &own_ranks(valid))?;
        self.slot_table.write_u32(model.gpu(), &[slot as u32])?;
        Ok(())
    }

    /// Zeroes the statistics (before a pass that contains the prefill).
    pub fn clear_stats(&self, model: &Model) -> Result<()> {
        Ok(self.a_sum.write_f32(model.gpu(), &self.zeros)?)
    }

    /// The recorded dispatches, embedding first, for a larger pass; the
    /// statistics `ā` (and what only they need) only `with_stats`.
    pub fn dispatch_list(
        &self,
        with_stats: bool,
    ) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.embed
            .dispatches
            .iter()
            .chain(self.layers.list(with_stats))
    }

    /// Zeroes the statistics and runs the prefill, with them.
    pub fn run(&self, model: &Model) -> Result<()> {
        self.a_sum.write_f32(model.gpu(), &self.zeros)?;
        let refs: Vec<_> = self.dispatch_list(true).collect();
        Ok(d2vla_kernels::run(model.gpu(), &refs)?)
    }

    /// Whether its attention stores the scores for the statistics
    /// ([`d2vla_kernels::attention::score_layout`]) rather than computing
    /// them again.
    pub fn stores_scores(&self) -> bool {
        self.scratch.scores.is_some()
    }

    /// Dispatches per run, with or without the statistics.
    pub fn dispatches(&self, with_stats: bool) -> usize {
        self.embed.len() + self.layers.len(with_stats)
    }
}
