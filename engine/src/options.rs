//! Engine options (SPEC §3–§5, §9): the mode, the schedule, the memories'
//! capacities, each consumer's ratio or token budget, ρ, the Euler steps and
//! the seed. Serialized as the `d2vla.options` JSON of episode files, where
//! missing keys take the defaults.

use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::rtc::{RtcOptions, Schedule, DEFAULT_MAX_GUIDANCE};

/// What the engine runs (SPEC §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Mode {
    /// The D²-VLA schedule: slow and fast calls, selection at the ratios.
    #[default]
    #[serde(rename = "d2vla")]
    D2vla,
    /// The paper's "Full KV Cache" baseline: ratio 1.0 for every consumer,
    /// explicit budgets dropped, fast path kept.
    #[serde(rename = "full-kv")]
    FullKv,
    /// The π0.5 baseline: `N_slow = 1`, every call slow, no adapter, no selection.
    #[serde(rename = "single-frame")]
    SingleFrame,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::D2vla => "d2vla",
            Mode::FullKv => "full-kv",
            Mode::SingleFrame => "single-frame",
        }
    }

    pub fn from_name(s: &str) -> Result<Self> {
        match s {
            "d2vla" => Ok(Mode::D2vla),
            "full-kv" => Ok(Mode::FullKv),
            "single-frame" => Ok(Mode::SingleFrame),
            other => Err(EngineError::Config(format!(
                "unknown mode {other:?} (d2vla, full-kv, single-frame)"
            ))),
        }
    }
}

/// One value per consumer: `p` (VLM prefill), `s` (slow denoising), `f` (fast denoising).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerConsumer<T> {
    pub p: T,
    pub s: T,
    pub f: T,
}

impl<T: Copy> PerConsumer<T> {
    pub fn all(v: T) -> Self {
        PerConsumer { p: v, s: v, f: v }
    }
}

fn default_ratio() -> PerConsumer<f64> {
    PerConsumer::all(0.7)
}
fn default_budget() -> PerConsumer<Option<usize>> {
    PerConsumer::all(None)
}

/// Engine options. `v` and `e` are `None` to take the defaults from the
/// model (`E = H`, `V = 3E`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EngineOptions {
    #[serde(default)]
    pub mode: Mode,
    /// Slow-refresh period `V` in environment steps (a multiple of `E`).
    #[serde(rename = "V", default)]
    pub v: Option<usize>,
    /// Replanning period `E` in environment steps (actions executed per call).
    #[serde(rename = "E", default)]
    pub e: Option<usize>,
    #[serde(default = "default_n_slow")]
    pub n_slow: usize,
    #[serde(default = "default_n_fast")]
    pub n_fast: usize,
    #[serde(default = "default_ratio")]
    pub ratio: PerConsumer<f64>,
    #[serde(default = "default_budget")]
    pub budget: PerConsumer<Option<usize>>,
    #[serde(default = "default_rho")]
    pub rho: f64,
    #[serde(default = "default_steps")]
    pub steps: usize,
    #[serde(default)]
    pub seed: u64,
    /// Real-time chunking's prefix-weight schedule (SPEC §10): `exp`,
    /// `linear`, `ones` or `zeros`.
    #[serde(
        default,
        skip_serializing_if = "is_default_schedule",
        serialize_with = "ser_schedule",
        deserialize_with = "de_schedule"
    )]
    pub rtc_schedule: Schedule,
    /// Real-time chunking's β, the largest guidance weight (SPEC §10).
    #[serde(
        default = "default_max_guidance",
        skip_serializing_if = "is_default_guidance"
    )]
    pub rtc_max_guidance: f64,
}

fn default_max_guidance() -> f64 {
    DEFAULT_MAX_GUIDANCE
}
fn is_default_guidance(b: &f64) -> bool {
    *b == DEFAULT_MAX_GUIDANCE
}
fn is_default_schedule(s: &Schedule) -> bool {
    *s == Schedule::default()
}
fn ser_schedule<S: serde::Serializer>(
    s: &Schedule,
    ser: S,
) -> std::result::Result<S::Ok, S::Error> {
    ser.serialize_str(s.name())
}
fn de_schedule<'de, D: serde::Deserializer<'de>>(de: D) -> std::result::Result<Schedule, D::Error> {
    let name = String::deserialize(de)?;
    Schedule::from_name(&name)
        .map_err(|e| serde::de::Error::custom(e.to_string().trim_start_matches("input: ")))
}

fn default_n_slow() -> usize {
    4
}
fn default_n_fast() -> usize {
    2
}
fn default_rho() -> f64 {
    0.2
}
fn default_steps() -> usize {
    10
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            mode: Mode::D2vla,
            v: None,
            e: None,
            n_slow: default_n_slow(),
            n_fast: default_n_fast(),
            ratio: default_ratio(),
            budget: default_budget(),
            rho: default_rho(),
            steps: default_steps(),
            seed: 0,
            rtc_schedule: Schedule::default(),
            rtc_max_guidance: DEFAULT_MAX_GUIDANCE,
        }
    }
}

/// The options as the engine runs them, after the mode's overrides and the
/// model's defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct Resolved {
    pub mode: Mode,
    pub v: usize,
    pub e: usize,
    pub n_slow: usize,
    pub n_fast: usize,
    pub ratio: PerConsumer<f64>,
    pub budget: PerConsumer<Option<usize>>,
    pub rho: f32,
    pub steps: usize,
    pub seed: u64,
    /// Real-time chunking's schedule and β.
    pub rtc: RtcOptions,
    /// Fast calls happen (the mode keeps the fast path and the model has an adapter).
    pub fast_path: bool,
    /// Selection runs (not single-frame).
    pub select: bool,
}

impl EngineOptions {
    pub fn from_json(s: &str) -> Result<Self> {
        serde_json::from_str(s).map_err(|e| EngineError::Config(format!("d2vla.options: {e}")))
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("options always serialize")
    }

    /// Checks the options against the model and applies the mode (SPEC §5).
    pub fn resolve(&self, cfg: &ModelConfig) -> Result<Resolved> {
        let bad = |m: String| Err(EngineError::Config(m));
        let e = self.e.unwrap_or(cfg.action_horizon);
        let v = self.v.unwrap_or(3 * e);
        if e == 0 || v == 0 {
            return bad(format!("V = {v} and E = {e} must be positive"));
        }
        if !v.is_multiple_of(e) {
            return bad(format!("V = {v} is not a multiple of E = {e}"));
        }
        if e > cfg.action_horizon {
            return bad(format!(
                "E = {e} executes more actions than the horizon H = {}",
                cfg.action_horizon
            ));
        }
        if self.n_slow == 0 || self.n_fast == 0 {
            return bad(format!(
                "capacities must be at least 1 (n_slow {}, n_fast {})",
                self.n_slow, self.n_fast
            ));
        }
        if self.steps == 0 {
            return bad("the flow solve needs at least one Euler step".into());
        }
        if !(self.rho.is_finite() && (0.0..=1.0).contains(&self.rho)) {
            return bad(format!("rho = {} must be in [0, 1]", self.rho));
        }
        let rtc = RtcOptions::new(Some(self.rtc_schedule.name()), Some(self.rtc_max_guidance))
            .map_err(|e| EngineError::Config(e.to_string().trim_start_matches("input: ").into()))?;
        let visual = cfg.cameras * cfg.tokens_per_camera();
        for (name, r, b) in [
            ("p", self.ratio.p, self.budget.p),
            ("s", self.ratio.s, self.budget.s),
            ("f", self.ratio.f, self.budget.f),
        ] {
            if !(r.is_finite() && r > 0.0 && r <= 1.0) {
                return bad(format!("ratio of consumer {name} = {r} is outside (0, 1]"));
            }
            if let Some(b) = b {
                if b > visual {
                    return bad(format!("budget of consumer {name} = {b} is above the {visual} visual slots of a block"));
                }
            }
        }
        let (mut n_slow, mut ratio, mut budget) = (self.n_slow, self.ratio, self.budget);
        let mut fast_path = cfg.adapter.is_some();
        let mut select = true;
        match self.mode {
            Mode::D2vla => {}
            Mode::FullKv => {
                ratio = PerConsumer::all(1.0);
                budget = PerConsumer::all(None);
            }
            Mode::SingleFrame => {
                n_slow = 1;
                fast_path = false;
                select = false;
            }
        }
        Ok(Resolved {
            mode: self.mode,
            v,
            e,
            n_slow,
            n_fast: self.n_fast,
            ratio,
            budget,
            rho: self.rho as f32,
            steps: self.steps,
            seed: self.seed,
            rtc,
            fast_path,
            select,
        })
    }
}

impl Resolved {
    /// Whether the call at environment step `t` is a slow call.
    pub fn is_slow(&self, t: usize) -> bool {
        !self.fast_path || t.is_multiple_of(self.v)
    }

    /// `t_s = V·floor(t/V)` and `δ = (t − t_s)/V`.
    pub fn anchor(&self, t: usize) -> (usize, f32) {
        let ts = self.v * (t / self.v);
        (ts, ((t - ts) as f64 / self.v as f64) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_json_parses_and_missing_keys_default() {
        let spec = r#"{"mode": "d2vla", "V": 75, "E": 25, "n_slow": 4,
"n_fast": 2, "ratio": {"p": 0.7, "s": 0.7, "f": 0.7}, "budget": {"p": null, "s": null,
"f": null}, "rho": 0.2, "steps": 10}"#;
        let o = EngineOptions::from_json(spec).unwrap();
        assert_eq!(o.v, Some(75));
        let r = o.resolve(&ModelConfig::pi05()).unwrap();
        assert_eq!((r.v, r.e, r.n_slow, r.steps), (75, 25, 4, 10));
        let d = EngineOptions::from_json(r#"{"mode": "full-kv"}"#).unwrap();
        let r = d.resolve(&ModelConfig::pi05()).unwrap();
        assert_eq!((r.v, r.e, r.ratio.p, r.fast_path), (75, 25, 1.0, true));
        assert_eq!(EngineOptions::from_json(&o.to_json()).unwrap(), o);
        assert!(EngineOptions::from_json(r#"{"mode": "fast"}"#).is_err());
    }

    #[test]
    fn contradictory_options_are_errors() {
        let cfg = ModelConfig::tiny();
        let cases: Vec<(EngineOptions, &str)> = vec![
            (
                EngineOptions {
                    v: Some(10),
                    e: Some(4),
                    ..Default::default()
                },
                "multiple",
            ),
            (
                EngineOptions {
                    n_slow: 0,
                    ..Default::default()
                },
                "capacities",
            ),
            (
                EngineOptions {
                    ratio: PerConsumer {
                        p: 0.0,
                        s: 0.7,
                        f: 0.7,
                    },
                    ..Default::default()
                },
                "ratio of consumer p",
            ),
            (
                EngineOptions {
                    ratio: PerConsumer {
                        p: 0.7,
                        s: 1.5,
                        f: 0.7,
                    },
                    ..Default::default()
                },
                "ratio of consumer s",
            ),
            (
                EngineOptions {
                    budget: PerConsumer {
                        p: None,
                        s: None,
                        f: Some(1000),
                    },
                    ..Default::default()
                },
                "budget of consumer f",
            ),
            (
                EngineOptions {
                    steps: 0,
                    ..Default::default()
                },
                "Euler",
            ),
        ];
        for (o, what) in cases {
            let e = o.resolve(&cfg).unwrap_err().to_string();
            assert!(e.contains(what), "{e} lacks {what}");
        }
    }

    #[test]
    fn modes_apply_their_overrides() {
        let cfg = ModelConfig::tiny();
        let sf = EngineOptions {
            mode: Mode::SingleFrame,
            ..Default::default()
        }
        .resolve(&cfg)
        .unwrap();
        assert_eq!((sf.n_slow, sf.fast_path, sf.select), (1, false, false));
        assert!((0..100).all(|t| sf.is_slow(t)));
        let d = EngineOptions::default().resolve(&cfg).unwrap();
        assert_eq!((d.e, d.v), (8, 24));
        assert!(d.is_slow(0) && !d.is_slow(8) && !d.is_slow(16) && d.is_slow(24));
        assert_eq!(d.anchor(16), (0, 16.0 / 24.0));
        let mut no_adapter = cfg.clone();
        no_adapter.adapter = None;
        assert!(
            !EngineOptions::default()
                .resolve(&no_adapter)
                .unwrap()
                .fast_path
        );
    }
}
