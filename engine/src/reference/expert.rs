//! `v_θ`: the action expert's velocity over a condition, and the Euler solve
//! (SPEC §1, §2, §5; openpi's π0.5 where SPEC is silent).
//!
//! Suffix tokens: `[state_proj(state)]` (when `state_token`), then
//! `action_in_proj(X)` rows. Time condition
//! `c = silu(time_mlp_out(silu(time_mlp_in(sinusoid(τ)))))`, the sinusoid of
//! width `W_e`, periods 4e-3 … 4.0, `[sin, cos]`. Each layer:
//! `(y, gate) = adaRMS(x; c, input_layernorm.dense)`; `q, k, v` from the
//! expert's projections; attention over the view's entries (the condition
//! blocks' raw K/V of this layer) and the suffix's own keys, the state token
//! seeing the view and itself, the actions the view, the state and every
//! action; `x += gate·o_proj(attn)`; then `(y, gate) = adaRMS(x; c,
//! post_attention_layernorm.dense)` and `x += gate·down_proj(GeGLU(y))`.
//! Finally `(y, _) = adaRMS(x; c, norm.dense)`, `v = action_out_proj(y)` at
//! the action tokens.

use d2vla_kernels::{attention, time};

use super::{
    ada_rms_norm, check_len, check_view, input_err, ring, Act, Condition, RefModel, SolveOut,
    VelocityOut,
};
use crate::error::Result;
use crate::layout::EXPERT;

impl RefModel<'_> {
    /// The adaRMS condition `c` `[W_e]` of flow time τ.
    pub(super) fn time_condition(&self, tau: f32) -> Result<Vec<f32>> {
        let we = self.cfg.expert.width;
        let emb = time::sinusoid_reference(&[tau], we, time::MIN_PERIOD, time::MAX_PERIOD)
            .map_err(|e| input_err(format!("time embedding: {e}")))?;
        let emb: Vec<f32> = emb.into_iter().map(|v| v as f32).collect();
        let h = self.linear("time_mlp_in", &emb, 1, we, we, true, Act::Silu)?;
        self.linear("time_mlp_out", &h, 1, we, we, true, Act::Silu)
    }

    /// One expert velocity `v(X, τ)` for `x` `[H, D]` and `state` `[D]`
    /// (ignored in π0.5 mode) against the condition.
    pub fn velocity(
        &self,
        x: &[f32],
        tau: f32,
        state: &[f32],
        cond: &Condition<'_>,
    ) -> Result<VelocityOut> {
        let cfg = self.cfg;
        let e = &cfg.expert;
        let (hz, d, we, kv) = (cfg.action_horizon, cfg.action_dim, e.width, cfg.kv_width());
        let qw = e.heads * e.head_dim;
        check_len(&format!("actions X ([H = {hz}, D = {d}])"), x.len(), hz * d)?;
        if cfg.state_token {
            check_len(&format!("state ([D = {d}])"), state.len(), d)?;
        }
        if !tau.is_finite() {
            return Err(input_err(format!("flow time τ = {tau} is not finite")));
        }
        check_view(cfg, "condition", cond.blocks, cond.view)?;

        let c = self.time_condition(tau)?;
        let mut h = Vec::with_capacity(cfg.suffix_len() * we);
        if cfg.state_token {
            h.extend(self.linear("state_proj", state, 1, d, we, true, Act::None)?);
        }
        h.extend(self.linear("action_in_proj", x, hz, d, we, true, Act::None)?);
        let n = cfg.suffix_len();
        let own_valid = vec![true; n];
        let n_view = cond.view.len();
        let norm = 1.0 / (e.heads * n) as f64;
        let mut abar = Vec::with_capacity(e.depth);
        for l in 0..e.depth {
            let pre = format!("{EXPERT}.layers.{l}");
            let m = self.linear(
                &format!("{pre}.input_layernorm.dense"),
                &c,
                1,
                we,
                3 * we,
                true,
                Act::None,
            )?;
            let y = ada_rms_norm(&h, &m, we, cfg.norm_eps);
            let q = self.linear(
                &format!("{pre}.self_attn.q_proj"),
                &y,
                n,
                we,
                qw,
                false,
                Act::None,
            )?;
            let k = self.linear(
                &format!("{pre}.self_attn.k_proj"),
                &y,
                n,
                we,
                kv,
                false,
                Act::None,
            )?;
            let v = self.linear(
                &format!("{pre}.self_attn.v_proj"),
                &y,
                n,
                we,
                kv,
                false,
                Act::None,
            )?;
            let (ring_k, ring_v) = ring(cond.blocks, l);
            let att = attention::reference(&attention::RefInputs {
                q: &q,
                ring_k: &ring_k,
                ring_v: &ring_v,
                positions: cfg.block_len(),
                own_k: &k,
                own_v: &v,
                own_valid: &own_valid,
                view: cond.view,
                heads: e.heads,
                kv_heads: e.kv_heads,
                head_dim: e.head_dim,
                theta: cfg.vlm.rope_theta,
                state_first: cfg.state_token,
                only_queries: None,
            });
            abar.push(att.a_sum[..n_view].iter().map(|a| a * norm).collect());
            let att: Vec<f32> = att.out.iter().map(|&a| a as f32).collect();
            let gate = &m[2 * we..];
            self.linear_residual(
                &format!("{pre}.self_attn.o_proj"),
                &att,
                n,
                qw,
                we,
                false,
                Some(gate),
                &mut h,
            )?;

            let m = self.linear(
                &format!("{pre}.post_attention_layernorm.dense"),
                &c,
                1,
                we,
                3 * we,
                true,
                Act::None,
            )?;
            let y = ada_rms_norm(&h, &m, we, cfg.norm_eps);
            let g = self.geglu(&format!("{pre}.mlp"), &y, n, we, e.mlp)?;
            let gate = &m[2 * we..];
            self.linear_residual(
                &format!("{pre}.mlp.down_proj"),
                &g,
                n,
                e.mlp,
                we,
                false,
                Some(gate),
                &mut h,
            )?;
        }
        let m = self.linear(
            &format!("{EXPERT}.norm.dense"),
            &c,
            1,
            we,
            3 * we,
            true,
            Act::None,
        )?;
        let y = ada_rms_norm(&h, &m, we, cfg.norm_eps);
        let actions = &y[usize::from(cfg.state_token) * we..];
        let v = self.linear("action_out_proj", actions, hz, we, d, true, Act::None)?;
        Ok(VelocityOut { v, abar })
    }

    /// The Euler solve of SPEC §5 from noise `X₀` `[H, D]`: for `k = 0…N−1`,
    /// `X ← X − (1/N)·v(X, τ = 1 − k/N)` (f32; τ computed in f64 and rounded);
    /// `ā` is the unweighted mean over the steps.
    pub fn solve(
        &self,
        noise: &[f32],
        state: &[f32],
        cond: &Condition<'_>,
        steps: usize,
    ) -> Result<SolveOut> {
        if steps == 0 {
            return Err(input_err("the solve needs at least one Euler step"));
        }
        let cfg = self.cfg;
        check_len(
            &format!(
                "noise ([H = {}, D = {}])",
                cfg.action_horizon, cfg.action_dim
            ),
            noise.len(),
            cfg.action_horizon * cfg.action_dim,
        )?;
        let dt = 1.0 / steps as f32;
        let mut x = noise.to_vec();
        let mut abar: Vec<Vec<f64>> = vec![vec![0.0; cond.view.len()]; cfg.expert.depth];
        for k in 0..steps {
            let tau = (1.0 - k as f64 / steps as f64) as f32;
            let out = self.velocity(&x, tau, state, cond)?;
            for (xi, vi) in x.iter_mut().zip(&out.v) {
                *xi -= dt * vi;
            }
            for (acc, a) in abar.iter_mut().zip(&out.abar) {
                for (s, ai) in acc.iter_mut().zip(a) {
                    *s += ai;
                }
            }
        }
        for a in abar.iter_mut().flatten() {
            *a /= steps as f64;
        }
        Ok(SolveOut { actions: x, abar })
    }
}
