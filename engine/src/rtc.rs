//! Real-time chunking (SPEC §10; Black, Galliker & Levine 2025, the authors'
//! `real-time-chunking-kinetix`, `src/model.py`): the parts of the guided
//! solve that do not run on the GPU — the prefix weights `W` of
//! `get_prefix_weights`, the guidance weight `w(t)`, and the checks of a
//! call's prefix.
//!
//! Time is openpi's: `t` runs from 1 (noise) to 0 (actions), `v = noise −
//! actions`, `dt = −1/steps`. Each guided step computes `x̂ = x − t·v(x, t)`,
//! `g = (∂x̂/∂x)ᵀ [W ⊙ (Y − x̂)]` and `x ← x + dt·v − dt·w·g`. The authors'
//! time is `τ = 1 − t`; [`guidance_weight`] takes openpi's `t` and converts.

use std::fmt;

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};

/// The default β (`rtc_max_guidance`).
pub const DEFAULT_MAX_GUIDANCE: f64 = 5.0;

/// How the prefix weights fall from the delay to the prefix end.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Schedule {
    /// `u·(eᵘ − 1)/(e − 1)` of the linear weight `u` (the authors' default).
    #[default]
    Exp,
    /// `clip((d − 1 − i)/(e − d + 1) + 1, 0, 1)`.
    Linear,
    /// 1 before the prefix end.
    Ones,
    /// 1 before the delay.
    Zeros,
}

impl Schedule {
    pub const NAMES: [&'static str; 4] = ["exp", "linear", "ones", "zeros"];

    /// The schedule of an option value; an unknown name is an error naming it.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "exp" => Ok(Schedule::Exp),
            "linear" => Ok(Schedule::Linear),
            "ones" => Ok(Schedule::Ones),
            "zeros" => Ok(Schedule::Zeros),
            _ => Err(EngineError::Input(format!(
                "rtc_schedule {name:?} is not one of {}",
                Schedule::NAMES.join(", ")
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Schedule::Exp => "exp",
            Schedule::Linear => "linear",
            Schedule::Ones => "ones",
            Schedule::Zeros => "zeros",
        }
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// `get_prefix_weights(d, e, H, schedule)`, `[H]`: `d ← min(d, e)`, the
/// schedule's weight, then 0 from `e` on. Computed in f64 (the authors' JAX
/// computes it in f32; the weights are 0, 1 or well inside f32's range).
pub fn prefix_weights(delay: usize, end: usize, horizon: usize, schedule: Schedule) -> Vec<f64> {
    let d = delay.min(end) as f64;
    let e = end as f64;
    (0..horizon)
        .map(|i| {
            if i >= end {
                return 0.0;
            }
            let i = i as f64;
            match schedule {
                Schedule::Ones => 1.0,
                Schedule::Zeros => f64::from(u8::from(i < d)),
                Schedule::Linear | Schedule::Exp => {
                    let u = ((d - 1.0 - i) / (e - d + 1.0) + 1.0).clamp(0.0, 1.0);
                    if schedule == Schedule::Exp {
                        u * u.exp_m1() / (std::f64::consts::E - 1.0)
                    } else {
                        u
                    }
                }
            }
        })
        .collect()
}

/// The guidance weight at openpi's flow time `t` (1 = noise): with the
/// authors' `τ = 1 − t`, `min(β, c·(τ² + (1 − τ)²)/(1 − τ)²)`, `c = (1 − τ)/τ`,
/// and β at `τ = 0`.
pub fn guidance_weight(t: f64, max_guidance: f64) -> f64 {
    let tau = 1.0 - t;
    if tau <= 0.0 {
        return max_guidance;
    }
    let inv_r2 = (tau * tau + (1.0 - tau) * (1.0 - tau)) / ((1.0 - tau) * (1.0 - tau));
    let c = (1.0 - tau) / tau;
    (c * inv_r2).min(max_guidance)
}

/// The options of every guided call: the schedule and β.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtcOptions {
    pub schedule: Schedule,
    pub max_guidance: f64,
}

impl Default for RtcOptions {
    fn default() -> Self {
        RtcOptions {
            schedule: Schedule::default(),
            max_guidance: DEFAULT_MAX_GUIDANCE,
        }
    }
}

impl RtcOptions {
    /// The options of an option map's values; a β that is not finite or not
    /// above 0 and an unknown schedule are errors naming the option.
    pub fn new(schedule: Option<&str>, max_guidance: Option<f64>) -> Result<Self> {
        let schedule = schedule.map_or(Ok(Schedule::default()), Schedule::from_name)?;
        let max_guidance = max_guidance.unwrap_or(DEFAULT_MAX_GUIDANCE);
        if !max_guidance.is_finite() || max_guidance <= 0.0 {
            return Err(EngineError::Input(format!(
                "rtc_max_guidance {max_guidance} must be finite and above 0"
            )));
        }
        Ok(RtcOptions {
            schedule,
            max_guidance,
        })
    }
}

/// One call's prefix: the previous chunk aligned to this call.
#[derive(Clone, Copy, Debug)]
pub struct RtcPrefix<'a> {
    /// `Y`, `[H, D]`, model space, index 0 = this call's first action.
    pub actions: &'a [f32],
    /// `d`: actions the robot executes while this call runs.
    pub delay: usize,
    /// `e`: the prefix ends here (actions `≥ e` are free).
    pub end: usize,
}

impl RtcPrefix<'_> {
    /// The prefix fits a model of horizon `h` and action width `dim`: `d` and
    /// `e` in `0..=H`, `H·D` finite actions.
    pub fn check(&self, horizon: usize, dim: usize) -> Result<()> {
        for (what, v) in [("rtc_delay", self.delay), ("rtc_prefix_end", self.end)] {
            if v > horizon {
                return Err(EngineError::Input(format!(
                    "{what} {v} is outside 0..={horizon} (the action horizon)"
                )));
            }
        }
        if self.actions.len() != horizon * dim {
            return Err(EngineError::Input(format!(
                "rtc_prev_actions has {} values, expected [H = {horizon}, D = {dim}]",
                self.actions.len()
            )));
        }
        if let Some(i) = self.actions.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Input(format!(
                "rtc_prev_actions value {i} is {}",
                self.actions[i]
            )));
        }
        Ok(())
    }

    /// The prefix weights `W` `[H]` of this prefix.
    pub fn weights(&self, horizon: usize, schedule: Schedule) -> Vec<f64> {
        prefix_weights(self.delay, self.end, horizon, schedule)
    }
}

/// What one guided step keeps for its backward, per robot, in f32 values —
/// the layout the GPU's guided step is planned with (the backward of step
/// `k` runs before step `k + 1`'s forward, so one step's activations are
/// kept, whatever the number of steps). With `s` suffix tokens, per layer:
/// the residual stream before the layer and after its attention (`2·s·W`),
/// the queries and the attention output (`2·s·nh·dh`), the own keys and
/// values (`2·s·nkv·dh`), the log-sum-exp (`s·nh`) and the MLP's
/// pre-activation (`s·2·mlp`); then the final norm's input (`s·W`) and the
/// velocity (`s·D`: a row for the state token too).
pub fn saved_activation_floats(cfg: &ModelConfig) -> usize {
    let e = &cfg.expert;
    let s = cfg.suffix_len();
    let qw = e.heads * e.head_dim;
    let per_layer = 2 * s * e.width
        + 2 * s * qw
        + 2 * s * e.kv_heads * e.head_dim
        + s * e.heads
        + 2 * s * e.mlp;
    e.depth * per_layer + s * e.width + s * cfg.action_dim
}

/// The backward's own scratch, per robot, in f32 values (reused by every
/// layer): the stream's gradient and a branch's (`2·s·W`), the MLP's
/// pre-activation gradient (`s·2·mlp`: the down projection's input gradient
/// and GeGLU's backward are one dispatch), the attention's (`2·s·nh·dh` and
/// the own keys' and values' `2·s·nkv·dh`), the weighted error `r` and the
/// gradient `dx` of the Euler state (`s·D` each). A down projection stored
/// in parts (over the device's largest binding; pi05's is 16 MiB in f32)
/// cannot fuse the activation and takes `s·mlp` more.
pub fn backward_scratch_floats(cfg: &ModelConfig) -> usize {
    let e = &cfg.expert;
    let s = cfg.suffix_len();
    2 * s * e.width
        + 2 * s * e.mlp
        + 2 * s * e.heads * e.head_dim
        + 2 * s * e.kv_heads * e.head_dim
        + 2 * s * cfg.action_dim
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() < 1e-12, "{i}: {x} vs {y} ({a:?} vs {b:?})");
        }
    }

    #[test]
    fn prefix_weights_match_the_authors_docstring_and_schedules() {
        // get_prefix_weights' docstring: start 2, end 6, total 10, linear.
        let lin = prefix_weights(2, 6, 10, Schedule::Linear);
        close(&lin, &[1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0]);
        let exp = prefix_weights(2, 6, 10, Schedule::Exp);
        let want: Vec<f64> = lin
            .iter()
            .map(|u| u * u.exp_m1() / (std::f64::consts::E - 1.0))
            .collect();
        close(&exp, &want);
        close(&exp[..2], &[1.0, 1.0]);
        close(
            &prefix_weights(2, 6, 8, Schedule::Ones),
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0],
        );
        close(
            &prefix_weights(2, 6, 8, Schedule::Zeros),
            &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
        // d > e: d is pushed down to e; e = 0: nothing is guided.
        close(
            &prefix_weights(5, 3, 6, Schedule::Zeros),
            &[1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
        );
        for s in [
            Schedule::Exp,
            Schedule::Linear,
            Schedule::Ones,
            Schedule::Zeros,
        ] {
            assert!(prefix_weights(3, 0, 5, s).iter().all(|&w| w == 0.0), "{s}");
            assert_eq!(Schedule::from_name(s.name()).unwrap(), s);
        }
        // d = 0: the linear ramp starts below 1 at i = 0.
        close(
            &prefix_weights(0, 4, 5, Schedule::Linear),
            &[0.8, 0.6, 0.4, 0.2, 0.0],
        );
    }

    #[test]
    fn guidance_weight_is_beta_at_noise_and_falls_to_zero() {
        assert_eq!(guidance_weight(1.0, 5.0), 5.0);
        assert_eq!(guidance_weight(1.0, 1.0), 1.0);
        // τ = 0.5: c = 1, (0.25 + 0.25)/0.25 = 2.
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        assert!((guidance_weight(0.5, 1.5) - 1.5).abs() < 1e-12);
        // τ = 0.9: c = 1/9, (0.81 + 0.01)/0.01 = 82.
        assert!((guidance_weight(0.1, 100.0) - 82.0 / 9.0).abs() < 1e-9);
        assert_eq!(guidance_weight(0.1, 5.0), 5.0);
    }

    #[test]
    fn saved_activations_per_robot() {
        // pi05: s = 26 tokens, W 1024, 8×256 heads, 1 KV head, MLP 4096, 18 layers.
        let pi05 = ModelConfig::pi05();
        let per_layer = 2 * 26 * 1024 + 2 * 26 * 2048 + 2 * 26 * 256 + 26 * 8 + 2 * 26 * 4096;
        assert_eq!(
            saved_activation_floats(&pi05),
            18 * per_layer + 26 * 1024 + 26 * 32
        );
        for (name, cfg) in [("pi05", pi05), ("tiny", ModelConfig::tiny())] {
            println!(
                "{name}: saved activations {:.2} MiB, backward scratch {:.2} MiB per robot",
                saved_activation_floats(&cfg) as f64 * 4.0 / (1 << 20) as f64,
                backward_scratch_floats(&cfg) as f64 * 4.0 / (1 << 20) as f64
            );
        }
    }

    #[test]
    fn bad_options_and_prefixes_are_errors_naming_them() {
        let e = Schedule::from_name("cosine").unwrap_err().to_string();
        assert!(e.contains("rtc_schedule") && e.contains("cosine"), "{e}");
        for b in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = RtcOptions::new(None, Some(b)).unwrap_err().to_string();
            assert!(e.contains("rtc_max_guidance"), "{e}");
        }
        assert_eq!(RtcOptions::new(None, None).unwrap(), RtcOptions::default());
        let y = vec![0.0f32; 4 * 2];
        let ok = RtcPrefix {
            actions: &y,
            delay: 4,
            end: 4,
        };
        ok.check(4, 2).unwrap();
        let e = RtcPrefix { delay: 5, ..ok }.check(4, 2).unwrap_err();
        assert!(e.to_string().contains("rtc_delay 5"), "{e}");
        let e = RtcPrefix { end: 9, ..ok }.check(4, 2).unwrap_err();
        assert!(e.to_string().contains("rtc_prefix_end 9"), "{e}");
        let e = ok.check(5, 2).unwrap_err();
        assert!(e.to_string().contains("rtc_prev_actions"), "{e}");
        let mut bad = y.clone();
        bad[3] = f32::NAN;
        let e = RtcPrefix {
            actions: &bad,
            ..ok
        }
        .check(4, 2)
        .unwrap_err();
        assert!(e.to_string().contains("value 3"), "{e}");
    }
}
