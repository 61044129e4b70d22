//! The guided solve of real-time chunking (SPEC §10) on the reference model.
//!
//! Each step, at openpi's flow time `t` (the plain solve's `τ`):
//! `v = v(X, t)` as [`RefModel::velocity`] computes it (f32 between
//! operations, so a prefix whose weights are all 0 gives the plain solve bit
//! for bit); `X̂ = X − t·v`; `r = W ⊙ (Y − X̂)`; the vector–Jacobian product
//! `g = r − t·(∂v/∂X)ᵀ r` through the f64 expert ([`RefModel::expert_vjp`],
//! linearised at the same `X`); `X ← X − (1/N)·v + (1/N)·w(t)·g`, the plain
//! step first in f32, then the guidance term added in f32 (rounded once from
//! f64). `ā` is the plain solve's, from the same velocities.

use super::{check_len, input_err, Condition, RefModel, SolveOut};
use crate::error::Result;
use crate::rtc::{guidance_weight, RtcOptions, RtcPrefix};

impl RefModel<'_> {
    /// The guided Euler solve from noise `X₀` `[H, D]` toward the prefix.
    pub fn guided_solve(
        &self,
        noise: &[f32],
        state: &[f32],
        cond: &Condition<'_>,
        steps: usize,
        prefix: &RtcPrefix<'_>,
        options: &RtcOptions,
    ) -> Result<SolveOut> {
        let cfg = self.cfg;
        let (hz, d) = (cfg.action_horizon, cfg.action_dim);
        if steps == 0 {
            return Err(input_err("the solve needs at least one Euler step"));
        }
        check_len(&format!("noise ([H = {hz}, D = {d}])"), noise.len(), hz * d)?;
        prefix.check(hz, d)?;
        let weights = prefix.weights(hz, options.schedule);
        let guided = weights.iter().any(|&w| w != 0.0);
        let dt = 1.0 / steps as f32;
        let mut x = noise.to_vec();
        let mut abar: Vec<Vec<f64>> = vec![vec![0.0; cond.view.len()]; cfg.expert.depth];
        for k in 0..steps {
            let tau = (1.0 - k as f64 / steps as f64) as f32;
            let out = self.velocity(&x, tau, state, cond)?;
            let g = if guided {
                Some(self.guidance(&x, &out.v, tau, state, cond, prefix.actions, &weights)?)
            } else {
                None
            };
            let w = guidance_weight(f64::from(tau), options.max_guidance);
            for (i, (xi, vi)) in x.iter_mut().zip(&out.v).enumerate() {
                *xi -= dt * vi;
                if let Some(g) = &g {
                    *xi += (f64::from(dt) * w * g[i]) as f32;
                }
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

    /// `g = (∂X̂/∂X)ᵀ [W ⊙ (Y − X̂)]` with `X̂ = X − t·v`, `[H, D]`.
    #[allow(clippy::too_many_arguments)]
    pub fn guidance(
        &self,
        x: &[f32],
        v: &[f32],
        tau: f32,
        state: &[f32],
        cond: &Condition<'_>,
        y: &[f32],
        weights: &[f64],
    ) -> Result<Vec<f64>> {
        let d = self.cfg.action_dim;
        let t = f64::from(tau);
        let r: Vec<f64> = (0..x.len())
            .map(|i| {
                let xhat = f64::from(x[i]) - t * f64::from(v[i]);
                weights[i / d] * (f64::from(y[i]) - xhat)
            })
            .collect();
        let x64: Vec<f64> = x.iter().map(|&a| f64::from(a)).collect();
        let tape = self.expert_tape(&x64, tau, state, cond)?;
        let jt_r = self.expert_vjp(&tape, &r)?;
        Ok(r.iter().zip(&jt_r).map(|(a, b)| a - t * b).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::super::RefBlock;
    use super::*;
    use crate::config::ModelConfig;
    use crate::layout::{HostWeights, SplitMix64};
    use crate::rtc::Schedule;

    fn normal(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = SplitMix64::new(seed);
        (0..n).map(|_| rng.normal()).collect()
    }

    /// Two stored blocks of random K/V, a few slots invalid, and a view of
    /// some valid slots of both.
    fn condition(cfg: &ModelConfig, seed: u64) -> (Vec<RefBlock>, Vec<(usize, usize)>) {
        let (l, p, kv) = (cfg.vlm.depth, cfg.block_len(), cfg.kv_width());
        let blocks: Vec<RefBlock> = (0..2)
            .map(|b| RefBlock {
                k: (0..l)
                    .map(|i| normal(seed + 10 * b + i as u64, p * kv))
                    .collect(),
                v: (0..l)
                    .map(|i| normal(seed + 100 + 10 * b + i as u64, p * kv))
                    .collect(),
                valid: (0..p).map(|s| s % 5 != 3).collect(),
            })
            .collect();
        let view = (0..p)
            .filter(|s| s % 5 != 3 && s % 3 != 1)
            .map(|s| (s % 2, s))
            .collect();
        (blocks, view)
    }

    fn models() -> Vec<HostWeights> {
        let tiny = ModelConfig::tiny();
        // π0.5 mode (no state token): every action sees every action.
        let pi05 = ModelConfig {
            state_token: false,
            adapter: None,
            ..ModelConfig::tiny()
        };
        vec![
            HostWeights::random(&tiny, 7).unwrap(),
            HostWeights::random(&pi05, 8).unwrap(),
        ]
    }

    #[test]
    fn f64_tape_velocity_equals_the_reference_velocity() {
        for w in models() {
            let m = RefModel::new(&w);
            let cfg = m.config();
            let (blocks, view) = condition(cfg, 1);
            let cond = Condition {
                blocks: &blocks,
                view: &view,
            };
            let x = normal(2, cfg.action_horizon * cfg.action_dim);
            let state = normal(3, cfg.action_dim);
            let v32 = m.velocity(&x, 0.7, &state, &cond).unwrap().v;
            let x64: Vec<f64> = x.iter().map(|&a| f64::from(a)).collect();
            let v64 = m.expert_tape(&x64, 0.7, &state, &cond).unwrap().v;
            let err = v32
                .iter()
                .zip(&v64)
                .map(|(a, b)| (f64::from(*a) - b).abs())
                .fold(0.0, f64::max);
            assert!(
                err < 1e-4,
                "state_token {}: max |v32 − v64| = {err}",
                cfg.state_token
            );
        }
    }

    /// The whole expert's VJP against central differences of its f64 forward:
    /// `⟨r, (∂v/∂X)·u⟩ = ⟨(∂v/∂X)ᵀ r, u⟩` along random directions `u` and
    /// along single coordinates (the first and last action, every layer).
    #[test]
    fn expert_vjp_matches_finite_differences_in_f64() {
        for w in models() {
            let m = RefModel::new(&w);
            let cfg = m.config();
            let n = cfg.action_horizon * cfg.action_dim;
            let (blocks, view) = condition(cfg, 11);
            let cond = Condition {
                blocks: &blocks,
                view: &view,
            };
            let state = normal(12, cfg.action_dim);
            let x: Vec<f64> = normal(13, n).iter().map(|&a| f64::from(a)).collect();
            let r: Vec<f64> = normal(14, n).iter().map(|&a| f64::from(a)).collect();
            let tape = m.expert_tape(&x, 0.6, &state, &cond).unwrap();
            let g = m.expert_vjp(&tape, &r).unwrap();
            let f = |x: &[f64]| -> f64 {
                let v = m.expert_tape(x, 0.6, &state, &cond).unwrap().v;
                v.iter().zip(&r).map(|(a, b)| a * b).sum()
            };
            let eps = 1e-5;
            let mut dirs: Vec<Vec<f64>> = (0..3)
                .map(|s| normal(20 + s, n).iter().map(|&a| f64::from(a)).collect())
                .collect();
            for i in [0, 5, n - 1] {
                let mut e = vec![0.0; n];
                e[i] = 1.0;
                dirs.push(e);
            }
            for (k, u) in dirs.iter().enumerate() {
                let xp: Vec<f64> = x.iter().zip(u).map(|(a, b)| a + eps * b).collect();
                let xm: Vec<f64> = x.iter().zip(u).map(|(a, b)| a - eps * b).collect();
                let numeric = (f(&xp) - f(&xm)) / (2.0 * eps);
                let analytic: f64 = g.iter().zip(u).map(|(a, b)| a * b).sum();
                let scale = numeric.abs().max(analytic.abs()).max(1e-3);
                assert!(
                    (numeric - analytic).abs() <= 1e-6 * scale,
                    "state_token {} direction {k}: numeric {numeric} vs VJP {analytic}",
                    cfg.state_token
                );
            }
            assert!(g.iter().any(|&a| a.abs() > 1e-3), "the VJP is not blind");
        }
    }

    #[test]
    fn guided_solve_without_weights_is_the_plain_solve_and_with_them_follows_the_prefix() {
        let w = &models()[1];
        let m = RefModel::new(w);
        let cfg = m.config();
        let (hz, d) = (cfg.action_horizon, cfg.action_dim);
        let (blocks, view) = condition(cfg, 31);
        let cond = Condition {
            blocks: &blocks,
            view: &view,
        };
        let noise = normal(32, hz * d);
        let state = normal(33, d);
        let plain = m.solve(&noise, &state, &cond, 4).unwrap();
        let y: Vec<f32> = normal(34, hz * d).iter().map(|a| 0.5 * a).collect();
        let opts = RtcOptions::default();
        // e = 0: every weight is 0, so the guided solve is the plain one.
        let zero = RtcPrefix {
            actions: &y,
            delay: 3,
            end: 0,
        };
        let same = m
            .guided_solve(&noise, &state, &cond, 4, &zero, &opts)
            .unwrap();
        assert_eq!(same.actions, plain.actions);
        assert_eq!(same.abar, plain.abar);
        // Guided toward Y over the first 4 actions: those come closer to Y.
        let prefix = RtcPrefix {
            actions: &y,
            delay: 2,
            end: 4,
        };
        let opts = RtcOptions {
            schedule: Schedule::Ones,
            max_guidance: 5.0,
        };
        let guided = m
            .guided_solve(&noise, &state, &cond, 4, &prefix, &opts)
            .unwrap();
        let dist = |a: &[f32]| -> f64 {
            a[..4 * d]
                .iter()
                .zip(&y)
                .map(|(p, q)| f64::from(p - q).powi(2))
                .sum()
        };
        assert!(
            dist(&guided.actions) < 0.5 * dist(&plain.actions),
            "guided {} vs plain {}",
            dist(&guided.actions),
            dist(&plain.actions)
        );
    }
}
