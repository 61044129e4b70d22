//! `d2vla demo`: a synthetic episode on the cached `tiny` checkpoint.
//!
//! The scene ([`crate::cli::scene`]): three cameras watching coloured discs,
//! camera 2 dropping out for two calls, a slow sinusoid of a state; the
//! noise comes from the engine's own SplitMix64 stream, drawn here so that
//! `--record` can store it. After the episode, a short single-frame one on
//! the same scene is the π0.5 baseline.

use std::path::PathBuf;

use d2vla::engine::layout::SplitMix64;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::options::Resolved;
use d2vla::engine::replay::fnv1a;
use d2vla::engine::{
    ActionChunk, CallKind, Checkpoint, Engine, EngineOptions, EpisodeFile, LoadTimes, MemoryReport,
    Mode, ModelConfig, PerConsumer, WARM_UP_ENV,
};
use d2vla::kernels::Gpu;

use crate::cli::adapter::{adapter_line, open_gpu};
use crate::cli::checkpoints::checkpoint_or_cached;
use crate::cli::failure::{fail, parse_mode, Res};
use crate::cli::flags::{Weights, MODES};
use crate::cli::inputs::{InputArgs, Source};
use crate::cli::report::{fmt_bytes, fmt_ms, history_read, median};
use crate::cli::scene::{Scene, DROPOUT};

// No doc comment: the subcommand's help is the `Demo` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// Checkpoint to run [default: the cached tiny checkpoint, written on first use].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Preset of a checkpoint without `d2vla.config` metadata (an openpi one).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// Engine mode.
    #[arg(long, default_value = "d2vla", value_parser = clap::builder::PossibleValuesParser::new(MODES))]
    pub mode: String,
    /// Calls in the episode.
    #[arg(long, default_value_t = 12)]
    pub calls: usize,
    /// Retention ratio of every consumer (p, s, f) [default: 0.7].
    #[arg(long)]
    pub ratio: Option<f64>,
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    pub backend: Option<String>,
    /// How the GPU holds matmul weights: bf16 (the default; a quantized file: as it is), f32,
    /// or int8 / int4 (an unquantized checkpoint quantized at load, SPEC §11).
    #[arg(long, value_enum, default_value = "bf16")]
    pub weights: Weights,
    /// Also write the episode's inputs as an episode file (the README's "Replaying an episode") for `d2vla replay`.
    #[arg(long)]
    pub record: Option<PathBuf>,
    #[command(flatten)]
    pub inputs: InputArgs,
}

/// One episode's record: per call the chunk's kind, t, latency and history read.
pub struct Run {
    pub calls: Vec<(CallKind, usize, f64, [Option<usize>; 3])>,
    pub memory: MemoryReport,
    pub actions: Vec<f32>,
    /// With a robot source: every call's `[H, D_robot]` actions in robot units.
    pub robot_actions: Vec<f32>,
}

impl Run {
    pub fn median_latency(&self, kind: CallKind) -> (Option<f64>, usize) {
        let v: Vec<f64> = self
            .calls
            .iter()
            .filter(|c| c.0 == kind)
            .map(|c| c.2)
            .collect();
        (median(&v), v.len())
    }
}

/// Runs `calls` calls of the scene on `engine`, loaded with `options`;
/// `print` shows each call as it comes, `record` collects the inputs.
fn episode(
    engine: &Engine,
    options: &EngineOptions,
    scene: &Scene,
    source: &Source,
    calls: usize,
    print: bool,
    mut record: Option<&mut EpisodeFile>,
) -> Res<Run> {
    let cfg = engine.config();
    let mut ep = engine.start_episode(&source.first_ids(cfg)?)?;
    // The episode's own noise stream (Episode::step draws the same).
    let mut rng = SplitMix64::new(options.seed);
    let mut out = Run {
        calls: Vec::new(),
        memory: ep.memory(),
        actions: Vec::new(),
        robot_actions: Vec::new(),
    };
    if print {
        println!(
            "{:>4} {:>4}  {:<4}  {:<7}  {:>9}  history tokens read",
            "call", "t", "kind", "cameras", "latency"
        );
    }
    let mut last_warning = None;
    for i in 0..calls {
        let inputs = source.call(cfg, scene, i)?;
        // openpi warns every call; once per new warning is enough here.
        if print && inputs.warning.is_some() && inputs.warning != last_warning {
            eprintln!(
                "warning: call {i}: {}",
                inputs.warning.as_deref().unwrap_or("")
            );
        }
        last_warning = inputs.warning.clone();
        let cams = inputs.cameras().to_vec();
        let noise: Vec<f32> = (0..cfg.action_horizon * cfg.action_dim)
            .map(|_| rng.normal())
            .collect();
        let obs = inputs.observation();
        if let Some(file) = record.as_deref_mut() {
            file.push(&obs, &noise)?;
        }
        let chunk = ep.step_with_noise(&obs, &noise)?;
        if let Some(robot) = source.robot_actions(&inputs, &chunk)? {
            out.robot_actions.extend_from_slice(&robot);
        }
        let read = history_read(chunk.kind, &ep.last_views()?);
        let latency = chunk.latency.as_secs_f64();
        if print {
            print_call(i, &chunk, &cams, latency, read);
        }
        out.calls.push((chunk.kind, chunk.t, latency, read));
        out.actions.extend_from_slice(&chunk.actions);
    }
    out.memory = ep.memory();
    Ok(out)
}

/// One line of the episode's table: call, t, kind, the cameras seen, the
/// latency and the history tokens each consumer read.
fn print_call(
    i: usize,
    chunk: &ActionChunk,
    cams: &[bool],
    latency: f64,
    read: [Option<usize>; 3],
) {
    let cams: Vec<String> = cams
        .iter()
        .enumerate()
        .map(|(c, &a)| if a { c.to_string() } else { "-".into() })
        .collect();
    let reads: Vec<String> = ["p", "s", "f"]
        .iter()
        .zip(read)
        .filter_map(|(g, n)| n.map(|n| format!("{g} {n:>3}")))
        .collect();
    let kind = match chunk.kind {
        CallKind::Slow => "slow",
        CallKind::Fast => "fast",
    };
    println!(
        "{i:>4} {:>4}  {kind:<4}  {:<7}  {:>9}  {}",
        chunk.t,
        cams.join(" "),
        fmt_ms(Some(latency)),
        reads.join("  ")
    );
}

pub fn run(args: &Args) -> Res<()> {
    let options = engine_options(args)?;
    let mode = options.mode;
    let gpu = open_gpu(args.backend.as_deref())?;
    let ckpt = open_checkpoint(args)?;
    let cfg = ckpt.config().clone();
    if cfg.cameras < 3 {
        return fail(format!(
            "the demo's scene has three cameras; the checkpoint's model has {}",
            cfg.cameras
        ));
    }
    let source = args.inputs.source(&cfg)?;
    let model = ModelOptions {
        matmul_dtype: args.weights.matmul_dtype(),
        fuse_norms: None,
    };
    let engine = Engine::load(&gpu, &ckpt, &options, model)?;
    let resolved = options.resolve(&cfg)?;
    print_header(&gpu, &ckpt, &resolved, &engine.load_times(), args.calls);
    let scene = Scene::new(&cfg);
    println!("{}\n", source.describe());
    let mut record = match &args.record {
        Some(_) => Some(EpisodeFile::new(
            options.clone(),
            &source.first_ids(&cfg)?,
            &cfg,
        )),
        None => None,
    };
    let main = episode(
        &engine,
        &options,
        &scene,
        &source,
        args.calls,
        true,
        record.as_mut(),
    )?;
    // One copy of the weights on the device at a time.
    drop(engine);
    let single =
        single_frame_baseline((&gpu, &ckpt, model), &options, &scene, &source, args.calls)?;

    print_latency(&main, single.as_ref(), mode.name());
    print_memory(&main, single.as_ref(), mode.name());
    print_checksums(&main, args.calls, cfg.action_horizon);
    if let (Some(path), Some(file)) = (&args.record, record) {
        file.write(path)?;
        println!(
            "recorded the episode to {}; replay it with\n  d2vla replay --checkpoint {} --episode {} --out replayed.safetensors",
            path.display(),
            ckpt.path().display(),
            path.display()
        );
    }
    Ok(())
}

/// The engine options the flags name: the mode, and `--ratio` for every
/// consumer (a note when the mode reads every history slot anyway).
fn engine_options(args: &Args) -> Res<EngineOptions> {
    if args.calls == 0 {
        return fail("--calls must be at least 1");
    }
    let mode = parse_mode(&args.mode)?;
    let mut options = EngineOptions {
        mode,
        ..Default::default()
    };
    if let Some(r) = args.ratio {
        options.ratio = PerConsumer::all(r);
        if mode != Mode::D2vla {
            eprintln!(
                "note: {} reads every history slot; --ratio applies to d2vla",
                mode.name()
            );
        }
    }
    Ok(options)
}

/// `--checkpoint` (with `--preset` for one without metadata), else the
/// cached tiny one.
fn open_checkpoint(args: &Args) -> Res<Checkpoint> {
    match (&args.checkpoint, &args.preset) {
        (Some(path), preset) => Ok(Checkpoint::open(path, preset.as_deref())?),
        (None, None) => checkpoint_or_cached(None, "tiny"),
        (None, Some(_)) => fail("--preset names the config of a --checkpoint without metadata"),
    }
}

/// The adapter, the checkpoint and the engine's options, its load times,
/// and the calls where camera 2 drops out.
fn print_header(gpu: &Gpu, ckpt: &Checkpoint, o: &Resolved, load: &LoadTimes, calls: usize) {
    let cfg = ckpt.config();
    println!("d2vla demo on {}", adapter_line(gpu));
    println!(
        "checkpoint {} ({} cameras of {}×{}, P = {}, H = {}); mode {}, E = {}, V = {}, N_slow = {}, N_fast = {}, ratio p/s/f {}/{}/{}",
        ckpt.path().display(),
        cfg.cameras,
        cfg.vision.image_size,
        cfg.vision.image_size,
        cfg.block_len(),
        cfg.action_horizon,
        o.mode.name(),
        o.e,
        o.v,
        o.n_slow,
        o.n_fast,
        o.ratio.p,
        o.ratio.s,
        o.ratio.f
    );
    println!(
        "engine loaded in {:.2} s: upload {:.2} s, warm-up {}",
        load.total().as_secs_f64(),
        load.upload.as_secs_f64(),
        load.warm_up
            .map_or(format!("off ({WARM_UP_ENV})"), |d| format!(
                "{:.2} s (every pipeline compiled and run once)",
                d.as_secs_f64()
            ))
    );
    let drops: Vec<usize> = DROPOUT.iter().copied().filter(|&c| c < calls).collect();
    if !drops.is_empty() {
        println!("camera 2 drops out at calls {drops:?}");
    }
    println!();
}

/// The π0.5 baseline on the same scene: a short single-frame episode, on
/// an engine of its own (loaded and checked like the first, which is gone
/// by then); none when the demo itself runs single-frame.
fn single_frame_baseline(
    (gpu, ckpt, model): (&Gpu, &Checkpoint, ModelOptions),
    options: &EngineOptions,
    scene: &Scene,
    source: &Source,
    calls: usize,
) -> Res<Option<Run>> {
    if options.mode == Mode::SingleFrame {
        return Ok(None);
    }
    let sf_options = EngineOptions {
        mode: Mode::SingleFrame,
        ..options.clone()
    };
    let sf = Engine::load(gpu, ckpt, &sf_options, model)?;
    Ok(Some(episode(
        &sf,
        &sf_options,
        scene,
        source,
        calls.min(4),
        false,
        None,
    )?))
}

/// The median latency per kind (the demo's mode, then single-frame) and
/// the episode's first call of each kind per its median.
fn print_latency(main: &Run, single: Option<&Run>, name: &str) {
    println!("\nlatency (median)       calls    latency");
    if single.is_some() {
        for (kind, label) in [(CallKind::Slow, "slow"), (CallKind::Fast, "fast")] {
            let (m, n) = main.median_latency(kind);
            if n > 0 {
                println!(
                    "  {:<20} {n:>5}  {:>9}",
                    format!("{label} ({name})"),
                    fmt_ms(m)
                );
            }
        }
    }
    let sf_run = single.unwrap_or(main);
    let (m, n) = sf_run.median_latency(CallKind::Slow);
    println!("  {:<20} {n:>5}  {:>9}", "single-frame", fmt_ms(m));
    let firsts: Vec<String> = [(CallKind::Slow, "slow"), (CallKind::Fast, "fast")]
        .into_iter()
        .filter_map(|(kind, label)| {
            let first = main.calls.iter().find(|c| c.0 == kind)?.2;
            let (m, _) = main.median_latency(kind);
            Some(format!(
                "{label} {} ({:.2}× the median)",
                fmt_ms(Some(first)),
                first / m?
            ))
        })
        .collect();
    println!("first calls of the episode: {}", firsts.join(", "));
}

/// GPU memory by component, the demo's mode beside single-frame's.
fn print_memory(main: &Run, single: Option<&Run>, name: &str) {
    println!(
        "\nGPU memory       {:>12}{}",
        name,
        if single.is_some() {
            format!("  {:>12}", "single-frame")
        } else {
            String::new()
        }
    );
    let rows = |m: &MemoryReport| {
        [
            m.weights,
            m.slow_memory,
            m.fast_memory,
            m.scores,
            m.scratch,
            m.total(),
        ]
    };
    let labels = [
        "weights",
        "slow memory",
        "fast memory",
        "scores",
        "scratch",
        "total",
    ];
    let a = rows(&main.memory);
    let b = single.map(|s| rows(&s.memory));
    for (i, label) in labels.iter().enumerate() {
        let other = b.map_or(String::new(), |b| format!("  {:>12}", fmt_bytes(b[i])));
        println!("  {label:<14} {:>12}{other}", fmt_bytes(a[i]));
    }
}

/// The checksum of every call's actions, and of the robot-unit ones.
fn print_checksums(main: &Run, calls: usize, horizon: usize) {
    println!(
        "\nactions checksum (FNV-1a of the f32 bits of all {} calls' [H, D] actions): {:#018x}",
        calls,
        fnv1a(&main.actions)
    );
    if !main.robot_actions.is_empty() {
        let dims = main.robot_actions.len() / (calls * horizon);
        let first = &main.robot_actions[..dims];
        println!(
            "robot actions [H, {dims}] per call, in robot units; call 0's first: {first:.4?}; checksum {:#018x}",
            fnv1a(&main.robot_actions)
        );
    }
}
