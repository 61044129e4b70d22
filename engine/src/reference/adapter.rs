//! The dynamic feature adapter (SPEC §6): the refined block `Z̃_t` from the
//! complete slow anchor `K_c(t_s)` and the current images.
//!
//! 1. `Enc_ψ`: `obs_proj(E_img(I_t)) + camera_embed[c]` for the `C·T` visual
//!    tokens, then one token `delta_mlp(δ) + delta_embed` (`delta_mlp` =
//!    `fc2(gelu_tanh(fc1([δ])))`); the visual tokens of cameras unavailable
//!    now are masked as keys; `context` pre-LN layers
//!    `x += o(MHA(ln1 x))`, `x += fc2(gelu_tanh(fc1(ln2 x)))`, no positions.
//! 2. `Pool_ψ`: `Hq = queries + o(MHA(q(queries), k(ctx), v(ctx)))`,
//!    `Z_t = Hq + fc2(gelu_tanh(fc1(norm(Hq))))`.
//! 3. `F_ψ`, per VLM layer on the anchor's raw `K, V` `[P, kv]` with mask `Λ`:
//!    `Q̃ = q_proj(q_norm Z_t)`, `K̃ = k_proj(k_norm K)`, `Ṽ = v_proj(v_norm V)`;
//!    `R = softmax_slots(Q̃K̃ᵀ/√d_a + Λ)Ṽ`, `Dl = softmax_queries(K̃Rᵀ/√d_a)R`,
//!    one head over the full width.
//! 4. `G_ψ`: `[ΔK | ΔV] = fc2(gelu_tanh(fc1(head.norm Dl)))`,
//!    `K_ref = K + tanh(gate_k)·ΔK`, `V_ref = V + tanh(gate_v)·ΔV`, residuals
//!    zero at invalid slots ([`kv_residual::reference`]).

use d2vla_kernels::kv_residual;

use super::{check_block, check_len, input_err, mha, softmax, Act, RefBlock, RefModel};
use crate::error::Result;

impl RefModel<'_> {
    /// The refined block from the complete `anchor`, the current images'
    /// SigLIP tokens `[C·T, W_vlm]`, the current camera availability and `δ`.
    /// It keeps the anchor's layout and validity.
    pub fn refine(
        &self,
        anchor: &RefBlock,
        image_tokens: &[f32],
        camera_available: &[bool],
        delta: f32,
    ) -> Result<RefBlock> {
        let cfg = self.cfg;
        let a = cfg
            .adapter
            .as_ref()
            .ok_or_else(|| input_err("this model has no adapter (fast path disabled)"))?;
        let (c, t, wv, kv, p) = (
            cfg.cameras,
            cfg.tokens_per_camera(),
            cfg.vlm.width,
            cfg.kv_width(),
            cfg.block_len(),
        );
        let (da, ma) = (a.width, a.mlp);
        let n_vis = c * t;
        check_block(cfg, "anchor", anchor)?;
        check_len(
            &format!("image tokens ([C·T = {n_vis}, W = {wv}])"),
            image_tokens.len(),
            n_vis * wv,
        )?;
        if camera_available.len() != c {
            return Err(input_err(format!(
                "{} camera flags for {c} cameras",
                camera_available.len()
            )));
        }
        if !delta.is_finite() {
            return Err(input_err(format!("δ = {delta} is not finite")));
        }

        // Enc: the camera embedding (and the delta embedding) are the rows the
        // projection's residual epilogue adds onto.
        let camera_embed = self.tensor("adapter.camera_embed", &[c, da])?;
        let mut x: Vec<f32> = (0..n_vis)
            .flat_map(|i| camera_embed[(i / t) * da..(i / t + 1) * da].iter().copied())
            .collect();
        self.linear_residual(
            "adapter.obs_proj",
            image_tokens,
            n_vis,
            wv,
            da,
            true,
            None,
            &mut x,
        )?;
        let hd = self.linear("adapter.delta_mlp.fc1", &[delta], 1, 1, da, true, Act::Gelu)?;
        let mut dtok = self.tensor("adapter.delta_embed", &[da])?.to_vec();
        self.linear_residual(
            "adapter.delta_mlp.fc2",
            &hd,
            1,
            da,
            da,
            true,
            None,
            &mut dtok,
        )?;
        x.extend(dtok);
        let n = n_vis + 1;
        let key_valid: Vec<bool> = (0..n)
            .map(|i| i == n_vis || camera_available[i / t])
            .collect();

        for i in 0..a.context_layers {
            let pre = format!("adapter.context.layers.{i}");
            let y = self.layer_norm(&format!("{pre}.ln1"), &x, da)?;
            let q = self.linear(
                &format!("{pre}.attn.q_proj"),
                &y,
                n,
                da,
                da,
                true,
                Act::None,
            )?;
            let k = self.linear(
                &format!("{pre}.attn.k_proj"),
                &y,
                n,
                da,
                da,
                true,
                Act::None,
            )?;
            let v = self.linear(
                &format!("{pre}.attn.v_proj"),
                &y,
                n,
                da,
                da,
                true,
                Act::None,
            )?;
            let att = mha(&q, &k, &v, n, n, a.heads, da, Some(&key_valid));
            self.linear_residual(
                &format!("{pre}.attn.o_proj"),
                &att,
                n,
                da,
                da,
                true,
                None,
                &mut x,
            )?;
            let y = self.layer_norm(&format!("{pre}.ln2"), &x, da)?;
            let h = self.linear(&format!("{pre}.mlp.fc1"), &y, n, da, ma, true, Act::Gelu)?;
            self.linear_residual(&format!("{pre}.mlp.fc2"), &h, n, ma, da, true, None, &mut x)?;
        }

        // Pool.
        let nq = a.queries;
        let queries = self.tensor("adapter.pool.queries", &[nq, da])?;
        let q = self.linear(
            "adapter.pool.attn.q_proj",
            queries,
            nq,
            da,
            da,
            true,
            Act::None,
        )?;
        let k = self.linear("adapter.pool.attn.k_proj", &x, n, da, da, true, Act::None)?;
        let v = self.linear("adapter.pool.attn.v_proj", &x, n, da, da, true, Act::None)?;
        let att = mha(&q, &k, &v, nq, n, a.heads, da, Some(&key_valid));
        let mut hq = queries.to_vec();
        self.linear_residual(
            "adapter.pool.attn.o_proj",
            &att,
            nq,
            da,
            da,
            true,
            None,
            &mut hq,
        )?;
        let y = self.layer_norm("adapter.pool.norm", &hq, da)?;
        let h = self.linear("adapter.pool.mlp.fc1", &y, nq, da, ma, true, Act::Gelu)?;
        let mut z = hq;
        self.linear_residual("adapter.pool.mlp.fc2", &h, nq, ma, da, true, None, &mut z)?;

        // Editor and head, per VLM layer.
        let scale = 1.0 / (da as f64).sqrt();
        let dot = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| x as f64 * y as f64)
                .sum::<f64>()
        };
        fn row(m: &[f32], i: usize, da: usize) -> &[f32] {
            &m[i * da..(i + 1) * da]
        }
        let slots: Vec<usize> = (0..p).filter(|&s| anchor.valid[s]).collect();
        let mut out = RefBlock {
            k: Vec::new(),
            v: Vec::new(),
            valid: anchor.valid.clone(),
        };
        for l in 0..cfg.vlm.depth {
            let pre = format!("adapter.editor.layers.{l}");
            let qn = self.layer_norm(&format!("{pre}.q_norm"), &z, da)?;
            let qt = self.linear(&format!("{pre}.q_proj"), &qn, nq, da, da, true, Act::None)?;
            let kn = self.layer_norm(&format!("{pre}.k_norm"), &anchor.k[l], kv)?;
            let kt = self.linear(&format!("{pre}.k_proj"), &kn, p, kv, da, true, Act::None)?;
            let vn = self.layer_norm(&format!("{pre}.v_norm"), &anchor.v[l], kv)?;
            let vt = self.linear(&format!("{pre}.v_proj"), &vn, p, kv, da, true, Act::None)?;

            // R = softmax over the valid slots (Λ = −∞ elsewhere) of Q̃K̃ᵀ/√d, times Ṽ.
            let mut r = vec![0.0f32; nq * da];
            for i in 0..nq {
                let s: Vec<f64> = slots
                    .iter()
                    .map(|&j| dot(row(&qt, i, da), row(&kt, j, da)) * scale)
                    .collect();
                let w = softmax(&s);
                for d in 0..da {
                    r[i * da + d] = slots
                        .iter()
                        .zip(&w)
                        .map(|(&j, &wj)| wj * vt[j * da + d] as f64)
                        .sum::<f64>() as f32;
                }
            }
            // Dl = softmax over the queries of K̃Rᵀ/√d, times R, at every slot.
            let mut dl = vec![0.0f32; p * da];
            for s in 0..p {
                let sc: Vec<f64> = (0..nq)
                    .map(|i| dot(row(&kt, s, da), row(&r, i, da)) * scale)
                    .collect();
                let w = softmax(&sc);
                for d in 0..da {
                    dl[s * da + d] = (0..nq)
                        .zip(&w)
                        .map(|(i, &wi)| wi * r[i * da + d] as f64)
                        .sum::<f64>() as f32;
                }
            }

            let y = self.layer_norm(&format!("{pre}.head.norm"), &dl, da)?;
            let hidden = self.linear(&format!("{pre}.head.fc1"), &y, p, da, ma, true, Act::Gelu)?;
            let fc2 = self.tensor(&format!("{pre}.head.fc2.weight"), &[2 * kv, ma])?;
            let fc2_bias = self.tensor(&format!("{pre}.head.fc2.bias"), &[2 * kv])?;
            let gate_k = self.tensor(&format!("{pre}.gate_k"), &[1])?[0];
            let gate_v = self.tensor(&format!("{pre}.gate_v"), &[1])?[0];
            let (k_ref, v_ref) = kv_residual::reference(
                &hidden,
                fc2,
                Some(fc2_bias),
                &anchor.k[l],
                &anchor.v[l],
                &anchor.valid,
                gate_k,
                gate_v,
            );
            out.k.push(k_ref.into_iter().map(|x| x as f32).collect());
            out.v.push(v_ref.into_iter().map(|x| x as f32).collect());
        }
        Ok(out)
    }
}
