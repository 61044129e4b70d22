//! The bench's runs: one engine and one episode per run, the calls timed
//! by kind, the history read and view lengths kept for the FLOPs; and the
//! dual rate's two ratios from the modes' runs.

use std::io::IsTerminal;

use d2vla::engine::model::plan::flops;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::options::Resolved;
use d2vla::engine::{
    ActionChunk, CallKind, Checkpoint, Engine, EngineOptions, Episode, LoadTimes, MemoryReport,
    Mode, ModelConfig,
};
use d2vla::kernels::Gpu;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::cli::failure::Res;
use crate::cli::inputs::Source;
use crate::cli::report::{history_read, median};
use crate::cli::scene::Scene;

/// The ratios of the sweep.
pub const RATIOS: [f64; 8] = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3];

/// One run's measurements.
pub struct Measured {
    pub slow: Vec<f64>,
    pub fast: Vec<f64>,
    /// History tokens read per call by consumer (p, s on slow calls, f on fast ones).
    pub read: [Vec<f64>; 3],
    /// View lengths (current block included) per consumer, for the FLOPs.
    pub view: [Vec<f64>; 3],
    pub memory: MemoryReport,
    /// The engine's load: upload, and warm-up where it ran.
    pub load: LoadTimes,
    /// The episode's first slow and first fast call (warm-up calls included), seconds.
    pub first_slow: Option<f64>,
    pub first_fast: Option<f64>,
}

impl Measured {
    /// Mean history tokens consumer `g` read per call it ran in (a mean,
    /// not a median: half the fast calls read no fast history at all).
    pub fn read_mean(&self, g: usize) -> Option<f64> {
        mean(&self.read[g])
    }
    /// A fast call's time per its FLOP share of a slow call:
    /// `(fast_ms / slow_ms) / (fast_GFLOP / slow_GFLOP)`, medians and the
    /// mean views' GFLOP.
    pub fn fast_per_flop_share(&self, cfg: &ModelConfig, steps: usize) -> Option<f64> {
        let (gs, gf) = self.gflop(cfg, steps);
        let (ts, tf) = (median(&self.slow)?, median(&self.fast)?);
        Some((tf / ts) / (gf? / gs?))
    }
    /// The first call of a kind per that kind's median.
    pub fn first_vs_median(&self, kind: CallKind) -> Option<f64> {
        match kind {
            CallKind::Slow => Some(self.first_slow? / median(&self.slow)?),
            CallKind::Fast => Some(self.first_fast? / median(&self.fast)?),
        }
    }
    /// Analytical GFLOP of a slow and a fast call at the mean views.
    pub fn gflop(&self, cfg: &ModelConfig, steps: usize) -> (Option<f64>, Option<f64>) {
        let v = |g: usize| mean(&self.view[g]).map(|x| x.round() as usize);
        let slow = (!self.slow.is_empty()).then(|| {
            flops::siglip(cfg)
                + flops::prefill(cfg, v(0).unwrap_or(0))
                + steps as f64 * flops::velocity(cfg, v(1).unwrap_or(0))
        });
        let fast = (!self.fast.is_empty()).then(|| {
            flops::siglip(cfg)
                + flops::adapter(cfg)
                + steps as f64 * flops::velocity(cfg, v(2).unwrap_or(0))
        });
        (slow.map(|f| f / 1e9), fast.map(|f| f / 1e9))
    }
}

/// A bar over every call of every run, on stderr, only on a terminal.
pub fn progress(total: u64) -> Option<ProgressBar> {
    if !std::io::stderr().is_terminal() {
        return None;
    }
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    if let Ok(style) =
        ProgressStyle::with_template("{msg:<24} [{bar:40}] {pos}/{len} calls, eta {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    Some(bar)
}

/// What every run of the bench shares: the adapter, the checkpoint, the
/// scene and its inputs, the calls, and the progress bar.
pub struct Runner<'a> {
    pub gpu: &'a Gpu,
    pub ckpt: &'a Checkpoint,
    pub scene: &'a Scene,
    pub source: &'a Source,
    pub warmup: usize,
    pub calls: usize,
    pub bar: Option<ProgressBar>,
    /// How the GPU holds matmul weights (`--weights`).
    pub model_options: ModelOptions,
}

impl Runner<'_> {
    /// One run, shown as `label` on the bar: an engine running `options`
    /// on the checkpoint's model (loaded and checked by `Engine::load`; the
    /// previous run's engine is gone by then, so one copy of the weights is
    /// on the device), `warmup` calls, then `calls` measured ones.
    pub fn measure(&self, label: String, options: &EngineOptions) -> Res<Measured> {
        if let Some(b) = &self.bar {
            b.set_message(label);
        }
        let engine = Engine::load(self.gpu, self.ckpt, options, self.model_options)?;
        let cfg = engine.config();
        let mut ep = engine.start_episode(&self.source.first_ids(cfg)?)?;
        let mut m = Measured::new(ep.memory(), engine.load_times());
        for i in 0..self.warmup + self.calls {
            let inputs = self.source.call(cfg, self.scene, i)?;
            let chunk = ep.step(&inputs.observation())?;
            self.tick();
            m.note(&chunk, &ep, i >= self.warmup)?;
        }
        m.memory = ep.memory();
        Ok(m)
    }

    /// One call more on the bar.
    pub fn tick(&self) {
        if let Some(b) = &self.bar {
            b.inc(1);
        }
    }
}

impl Measured {
    /// Nothing measured yet.
    pub fn new(memory: MemoryReport, load: LoadTimes) -> Self {
        Measured {
            slow: Vec::new(),
            fast: Vec::new(),
            read: Default::default(),
            view: Default::default(),
            memory,
            load,
            first_slow: None,
            first_fast: None,
        }
    }

    /// A call of `ep`: the first of its kind always, its latency, history
    /// and views when `measured` (after the warm-up).
    pub fn note(&mut self, chunk: &ActionChunk, ep: &Episode<'_>, measured: bool) -> Res<()> {
        let first = match chunk.kind {
            CallKind::Slow => &mut self.first_slow,
            CallKind::Fast => &mut self.first_fast,
        };
        first.get_or_insert(chunk.latency.as_secs_f64());
        if !measured {
            return Ok(());
        }
        let views = ep.last_views()?;
        let read = history_read(chunk.kind, &views);
        for g in 0..3 {
            if let Some(n) = read[g] {
                self.read[g].push(n as f64);
                self.view[g].push(views[g].len() as f64);
            }
        }
        match chunk.kind {
            CallKind::Slow => self.slow.push(chunk.latency.as_secs_f64()),
            CallKind::Fast => self.fast.push(chunk.latency.as_secs_f64()),
        }
        Ok(())
    }
}

pub fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Everything the bench measured, for its tables, its JSON and its plot.
pub struct Results {
    pub cfg: ModelConfig,
    /// The default options at the model's sizes: the schedule every run keeps.
    pub schedule: Resolved,
    pub warmup: usize,
    pub calls: usize,
    pub modes: Vec<(Mode, Measured)>,
    pub sweep: Vec<(f64, Measured)>,
    pub dual: DualRate,
}

/// The modes `--mode` names, in the bench's order (all three by default).
pub fn chosen_modes(names: &[String]) -> Res<Vec<Mode>> {
    let all = [Mode::SingleFrame, Mode::FullKv, Mode::D2vla];
    if names.is_empty() {
        return Ok(all.to_vec());
    }
    let picked = names
        .iter()
        .map(|n| Ok(Mode::from_name(n)?))
        .collect::<Res<Vec<Mode>>>()?;
    Ok(all.into_iter().filter(|m| picked.contains(m)).collect())
}

/// The dual rate's two ratios from one run's modes (`None` where a mode
/// they need was not timed): the mean d2vla call over the schedule's mix
/// (one slow call and `V/E − 1` fast ones per `V`) per single-frame call
/// (medians), and d2vla's fast call per its FLOP share of a slow call.
pub struct DualRate {
    /// Calls per slow period, `V/E`.
    pub calls_per_period: usize,
    pub mean_d2vla_s: Option<f64>,
    pub single_frame_s: Option<f64>,
    pub mean_vs_single_frame: Option<f64>,
    /// The same ratio in analytical GFLOP (the mean views'): what the time
    /// ratio would be if every pass ran at one FLOP rate, so the floor of
    /// `mean_vs_single_frame` unless a pass runs faster than the others.
    pub mean_vs_single_frame_flop: Option<f64>,
    pub fast_per_flop_share: Option<f64>,
}

impl DualRate {
    /// Targets (issue 13, goal 6: at `mid` on lavapipe).
    pub const MEAN_TARGET: f64 = 0.6;
    pub const FAST_TARGET: f64 = 1.2;

    pub fn new(
        modes: &[(Mode, Measured)],
        cfg: &ModelConfig,
        e: usize,
        v: usize,
        steps: usize,
    ) -> Self {
        let of = |mode: Mode| modes.iter().find(|(m, _)| *m == mode).map(|(_, m)| m);
        let k = (v / e).max(1);
        let d2vla = of(Mode::D2vla);
        // One slow and k − 1 fast calls, averaged.
        let mean_call = |slow: Option<f64>, fast: Option<f64>| {
            let fast = if k > 1 { fast? } else { 0.0 };
            Some((slow? + (k - 1) as f64 * fast) / k as f64)
        };
        let mean_d2vla_s = d2vla.and_then(|m| mean_call(median(&m.slow), median(&m.fast)));
        let single = of(Mode::SingleFrame);
        let single_frame_s = single.and_then(|m| median(&m.slow));
        let mean_d2vla_gflop = d2vla.and_then(|m| {
            let (gs, gf) = m.gflop(cfg, steps);
            mean_call(gs, gf)
        });
        let single_frame_gflop = single.and_then(|m| m.gflop(cfg, steps).0);
        DualRate {
            calls_per_period: k,
            mean_d2vla_s,
            single_frame_s,
            mean_vs_single_frame: mean_d2vla_s.zip(single_frame_s).map(|(a, b)| a / b),
            mean_vs_single_frame_flop: mean_d2vla_gflop.zip(single_frame_gflop).map(|(a, b)| a / b),
            fast_per_flop_share: d2vla.and_then(|m| m.fast_per_flop_share(cfg, steps)),
        }
    }
}
