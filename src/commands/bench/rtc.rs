//! The bench's real-time chunking run (SPEC §10): the guided solve timed
//! next to the plain one in the same run. One engine (d2vla mode, the
//! default options), two episodes stepped in lockstep on the same inputs,
//! each call `executed = max(1, E/2)` actions after the previous (so the
//! prefix end `e = H − executed` is above 0 at every config, `E = H`
//! included): the plain episode runs the plain solve, the guided one is
//! guided toward its own previous chunk aligned by `executed`, with
//! `d = ⌈e/2⌉` (the guided solve's cost does not depend on d or e). The
//! kinds are the same call by call, so the medians compare like with like.

use d2vla::engine::model::plan::flops;
use d2vla::engine::rtc::RtcPrefix;
use d2vla::engine::{Engine, EngineOptions, ModelConfig};

use super::measure::{mean, Measured, Runner};
use crate::cli::failure::Res;
use crate::cli::report::median;

/// The plain and the guided episode's measurements, and the prefix.
pub struct RtcMeasured {
    pub plain: Measured,
    pub guided: Measured,
    pub executed: usize,
    pub delay: usize,
    pub end: usize,
}

/// `--rtc-config`: the run at another config.
pub struct RtcAt {
    /// The record's path, as given.
    pub config: String,
    /// The preset it is, else "custom".
    pub preset: String,
    pub cfg: ModelConfig,
    pub steps: usize,
    pub measured: RtcMeasured,
}

impl Runner<'_> {
    /// The lockstep run; its warm-up fills the slow memory as the other
    /// runs' does (`warmup · E / executed` calls).
    pub fn measure_rtc(&self, options: &EngineOptions) -> Res<RtcMeasured> {
        if let Some(b) = &self.bar {
            b.set_message("real-time chunking");
        }
        let engine = Engine::load(self.gpu, self.ckpt, options, self.model_options)?;
        let (cfg, e) = (engine.config(), engine.options().e);
        let (executed, dim) = (rtc_executed(e), cfg.action_dim);
        let end = cfg.action_horizon.saturating_sub(executed);
        let delay = end.div_ceil(2);
        let ids = self.source.first_ids(cfg)?;
        let mut plain_ep = engine.start_episode(&ids)?;
        let mut guided_ep = engine.start_episode(&ids)?;
        let mut plain = Measured::new(plain_ep.memory(), engine.load_times());
        let mut guided = Measured::new(guided_ep.memory(), engine.load_times());
        let warmup = rtc_warmup(self.warmup, e);
        let mut prev: Option<Vec<f32>> = None;
        for i in 0..warmup + self.calls {
            let inputs = self.source.call(cfg, self.scene, i)?;
            let obs = inputs.observation().with_executed(Some(executed));
            let p = plain_ep.step(&obs)?;
            let y = prev.as_ref().map(|c| {
                let mut y = vec![0.0f32; c.len()];
                y[..end * dim].copy_from_slice(&c[executed * dim..]);
                y
            });
            let mut gobs = obs.clone();
            gobs.rtc = y.as_deref().map(|actions| RtcPrefix {
                actions,
                delay,
                end,
            });
            let g = guided_ep.step(&gobs)?;
            self.tick();
            self.tick();
            // The first guided call has no prefix yet: a warm-up call.
            let measured = i >= warmup && prev.is_some();
            plain.note(&p, &plain_ep, measured)?;
            guided.note(&g, &guided_ep, measured)?;
            prev = Some(g.actions);
        }
        plain.memory = plain_ep.memory();
        guided.memory = guided_ep.memory();
        Ok(RtcMeasured {
            plain,
            guided,
            executed,
            delay,
            end,
        })
    }
}

/// The actions between two calls of the run.
pub fn rtc_executed(e: usize) -> usize {
    (e / 2).max(1)
}

/// The run's warm-up calls: as many environment steps as the others'.
pub fn rtc_warmup(warmup: usize, e: usize) -> usize {
    warmup * e / rtc_executed(e)
}

/// The backward of one expert velocity over `view` condition entries, with
/// respect to its input only: the forward's GEMMs again (`dX = dY·Wᵀ`),
/// the attention's `dP` and `dQ` over every key (its forward's FLOPs) and
/// `dK`, `dV` over the suffix's own keys.
pub fn vjp_flops(cfg: &ModelConfig, view: usize) -> f64 {
    let e = &cfg.expert;
    let s = cfg.suffix_len() as f64;
    let own = 4.0 * s * (e.heads * e.head_dim) as f64 * s;
    flops::velocity(cfg, view) + e.depth as f64 * own
}

/// One kind's comparison: medians, their ratio, GFLOP and GFLOP/s.
pub struct KindRow {
    pub plain_s: Option<f64>,
    pub guided_s: Option<f64>,
    pub ratio: Option<f64>,
    pub plain_gflop: Option<f64>,
    pub guided_gflop: Option<f64>,
}

impl KindRow {
    pub fn plain_rate(&self) -> Option<f64> {
        Some(self.plain_gflop? / self.plain_s?)
    }
    pub fn guided_rate(&self) -> Option<f64> {
        Some(self.guided_gflop? / self.guided_s?)
    }
}

impl RtcMeasured {
    /// Slow and fast rows: a guided call's GFLOP is the plain call's plus
    /// one expert VJP per Euler step (the consumer's mean view).
    pub fn rows(&self, cfg: &ModelConfig, steps: usize) -> [KindRow; 2] {
        let (gs, gf) = self.plain.gflop(cfg, steps);
        let vjp = |g: usize| {
            let view = mean(&self.guided.view[g]).map_or(0, |x| x.round() as usize);
            steps as f64 * vjp_flops(cfg, view) / 1e9
        };
        let row = |p: &[f64], g: &[f64], gflop: Option<f64>, consumer: usize| {
            let (plain_s, guided_s) = (median(p), median(g));
            KindRow {
                plain_s,
                guided_s,
                ratio: guided_s.zip(plain_s).map(|(g, p)| g / p),
                plain_gflop: gflop,
                guided_gflop: gflop.map(|f| f + vjp(consumer)),
            }
        };
        [
            row(&self.plain.slow, &self.guided.slow, gs, 1),
            row(&self.plain.fast, &self.guided.fast, gf, 2),
        ]
    }
}
