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
//! a fast call's time per its FLOP share of a slow call's. Then the guided
//! solve of real-time chunking (SPEC §10) timed next to the plain one in one
//! run (`rtc.rs`; `--no-rtc` skips it): the guided/plain ratio per kind,
//! with GFLOP/s. `--config` times any sizes (a random checkpoint of them).

mod measure;
mod plot;
mod report;
mod rtc;

use std::path::PathBuf;

use d2vla::engine::model::plan::{Plan, PlanOptions};
use d2vla::engine::{
    init_checkpoint, Checkpoint, EngineOptions, ModelConfig, PerConsumer, StoreDType,
};
use d2vla::kernels::{DType, Gpu};

use crate::cli::adapter::{adapter_line, open_gpu};
use crate::cli::checkpoints::{checkpoint_or_cached, CACHED_SEED};
use crate::cli::failure::{fail, Failure, Res};
use crate::cli::flags::MODES;
use crate::cli::inputs::InputArgs;
use crate::cli::scene::Scene;
use measure::{chosen_modes, progress, DualRate, Results, Runner, RATIOS};
use rtc::RtcMeasured;

// No doc comment: the subcommand's help is the `Bench` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// Model preset (pi05 needs a hardware GPU).
    #[arg(long, default_value = "tiny", value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: String,
    /// Checkpoint to run instead of the preset's cached random one (its config decides the sizes).
    #[arg(long, conflicts_with = "config")]
    pub checkpoint: Option<PathBuf>,
    /// A config record (JSON, as `d2vla init --config` takes) instead of a preset: a random
    /// checkpoint of those sizes (seed 0) is written to the temp dir and timed.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Measured calls per run, after the memories have filled.
    #[arg(long, default_value_t = 12)]
    pub calls: usize,
    /// Calls before measuring [default: enough to fill the slow memory, (N_slow − 1)·V/E].
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    pub backend: Option<String>,
    /// Print one JSON document instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Also write an SVG: latency against ratio, slow/fast bars per mode.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Time only these modes (repeat the flag or give a comma list) [default: all three].
    #[arg(long = "mode", value_delimiter = ',', value_parser = clap::builder::PossibleValuesParser::new(MODES))]
    pub modes: Vec<String>,
    /// Skip the retention ratio sweep.
    #[arg(long)]
    pub no_sweep: bool,
    /// Skip the real-time chunking run (the guided solve timed next to the plain one).
    #[arg(long)]
    pub no_rtc: bool,
    /// Also run real-time chunking at these sizes (config records, as --config; a random
    /// checkpoint of each), in the same run: `--rtc-config ../shared/bench/openpi-tiny.config.json`
    /// prints the guided/plain ratio at the preset and at openpi's tiny config together.
    #[arg(long, value_name = "CONFIG", conflicts_with = "no_rtc")]
    pub rtc_config: Vec<PathBuf>,
    /// How the GPU holds matmul weights: bf16 (default; a quantized checkpoint as it is), f32,
    /// or int8 / int4 (SPEC §11: quantized at load, or the checkpoint's own).
    #[arg(long, value_enum)]
    pub weights: Option<crate::cli::flags::Weights>,
    #[command(flatten)]
    pub inputs: InputArgs,
}

impl Args {
    /// `--warmup`, else enough calls to fill the slow memory.
    fn warmup_for(&self, schedule: &d2vla::engine::options::Resolved) -> usize {
        self.warmup
            .unwrap_or((schedule.n_slow - 1) * schedule.v / schedule.e)
    }

    /// How the GPU holds matmul weights (`--weights`, bf16 by default).
    fn model_options(&self) -> d2vla::engine::model::ModelOptions {
        d2vla::engine::model::ModelOptions {
            matmul_dtype: self.weights.map_or(DType::BF16, |w| w.matmul_dtype()),
            fuse_norms: None,
        }
    }
}

pub fn run(args: &Args) -> Res<()> {
    if args.calls == 0 {
        return fail("--calls must be at least 1");
    }
    let gpu = open_gpu(args.backend.as_deref())?;
    check_model_fits(args, &gpu)?;
    let ckpt = match &args.config {
        Some(path) => config_checkpoint(path, "--config")?,
        None => checkpoint_or_cached(args.checkpoint.as_deref(), &args.preset)?,
    };
    // `--rtc-config`'s records, read and checked before any run.
    let rtc_ckpts = args
        .rtc_config
        .iter()
        .map(|path| {
            let ckpt = config_checkpoint(path, "--rtc-config")?;
            let (cfg, opts) = (ckpt.config(), PlanOptions::default());
            Plan::new(cfg, &opts)?.check(cfg, &opts, gpu.limits())?;
            Ok((path, ckpt))
        })
        .collect::<Res<Vec<_>>>()?;
    let (results, rtc) = measure_all(args, &gpu, &ckpt)?;
    let more = rtc_configs(args, &gpu, &rtc_ckpts)?;
    let adapter = adapter_line(&gpu);
    let preset = preset_name(&results.cfg);
    if args.json {
        report::print_json(
            &gpu,
            &preset,
            &ckpt.path().display().to_string(),
            &results,
            rtc.as_ref(),
            &more,
        )?;
    } else {
        report::print_tables(&adapter, &preset, &results, rtc.as_ref());
        for r in &more {
            report::print_rtc_at(r);
        }
    }
    if let Some(path) = &args.plot {
        let svg = plot::plot(&adapter, &preset, &results.modes, &results.sweep);
        std::fs::write(path, svg)
            .map_err(|e| Failure(format!("writing {}: {e}", path.display())))?;
        if !args.json {
            println!("\nwrote {}", path.display());
        }
    }
    Ok(())
}

/// Refuses pi05 on a software adapter before writing 7 GB, and a model
/// whose plan does not fit the adapter's limits.
fn check_model_fits(args: &Args, gpu: &Gpu) -> Res<()> {
    let wanted = match (&args.config, &args.checkpoint) {
        (Some(path), _) => read_config(path, "--config")?,
        (None, Some(p)) => Checkpoint::open(p, None)?.config().clone(),
        (None, None) => ModelConfig::preset(&args.preset)?,
    };
    if wanted == ModelConfig::pi05() && gpu.is_software() {
        return fail(format!(
            "bench at pi05 needs a hardware GPU: {} is a software adapter, where one pi05 call takes minutes \
             and the model needs ~7 GB; run `d2vla bench --preset tiny` here, or pick a hardware adapter \
             (--backend, WGPU_ADAPTER_NAME)",
            adapter_line(gpu)
        ));
    }
    let plan_opts = PlanOptions::default();
    Plan::new(&wanted, &plan_opts)?.check(&wanted, &plan_opts, gpu.limits())?;
    Ok(())
}

/// Every run: the modes `--mode` picks, then the ratio sweep (unless
/// `--no-sweep`), then the real-time chunking run (unless `--no-rtc`), each
/// filling the memories before it measures.
fn measure_all(args: &Args, gpu: &Gpu, ckpt: &Checkpoint) -> Res<(Results, Option<RtcMeasured>)> {
    let cfg = ckpt.config().clone();
    let schedule = EngineOptions::default().resolve(&cfg)?;
    let warmup = args.warmup_for(&schedule);
    let scene = Scene::new(&cfg);
    let source = args.inputs.source(&cfg)?;
    if !args.json {
        println!("{}", source.describe());
    }
    let chosen = chosen_modes(&args.modes)?;
    let ratios: &[f64] = if args.no_sweep { &[] } else { &RATIOS };
    let per_run = (warmup + args.calls) as u64;
    let rtc_calls = match args.no_rtc {
        true => 0,
        false => 2 * (rtc::rtc_warmup(warmup, schedule.e) + args.calls) as u64,
    };
    let runner = Runner {
        gpu,
        ckpt,
        scene: &scene,
        source: &source,
        warmup,
        calls: args.calls,
        bar: progress(per_run * (chosen.len() + ratios.len()) as u64 + rtc_calls),
        model_options: args.model_options(),
    };
    let mut modes = Vec::new();
    for mode in chosen {
        let options = EngineOptions {
            mode,
            ..Default::default()
        };
        let label = format!("mode {}", mode.name());
        modes.push((mode, runner.measure(label, &options)?));
    }
    let mut sweep = Vec::new();
    for &r in ratios {
        let options = EngineOptions {
            ratio: PerConsumer::all(r),
            ..Default::default()
        };
        let label = format!("d2vla at ratio {r:.1}");
        sweep.push((r, runner.measure(label, &options)?));
    }
    let rtc = match args.no_rtc {
        true => None,
        false => Some(runner.measure_rtc(&EngineOptions::default())?),
    };
    if let Some(b) = runner.bar {
        b.finish_and_clear();
    }
    let dual = DualRate::new(&modes, &cfg, schedule.e, schedule.v, schedule.steps);
    let results = Results {
        cfg,
        schedule,
        warmup,
        calls: args.calls,
        modes,
        sweep,
        dual,
    };
    Ok((results, rtc))
}

/// `--rtc-config`: the real-time chunking run at each config, after the
/// main runs (one model on the device at a time).
fn rtc_configs(args: &Args, gpu: &Gpu, ckpts: &[(&PathBuf, Checkpoint)]) -> Res<Vec<rtc::RtcAt>> {
    let mut out = Vec::new();
    for (path, ckpt) in ckpts {
        let cfg = ckpt.config().clone();
        let schedule = EngineOptions::default().resolve(&cfg)?;
        let warmup = args.warmup_for(&schedule);
        let scene = Scene::new(&cfg);
        let source = args.inputs.source(&cfg)?;
        let runner = Runner {
            gpu,
            ckpt,
            scene: &scene,
            source: &source,
            warmup,
            calls: args.calls,
            bar: None,
            model_options: args.model_options(),
        };
        let measured = runner.measure_rtc(&EngineOptions::default())?;
        out.push(rtc::RtcAt {
            config: path.display().to_string(),
            preset: preset_name(&cfg),
            steps: schedule.steps,
            cfg,
            measured,
        });
    }
    Ok(out)
}

/// A config record's sizes; `flag` names it in an error.
fn read_config(path: &std::path::Path, flag: &str) -> Res<ModelConfig> {
    let json = std::fs::read_to_string(path)
        .map_err(|e| Failure(format!("{flag} {}: {e}", path.display())))?;
    ModelConfig::from_json(&json).map_err(|e| Failure(format!("{flag} {}: {e}", path.display())))
}

/// `--config`: a random checkpoint of its sizes (seed 0, f32) in the temp
/// dir, reused while it holds the same config.
fn config_checkpoint(path: &std::path::Path, flag: &str) -> Res<Checkpoint> {
    let cfg = read_config(path, flag)?;
    let stem = path
        .file_stem()
        .map_or("config".into(), |s| s.to_string_lossy().to_string());
    let out =
        std::env::temp_dir().join(format!("d2vla-bench-{stem}-seed{CACHED_SEED}.safetensors"));
    if let Ok(ckpt) = Checkpoint::open(&out, None) {
        if ckpt.config() == &cfg {
            return Ok(ckpt);
        }
    }
    init_checkpoint(&cfg, CACHED_SEED, &out, StoreDType::F32)?;
    Ok(Checkpoint::open(&out, None)?)
}

/// The preset whose config the checkpoint's is, else "custom".
fn preset_name(cfg: &ModelConfig) -> String {
    ModelConfig::PRESETS
        .iter()
        .find(|name| ModelConfig::preset(name).is_ok_and(|p| p == *cfg))
        .map_or_else(|| "custom".to_string(), |name| name.to_string())
}
