//! `Φ`: the Gemma VLM prefill of one observation block against a read view
//! of earlier blocks (SPEC §1, §2, §3).
//!
//! Per layer `l`: `y = rmsnorm(x)·(1+w)`; `q, k, v` projections without bias;
//! the raw `k, v` of all `P` slots are the block's stored layer `l`; attention
//! ([`attention::reference`]) over the view's entries (raw K/V of the history
//! blocks, RoPE at compact positions `0..len(view)`) and the valid current
//! tokens (positions `len(view) + rank`), every valid current token seeing all
//! of them; `x += o_proj(attn)`; `x += down_proj(gelu_tanh(gate_proj y')·up_proj y')`
//! with `y' = post_attention_layernorm(x)`. The last layer stops after its
//! attention probabilities (nothing reads its output).

use d2vla_kernels::{attention, embed};

use super::{
    check_block, check_len, check_prompt, check_view, ring, Act, PrefillOut, RefBlock, RefModel,
};
use crate::error::Result;
use crate::layout::VLM;

impl RefModel<'_> {
    /// Validity of a block's `P` slots (SPEC §1): camera `c`'s `T` slots are
    /// valid iff `camera_available[c]`; instruction slot `i` iff `i < prompt_len`.
    /// Lenient by signature (no `Result`): a camera missing from
    /// `camera_available` counts as unavailable, extra flags are ignored, and
    /// `prompt_len` is capped at `S`; [`RefModel::block_embeddings`] and
    /// [`RefModel::prefill`] reject the bad arguments themselves.
    pub fn block_validity(&self, camera_available: &[bool], prompt_len: usize) -> Vec<bool> {
        let cfg = self.cfg;
        let t = cfg.tokens_per_camera();
        let mut valid = Vec::with_capacity(cfg.block_len());
        for c in 0..cfg.cameras {
            let on = camera_available.get(c).copied().unwrap_or(false);
            valid.extend(std::iter::repeat_n(on, t));
        }
        valid.extend((0..cfg.instruction_slots).map(|i| i < prompt_len));
        valid
    }

    /// Input embeddings of a block, `[P, W_vlm]`: the image tokens
    /// (`[C·T, W_vlm]`, from [`RefModel::siglip`]) as they are, then the
    /// instruction's token embeddings × `sqrt(W)` (the scale rounded to f32),
    /// then zero rows for the padding slots.
    pub fn block_embeddings(&self, image_tokens: &[f32], prompt: &[u32]) -> Result<Vec<f32>> {
        let cfg = self.cfg;
        let w = cfg.vlm.width;
        let n_img = cfg.cameras * cfg.tokens_per_camera();
        check_len(
            &format!("image tokens ([C·T = {n_img}, W = {w}])"),
            image_tokens.len(),
            n_img * w,
        )?;
        check_prompt(cfg, prompt)?;
        let table = self.w.token_table()?;
        if table.shape != [cfg.vlm.vocab, w] || table.data.len() != cfg.vlm.vocab * w {
            return Err(crate::error::EngineError::Tensor {
                path: "<host weights>".into(),
                tensor: "token table".into(),
                detail: format!(
                    "expected shape [{}, {w}], found {:?}",
                    cfg.vlm.vocab, table.shape
                ),
            });
        }
        let mut x = Vec::with_capacity(cfg.block_len() * w);
        x.extend_from_slice(image_tokens);
        x.extend(
            embed::embed_reference(prompt, &table.data, w, (w as f32).sqrt())
                .into_iter()
                .map(|v| v as f32),
        );
        x.resize(cfg.block_len() * w, 0.0);
        Ok(x)
    }

    /// VLM prefill of the current block `x` `[P, W_vlm]` with validity `valid`
    /// against a read view of earlier blocks: `view` holds `(index into
    /// history, slot)` entries in view order, valid slots only.
    pub fn prefill(
        &self,
        x: &[f32],
        valid: &[bool],
        history: &[RefBlock],
        view: &[(usize, usize)],
    ) -> Result<PrefillOut> {
        let cfg = self.cfg;
        let g = &cfg.vlm;
        let (p, w, kv) = (cfg.block_len(), g.width, cfg.kv_width());
        let qw = g.heads * g.head_dim;
        check_len(
            &format!("prefill input ([P = {p}, W = {w}])"),
            x.len(),
            p * w,
        )?;
        check_len("prefill validity", valid.len(), p)?;
        check_view(cfg, "prefill history", history, view)?;

        let n_view = view.len();
        let n_valid = valid.iter().filter(|&&v| v).count();
        // ā divides the summed probabilities by heads × valid queries.
        let norm = if n_valid == 0 {
            0.0
        } else {
            1.0 / (g.heads * n_valid) as f64
        };
        let mut block = RefBlock {
            k: Vec::new(),
            v: Vec::new(),
            valid: valid.to_vec(),
        };
        let mut abar_view = Vec::with_capacity(g.depth);
        let mut abar_block = Vec::with_capacity(g.depth);
        let mut h = x.to_vec();
        for l in 0..g.depth {
            let pre = format!("{VLM}.layers.{l}");
            let y = self.rms_norm(&format!("{pre}.input_layernorm.weight"), &h, w)?;
            let q = self.linear(
                &format!("{pre}.self_attn.q_proj"),
                &y,
                p,
                w,
                qw,
                false,
                Act::None,
            )?;
            let k = self.linear(
                &format!("{pre}.self_attn.k_proj"),
                &y,
                p,
                w,
                kv,
                false,
                Act::None,
            )?;
            let v = self.linear(
                &format!("{pre}.self_attn.v_proj"),
                &y,
                p,
                w,
                kv,
                false,
                Act::None,
            )?;
            let (ring_k, ring_v) = ring(history, l);
            let att = attention::reference(&attention::RefInputs {
                q: &q,
                ring_k: &ring_k,
                ring_v: &ring_v,
                positions: p,
                own_k: &k,
                own_v: &v,
                own_valid: valid,
                view,
                heads: g.heads,
                kv_heads: g.kv_heads,
                head_dim: g.head_dim,
                theta: g.rope_theta,
                state_first: false,
                only_queries: None,
            });
            abar_view.push(att.a_sum[..n_view].iter().map(|a| a * norm).collect());
            abar_block.push(att.a_sum[n_view..].iter().map(|a| a * norm).collect());
            block.k.push(k);
            block.v.push(v);
            if l + 1 == g.depth {
                break;
            }
            let att: Vec<f32> = att.out.iter().map(|&a| a as f32).collect();
            self.linear_residual(
                &format!("{pre}.self_attn.o_proj"),
                &att,
                p,
                qw,
                w,
                false,
                None,
                &mut h,
            )?;
            let y = self.rms_norm(&format!("{pre}.post_attention_layernorm.weight"), &h, w)?;
            let m = self.geglu(&format!("{pre}.mlp"), &y, p, w, g.mlp)?;
            self.linear_residual(
                &format!("{pre}.mlp.down_proj"),
                &m,
                p,
                g.mlp,
                w,
                false,
                None,
                &mut h,
            )?;
        }
        debug_assert!(check_block(cfg, "prefill output", &block).is_ok());
        Ok(PrefillOut {
            block,
            abar_view,
            abar_block,
        })
    }
}
