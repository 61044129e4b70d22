//! `d2vla bench`: the paper's comparison on this adapter. One model on the
//! device, one episode per run (the engine's options set per run): the three
//! modes at the same sizes (`--mode` picks some), then the retention ratio
//! swept 1.0 … 0.3 in d2vla mode (all consumers; `--no-sweep` skips it).
//! Each run first fills the slow memory (`--warmup` calls), then measures
//! `--calls` calls: median latency by kind, the history tokens each consumer
//! read (mean per call), the analytical GFLOP of the mean call (SPEC §8) and
//! GPU memory by component. Each run also reports its engine's load time
//! (upload and warm-up) and its episode's first slow and fast call against
//! the medians; and from the same run the dual rate's two ratios: the mean
//! d2vla call over the schedule's mix (one slow and V/E − 1 fast calls) per
//! single-frame call (with the same ratio in analytical GFLOP beside it), and
//! a fast call's time per its FLOP share of a slow call's.

use std::io::IsTerminal;
use std::path::PathBuf;

use d2vla::engine::model::plan::{flops, Plan, PlanOptions};
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{
    CallKind, Checkpoint, Engine, EngineOptions, LoadTimes, MemoryReport, Mode, ModelConfig,
    PerConsumer,
};
use d2vla::kernels::Gpu;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;

use crate::demo::Scene;
use crate::inputs::{InputArgs, Source};
use crate::{
    adapter_line, checkpoint_or_cached, fail, fmt_bytes, fmt_ms, history_read, median, open_gpu,
    Res,
};

pub struct Args {
    pub preset: String,
    pub checkpoint: Option<PathBuf>,
    pub calls: usize,
    pub warmup: Option<usize>,
    pub backend: Option<String>,
    pub json: bool,
    pub plot: Option<PathBuf>,
    /// Mode names to time (empty: all three).
    pub modes: Vec<String>,
    pub no_sweep: bool,
    pub inputs: InputArgs,
}

/// The ratios of the sweep.
const RATIOS: [f64; 8] = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3];

/// One run's measurements.
struct Measured {
    slow: Vec<f64>,
    fast: Vec<f64>,
    /// History tokens read per call by consumer (p, s on slow calls, f on fast ones).
    read: [Vec<f64>; 3],
    /// View lengths (current block included) per consumer, for the FLOPs.
    view: [Vec<f64>; 3],
    memory: MemoryReport,
    /// The engine's load: upload, and warm-up where it ran.
    load: LoadTimes,
    /// The episode's first slow and first fast call (warm-up calls included), seconds.
    first_slow: Option<f64>,
    first_fast: Option<f64>,
}

impl Measured {
    /// Mean history tokens consumer `g` read per call it ran in (a mean,
    /// not a median: half the fast calls read no fast history at all).
    fn read_mean(&self, g: usize) -> Option<f64> {
        mean(&self.read[g])
    }
    /// A fast call's time per its FLOP share of a slow call:
    /// `(fast_ms / slow_ms) / (fast_GFLOP / slow_GFLOP)`, medians and the
    /// mean views' GFLOP.
    fn fast_per_flop_share(&self, cfg: &ModelConfig, steps: usize) -> Option<f64> {
        let (gs, gf) = self.gflop(cfg, steps);
        let (ts, tf) = (median(&self.slow)?, median(&self.fast)?);
        Some((tf / ts) / (gf? / gs?))
    }
    /// The first call of a kind per that kind's median.
    fn first_vs_median(&self, kind: CallKind) -> Option<f64> {
        match kind {
            CallKind::Slow => Some(self.first_slow? / median(&self.slow)?),
            CallKind::Fast => Some(self.first_fast? / median(&self.fast)?),
        }
    }
    /// Analytical GFLOP of a slow and a fast call at the mean views.
    fn gflop(&self, cfg: &ModelConfig, steps: usize) -> (Option<f64>, Option<f64>) {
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
fn progress(total: u64) -> Option<ProgressBar> {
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

/// One run: an engine running `options` on the checkpoint's model (loaded
/// and checked by `Engine::load`; the previous run's engine is gone by
/// then, so one copy of the weights is on the device), `warmup` calls, then
/// `calls` measured ones.
#[allow(clippy::too_many_arguments)]
fn measure(
    gpu: &Gpu,
    ckpt: &Checkpoint,
    options: &EngineOptions,
    scene: &Scene,
    source: &Source,
    warmup: usize,
    calls: usize,
    bar: Option<&ProgressBar>,
) -> Res<Measured> {
    let engine = Engine::load(gpu, ckpt, options, ModelOptions::default())?;
    let cfg = engine.config();
    let mut ep = engine.start_episode(&source.first_ids(cfg)?)?;
    let mut m = Measured {
        slow: Vec::new(),
        fast: Vec::new(),
        read: Default::default(),
        view: Default::default(),
        memory: ep.memory(),
        load: engine.load_times(),
        first_slow: None,
        first_fast: None,
    };
    for i in 0..warmup + calls {
        let inputs = source.call(cfg, scene, i)?;
        let chunk = ep.step(&inputs.observation())?;
        if let Some(b) = bar {
            b.inc(1);
        }
        let first = match chunk.kind {
            CallKind::Slow => &mut m.first_slow,
            CallKind::Fast => &mut m.first_fast,
        };
        first.get_or_insert(chunk.latency.as_secs_f64());
        if i < warmup {
            continue;
        }
        let views = ep.last_views()?;
        let read = history_read(chunk.kind, &views);
        for g in 0..3 {
            if let Some(n) = read[g] {
                m.read[g].push(n as f64);
                m.view[g].push(views[g].len() as f64);
            }
        }
        match chunk.kind {
            CallKind::Slow => m.slow.push(chunk.latency.as_secs_f64()),
            CallKind::Fast => m.fast.push(chunk.latency.as_secs_f64()),
        }
    }
    m.memory = ep.memory();
    Ok(m)
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn opt_json(v: Option<f64>) -> serde_json::Value {
    v.map_or(serde_json::Value::Null, |x| json!(x))
}

fn memory_json(m: &MemoryReport) -> serde_json::Value {
    json!({"weights": m.weights, "slow_memory": m.slow_memory, "fast_memory": m.fast_memory,
           "scores": m.scores, "scratch": m.scratch, "total": m.total()})
}

fn fmt_read(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.1}"))
}

fn fmt_gflop(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.4}"))
}

fn fmt_ratio(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.2}"))
}

fn fmt_s(d: Option<std::time::Duration>) -> String {
    d.map_or("-".to_string(), |d| format!("{:.2} s", d.as_secs_f64()))
}

/// The modes `--mode` names, in the bench's order (all three by default).
fn chosen_modes(names: &[String]) -> Res<Vec<Mode>> {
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
struct DualRate {
    /// Calls per slow period, `V/E`.
    calls_per_period: usize,
    mean_d2vla_s: Option<f64>,
    single_frame_s: Option<f64>,
    mean_vs_single_frame: Option<f64>,
    /// The same ratio in analytical GFLOP (the mean views'): what the time
    /// ratio would be if every pass ran at one FLOP rate, so the floor of
    /// `mean_vs_single_frame` unless a pass runs faster than the others.
    mean_vs_single_frame_flop: Option<f64>,
    fast_per_flop_share: Option<f64>,
}

impl DualRate {
    /// Targets (issue 13, goal 6: at `mid` on lavapipe).
    const MEAN_TARGET: f64 = 0.6;
    const FAST_TARGET: f64 = 1.2;

    fn new(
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

pub fn run(args: &Args) -> Res<()> {
    if args.calls == 0 {
        return fail("--calls must be at least 1");
    }
    let gpu = open_gpu(args.backend.as_deref())?;
    // Decide before writing 7 GB: pi05 is for hardware GPUs.
    let wanted = match &args.checkpoint {
        Some(p) => d2vla::engine::Checkpoint::open(p, None)?.config().clone(),
        None => ModelConfig::preset(&args.preset)?,
    };
    if wanted == ModelConfig::pi05() && gpu.is_software() {
        return fail(format!(
            "bench at pi05 needs a hardware GPU: {} is a software adapter, where one pi05 call takes minutes \
             and the model needs ~7 GB; run `d2vla bench --preset tiny` here, or pick a hardware adapter \
             (--backend, WGPU_ADAPTER_NAME)",
            adapter_line(&gpu)
        ));
    }
    let plan_opts = PlanOptions::default();
    Plan::new(&wanted, &plan_opts)?.check(&wanted, &plan_opts, gpu.limits())?;
    let ckpt = checkpoint_or_cached(args.checkpoint.as_deref(), &args.preset)?;
    let cfg = ckpt.config().clone();
    let defaults = EngineOptions::default().resolve(&cfg)?;
    let warmup = args
        .warmup
        .unwrap_or((defaults.n_slow - 1) * defaults.v / defaults.e);
    let scene = Scene::new(&cfg);
    let source = args.inputs.source(&cfg)?;
    if !args.json {
        println!("{}", source.describe());
    }
    let chosen = chosen_modes(&args.modes)?;
    let ratios: &[f64] = if args.no_sweep { &[] } else { &RATIOS };
    let per_run = (warmup + args.calls) as u64;
    let bar = progress(per_run * (chosen.len() + ratios.len()) as u64);

    let mut modes = Vec::new();
    for mode in chosen {
        if let Some(b) = &bar {
            b.set_message(format!("mode {}", mode.name()));
        }
        let options = EngineOptions {
            mode,
            ..Default::default()
        };
        modes.push((
            mode,
            measure(
                &gpu,
                &ckpt,
                &options,
                &scene,
                &source,
                warmup,
                args.calls,
                bar.as_ref(),
            )?,
        ));
    }
    let mut sweep = Vec::new();
    for &r in ratios {
        if let Some(b) = &bar {
            b.set_message(format!("d2vla at ratio {r:.1}"));
        }
        let options = EngineOptions {
            ratio: PerConsumer::all(r),
            ..Default::default()
        };
        sweep.push((
            r,
            measure(
                &gpu,
                &ckpt,
                &options,
                &scene,
                &source,
                warmup,
                args.calls,
                bar.as_ref(),
            )?,
        ));
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let steps = defaults.steps;
    let dual = DualRate::new(&modes, &cfg, defaults.e, defaults.v, steps);
    let adapter = adapter_line(&gpu);
    let preset = ModelConfig::PRESETS
        .iter()
        .find(|name| ModelConfig::preset(name).is_ok_and(|p| p == cfg))
        .map_or_else(|| "custom".to_string(), |name| name.to_string());

    if args.json {
        let doc = json!({
            "adapter": {"name": gpu.info().name, "backend": format!("{:?}", gpu.info().backend), "software": gpu.is_software()},
            "preset": preset,
            "checkpoint": ckpt.path().display().to_string(),
            "schedule": {"E": defaults.e, "V": defaults.v, "n_slow": defaults.n_slow, "n_fast": defaults.n_fast, "steps": steps},
            "warmup_calls": warmup,
            "measured_calls": args.calls,
            "modes": modes.iter().map(|(mode, m)| {
                let (gs, gf) = m.gflop(&cfg, steps);
                json!({
                    "mode": mode.name(),
                    "slow": {"calls": m.slow.len(), "median_s": opt_json(median(&m.slow)), "latencies_s": m.slow, "gflop": opt_json(gs)},
                    "fast": {"calls": m.fast.len(), "median_s": opt_json(median(&m.fast)), "latencies_s": m.fast, "gflop": opt_json(gf)},
                    "history_read_mean": {"p": opt_json(m.read_mean(0)), "s": opt_json(m.read_mean(1)), "f": opt_json(m.read_mean(2))},
                    "memory_bytes": memory_json(&m.memory),
                    "load_s": {"upload": m.load.upload.as_secs_f64(), "warm_up": opt_json(m.load.warm_up.map(|d| d.as_secs_f64())), "total": m.load.total().as_secs_f64()},
                    "first_call": {
                        "slow_s": opt_json(m.first_slow), "slow_vs_median": opt_json(m.first_vs_median(CallKind::Slow)),
                        "fast_s": opt_json(m.first_fast), "fast_vs_median": opt_json(m.first_vs_median(CallKind::Fast)),
                    },
                    "fast_per_flop_share": opt_json(m.fast_per_flop_share(&cfg, steps)),
                })
            }).collect::<Vec<_>>(),
            "dual_rate": {
                "calls_per_period": dual.calls_per_period,
                "mean_d2vla_call_s": opt_json(dual.mean_d2vla_s),
                "single_frame_call_s": opt_json(dual.single_frame_s),
                "mean_d2vla_vs_single_frame": opt_json(dual.mean_vs_single_frame),
                "mean_d2vla_vs_single_frame_target": DualRate::MEAN_TARGET,
                "mean_d2vla_vs_single_frame_gflop": opt_json(dual.mean_vs_single_frame_flop),
                "fast_per_flop_share": opt_json(dual.fast_per_flop_share),
                "fast_per_flop_share_target": DualRate::FAST_TARGET,
            },
            "sweep": sweep.iter().map(|(r, m)| json!({
                "ratio": r,
                "slow_median_s": opt_json(median(&m.slow)),
                "fast_median_s": opt_json(median(&m.fast)),
                "history_read_mean": {"p": opt_json(m.read_mean(0)), "s": opt_json(m.read_mean(1)), "f": opt_json(m.read_mean(2))},
            })).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("d2vla bench on {adapter}: preset {preset}, E = {}, V = {}, N_slow = {}, N_fast = {}, {steps} Euler steps", defaults.e, defaults.v, defaults.n_slow, defaults.n_fast);
        println!("each run: {warmup} calls to fill the memories, then {} measured calls; latency: median per kind; history p/s/f: tokens read from earlier blocks, mean per call\n", args.calls);
        println!(
            "{:<13} {:>10} {:>10} {:>10} {:>10}  {:>17}  {:>10}",
            "mode", "slow", "fast", "GFLOP slow", "GFLOP fast", "history p/s/f", "GPU memory"
        );
        for (mode, m) in &modes {
            let (gs, gf) = m.gflop(&cfg, steps);
            let hist = format!(
                "{}/{}/{}",
                fmt_read(m.read_mean(0)),
                fmt_read(m.read_mean(1)),
                fmt_read(m.read_mean(2))
            );
            println!(
                "{:<13} {:>10} {:>10} {:>10} {:>10}  {:>17}  {:>10}",
                mode.name(),
                fmt_ms(median(&m.slow)),
                fmt_ms(median(&m.fast)),
                fmt_gflop(gs),
                fmt_gflop(gf),
                hist,
                fmt_bytes(m.memory.total())
            );
        }
        println!("\nGPU memory by component");
        println!(
            "{:<13} {:>11} {:>11} {:>11} {:>11} {:>11}",
            "mode", "weights", "slow mem", "fast mem", "scores", "scratch"
        );
        for (mode, m) in &modes {
            let r = &m.memory;
            println!(
                "{:<13} {:>11} {:>11} {:>11} {:>11} {:>11}",
                mode.name(),
                fmt_bytes(r.weights),
                fmt_bytes(r.slow_memory),
                fmt_bytes(r.fast_memory),
                fmt_bytes(r.scores),
                fmt_bytes(r.scratch)
            );
        }
        println!("\nload and first calls (the first call of each kind of the episode, warm-up calls included, per the kind's median)");
        println!(
            "{:<13} {:>9} {:>9} {:>11} {:>6} {:>11} {:>6}",
            "mode", "upload", "warm-up", "first slow", "×", "first fast", "×"
        );
        for (mode, m) in &modes {
            println!(
                "{:<13} {:>9} {:>9} {:>11} {:>6} {:>11} {:>6}",
                mode.name(),
                fmt_s(Some(m.load.upload)),
                fmt_s(m.load.warm_up),
                fmt_ms(m.first_slow),
                fmt_ratio(m.first_vs_median(CallKind::Slow)),
                fmt_ms(m.first_fast),
                fmt_ratio(m.first_vs_median(CallKind::Fast)),
            );
        }
        let k = dual.calls_per_period;
        println!("\ndual rate (medians of this run)");
        println!(
            "  mean d2vla call (1 slow + {} fast per V) / single-frame call: {} / {} = {} (target ≤ {})",
            k - 1,
            fmt_ms(dual.mean_d2vla_s),
            fmt_ms(dual.single_frame_s),
            fmt_ratio(dual.mean_vs_single_frame),
            DualRate::MEAN_TARGET
        );
        println!(
            "    in analytical GFLOP (the ratio if every pass ran at one FLOP rate): {}",
            fmt_ratio(dual.mean_vs_single_frame_flop)
        );
        println!(
            "  d2vla fast call / its FLOP share of a slow call, (fast/slow time) / (fast/slow GFLOP): {} (target ≤ {})",
            fmt_ratio(dual.fast_per_flop_share),
            DualRate::FAST_TARGET
        );
        let total_read = |m: &Measured| (0..3).map(|g| m.read_mean(g).unwrap_or(0.0)).sum::<f64>();
        let full = sweep.first().map(|(_, m)| total_read(m)).unwrap_or(0.0);
        if !sweep.is_empty() {
            println!("\nretention ratio sweep (d2vla, every consumer)");
            println!(
                "{:>5} {:>10} {:>10}  {:>17} {:>9}",
                "ratio", "slow", "fast", "history p/s/f", "vs 1.0"
            );
            for (r, m) in &sweep {
                let hist = format!(
                    "{}/{}/{}",
                    fmt_read(m.read_mean(0)),
                    fmt_read(m.read_mean(1)),
                    fmt_read(m.read_mean(2))
                );
                let rel = if full > 0.0 {
                    format!("{:.2}", total_read(m) / full)
                } else {
                    "-".into()
                };
                println!(
                    "{r:>5.1} {:>10} {:>10}  {:>17} {:>9}",
                    fmt_ms(median(&m.slow)),
                    fmt_ms(median(&m.fast)),
                    hist,
                    rel
                );
            }
        }
    }
    if let Some(path) = &args.plot {
        let svg = plot(&adapter, &preset, &modes, &sweep);
        std::fs::write(path, svg)
            .map_err(|e| crate::Failure(format!("writing {}: {e}", path.display())))?;
        if !args.json {
            println!("\nwrote {}", path.display());
        }
    }
    Ok(())
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A hand-written SVG: on the left slow and fast latency against the ratio,
/// on the right slow and fast bars per mode.
fn plot(
    adapter: &str,
    preset: &str,
    modes: &[(Mode, Measured)],
    sweep: &[(f64, Measured)],
) -> String {
    const W: f64 = 900.0;
    const H: f64 = 400.0;
    const SLOW: &str = "#1f77b4";
    const FAST: &str = "#ff7f0e";
    let ms = |v: &[f64]| median(v).map(|s| s * 1e3);
    let all: Vec<f64> = sweep
        .iter()
        .map(|(_, m)| m)
        .chain(modes.iter().map(|(_, m)| m))
        .flat_map(|m| [ms(&m.slow), ms(&m.fast)])
        .flatten()
        .collect();
    let ymax = nice_ceiling(all.iter().copied().fold(0.0, f64::max).max(1e-3));
    let mut s = String::new();
    s.push_str(&format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" font-family=\"sans-serif\" font-size=\"12\">\n"
    ));
    s.push_str("<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n");
    s.push_str(&format!(
        "<text x=\"{}\" y=\"22\" text-anchor=\"middle\" font-size=\"15\">d2vla bench, {} on {}</text>\n",
        W / 2.0,
        xml_escape(preset),
        xml_escape(adapter)
    ));
    // Panel geometry: left (sweep) and right (modes).
    let (top, bottom) = (50.0, H - 60.0);
    let y_of = |v: f64| bottom - (v / ymax) * (bottom - top);
    let axes = |s: &mut String, x0: f64, x1: f64, title: &str, xlabel: &str| {
        s.push_str(&format!(
            "<line x1=\"{x0}\" y1=\"{bottom}\" x2=\"{x1}\" y2=\"{bottom}\" stroke=\"black\"/>\n"
        ));
        s.push_str(&format!(
            "<line x1=\"{x0}\" y1=\"{top}\" x2=\"{x0}\" y2=\"{bottom}\" stroke=\"black\"/>\n"
        ));
        for k in 0..=4 {
            let v = ymax * k as f64 / 4.0;
            let y = y_of(v);
            s.push_str(&format!(
                "<line x1=\"{x0}\" y1=\"{y:.1}\" x2=\"{x1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
                x0 - 6.0,
                y + 4.0,
                trim(v)
            ));
        }
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"13\">{}</text>\n",
            (x0 + x1) / 2.0,
            top - 12.0,
            xml_escape(title)
        ));
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n",
            (x0 + x1) / 2.0,
            bottom + 36.0,
            xml_escape(xlabel)
        ));
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" transform=\"rotate(-90 {:.1} {:.1})\">median latency (ms)</text>\n",
            x0 - 45.0,
            (top + bottom) / 2.0,
            x0 - 45.0,
            (top + bottom) / 2.0
        ));
    };

    // Left: latency against ratio (1.0 on the right, as the sweep reads).
    let (lx0, lx1) = (80.0, 440.0);
    axes(
        &mut s,
        lx0,
        lx1,
        "latency against retention ratio (d2vla)",
        "retention ratio (every consumer)",
    );
    let x_of = |r: f64| lx0 + 20.0 + (r - 0.3) / 0.7 * (lx1 - lx0 - 40.0);
    for r in RATIOS {
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{r:.1}</text>\n",
            x_of(r),
            bottom + 16.0
        ));
    }
    for (pick, colour, label) in [(0usize, SLOW, "slow"), (1, FAST, "fast")] {
        let pts: Vec<(f64, f64)> = sweep
            .iter()
            .filter_map(|(r, m)| {
                ms(if pick == 0 { &m.slow } else { &m.fast }).map(|v| (x_of(*r), y_of(v)))
            })
            .collect();
        if pts.is_empty() {
            continue;
        }
        let line: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
        s.push_str(&format!(
            "<polyline points=\"{}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\"/>\n",
            line.join(" ")
        ));
        for (x, y) in &pts {
            s.push_str(&format!(
                "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3.5\" fill=\"{colour}\"/>\n"
            ));
        }
        let ly = top + 8.0 + 16.0 * pick as f64;
        s.push_str(&format!(
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"12\" height=\"10\" fill=\"{colour}\"/><text x=\"{:.1}\" y=\"{:.1}\">{label} calls</text>\n",
            lx0 + 12.0,
            ly - 9.0,
            lx0 + 30.0,
            ly
        ));
    }

    // Right: slow/fast bars per mode.
    let (rx0, rx1) = (540.0, 870.0);
    axes(&mut s, rx0, rx1, "slow and fast calls per mode", "mode");
    let group = (rx1 - rx0) / modes.len().max(1) as f64;
    for (i, (mode, m)) in modes.iter().enumerate() {
        let gx = rx0 + group * i as f64;
        for (j, (v, colour)) in [(ms(&m.slow), SLOW), (ms(&m.fast), FAST)]
            .into_iter()
            .enumerate()
        {
            let x = gx + group * 0.15 + j as f64 * group * 0.35;
            match v {
                Some(v) => {
                    let y = y_of(v);
                    s.push_str(&format!(
                        "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{colour}\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">{}</text>\n",
                        group * 0.33,
                        bottom - y,
                        x + group * 0.165,
                        y - 3.0,
                        trim(v)
                    ));
                }
                None => s.push_str(&format!(
                    "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">no fast calls</text>\n",
                    x + group * 0.165,
                    bottom - 4.0
                )),
            }
        }
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n",
            gx + group / 2.0,
            bottom + 16.0,
            mode.name()
        ));
    }
    s.push_str("</svg>\n");
    s
}

/// A round axis top above `v`: 1, 2 or 5 times a power of ten.
fn nice_ceiling(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * p)
        .find(|&c| c >= v)
        .unwrap_or(10.0 * p)
}

fn trim(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}
