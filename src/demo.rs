//! `d2vla demo`: a synthetic episode on the cached `tiny` checkpoint.
//!
//! The scene: three cameras, each watching its own coloured discs drift and
//! bounce across its image (a different background per camera); camera 2
//! drops out for two calls (one fast call and the slow call after it). The
//! state is a slow sinusoid per joint; the noise comes from the engine's
//! own SplitMix64 stream, drawn here so that `--record` can store it.

use std::path::PathBuf;

use d2vla::engine::layout::SplitMix64;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::replay::fnv1a;
use d2vla::engine::{
    CallKind, Engine, EngineOptions, EpisodeFile, MemoryReport, Mode, ModelConfig, PerConsumer,
    WARM_UP_ENV,
};

use crate::inputs::{InputArgs, Source};
use crate::{
    adapter_line, checkpoint_or_cached, fail, fmt_bytes, fmt_ms, history_read, median, open_gpu,
    parse_mode, Res,
};

pub struct Args {
    pub checkpoint: Option<PathBuf>,
    pub preset: Option<String>,
    pub mode: String,
    pub calls: usize,
    pub ratio: Option<f64>,
    pub backend: Option<String>,
    pub record: Option<PathBuf>,
    pub inputs: InputArgs,
}

/// The calls at which camera 2 is unavailable.
const DROPOUT: [usize; 2] = [5, 6];

/// A disc: start (fractions of the image), velocity per call, radius, RGB in [-1, 1].
struct Disc {
    x: f32,
    y: f32,
    vx: f32,
    vy: f32,
    r: f32,
    rgb: [f32; 3],
}

const RED: [f32; 3] = [0.9, -0.8, -0.8];
const GREEN: [f32; 3] = [-0.7, 0.8, -0.6];
const BLUE: [f32; 3] = [-0.8, -0.5, 0.9];
const YELLOW: [f32; 3] = [0.9, 0.8, -0.9];

/// Procedurally drawn frames: per camera a background tint and its discs.
pub struct Scene {
    side: usize,
    cameras: Vec<(f32, [f32; 3], Vec<Disc>)>,
}

/// Folds `p` into `[lo, hi]` as a ball bouncing between two walls.
fn bounce(p: f32, lo: f32, hi: f32) -> f32 {
    let span = (hi - lo).max(1e-6);
    let m = (p - lo).rem_euclid(2.0 * span);
    lo + if m < span { m } else { 2.0 * span - m }
}

impl Scene {
    pub fn new(cfg: &ModelConfig) -> Self {
        let disc = |x, y, vx, vy, r, rgb| Disc {
            x,
            y,
            vx,
            vy,
            r,
            rgb,
        };
        let mut cameras = vec![
            (
                -0.6,
                [0.1, 0.1, 0.3],
                vec![
                    disc(0.2, 0.3, 0.07, 0.03, 0.14, RED),
                    disc(0.7, 0.6, -0.04, 0.05, 0.10, GREEN),
                ],
            ),
            (
                -0.5,
                [0.2, 0.15, 0.0],
                vec![
                    disc(0.5, 0.5, 0.05, -0.06, 0.16, BLUE),
                    disc(0.3, 0.8, 0.03, 0.02, 0.08, RED),
                ],
            ),
            (
                -0.7,
                [0.0, 0.2, 0.1],
                vec![
                    disc(0.4, 0.2, -0.06, 0.07, 0.18, YELLOW),
                    disc(0.8, 0.4, 0.02, -0.03, 0.11, BLUE),
                ],
            ),
        ];
        // Models with more cameras: repeat the views, shifted.
        while cameras.len() < cfg.cameras {
            let i = cameras.len();
            let (lum, tint, discs) = &cameras[i % 3];
            let moved = discs
                .iter()
                .map(|d| disc(d.y, d.x, d.vy, d.vx, d.r, d.rgb))
                .collect();
            cameras.push((*lum, *tint, moved));
        }
        cameras.truncate(cfg.cameras);
        Scene {
            side: cfg.vision.image_size,
            cameras,
        }
    }

    /// Camera `c`'s disc centres at call `call`.
    fn centres(&self, c: usize, call: usize) -> Vec<(f32, f32)> {
        let t = call as f32;
        self.cameras[c]
            .2
            .iter()
            .map(|d| {
                (
                    bounce(d.x + d.vx * t, d.r, 1.0 - d.r),
                    bounce(d.y + d.vy * t, d.r, 1.0 - d.r),
                )
            })
            .collect()
    }

    /// Camera `c`'s pixel at `(u, v)` (fractions of the image) in [-1, 1],
    /// with one pixel of soft edge at `scale` pixels per image.
    fn pixel(&self, c: usize, centres: &[(f32, f32)], u: f32, v: f32, scale: f32) -> [f32; 3] {
        let (lum, tint, discs) = &self.cameras[c];
        // A vertical gradient under a per-camera tint.
        let mut px = [0usize, 1, 2].map(|ch| lum + 0.3 * v + tint[ch]);
        for (d, &(cx, cy)) in discs.iter().zip(centres) {
            let dist = ((u - cx).powi(2) + (v - cy).powi(2)).sqrt();
            let cover = ((d.r - dist) * scale + 0.5).clamp(0.0, 1.0);
            for (p, c) in px.iter_mut().zip(d.rgb) {
                *p = *p * (1.0 - cover) + c * cover;
            }
        }
        px.map(|p| p.clamp(-1.0, 1.0))
    }

    /// Whether camera `c` sees anything at call `call` (camera 2 drops out).
    pub fn available(&self, call: usize) -> Vec<bool> {
        (0..self.cameras.len())
            .map(|c| !(c == 2 && DROPOUT.contains(&call)))
            .collect()
    }

    /// Call `call`'s images `[C, 3, side, side]` in [-1, 1] and camera flags.
    pub fn frame(&self, call: usize) -> (Vec<f32>, Vec<bool>) {
        let s = self.side;
        let mut images = vec![-1.0f32; self.cameras.len() * 3 * s * s];
        let available = self.available(call);
        for c in 0..self.cameras.len() {
            if !available[c] {
                continue; // the frame stays black
            }
            let img = &mut images[c * 3 * s * s..(c + 1) * 3 * s * s];
            let centres = self.centres(c, call);
            for y in 0..s {
                for x in 0..s {
                    let (u, v) = ((x as f32 + 0.5) / s as f32, (y as f32 + 0.5) / s as f32);
                    let px = self.pixel(c, &centres, u, v, s as f32);
                    for ch in 0..3 {
                        img[(ch * s + y) * s + x] = px[ch];
                    }
                }
            }
        }
        (images, available)
    }

    /// Camera `c`'s frame at call `call` as a camera gives it: uint8 RGB,
    /// HWC, `height × width`.
    pub fn frame_u8(&self, c: usize, call: usize, height: usize, width: usize) -> Vec<u8> {
        let centres = self.centres(c % self.cameras.len(), call);
        let scale = height.max(width) as f32;
        let mut out = Vec::with_capacity(height * width * 3);
        for y in 0..height {
            for x in 0..width {
                let (u, v) = (
                    (x as f32 + 0.5) / width as f32,
                    (y as f32 + 0.5) / height as f32,
                );
                let px = self.pixel(c % self.cameras.len(), &centres, u, v, scale);
                out.extend(px.map(|p| ((p + 1.0) * 127.5).round() as u8));
            }
        }
        out
    }
}

/// Call `call`'s normalized state: a slow sinusoid per joint, zero-padded to `D`.
pub fn state(cfg: &ModelConfig, call: usize) -> Vec<f32> {
    let joints = cfg.action_dim.min(8);
    (0..cfg.action_dim)
        .map(|j| {
            if j < joints {
                0.6 * (0.35 * call as f32 + j as f32 * 0.8).sin()
            } else {
                0.0
            }
        })
        .collect()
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
        out.calls.push((chunk.kind, chunk.t, latency, read));
        out.actions.extend_from_slice(&chunk.actions);
    }
    out.memory = ep.memory();
    Ok(out)
}

pub fn run(args: &Args) -> Res<()> {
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
    let gpu = open_gpu(args.backend.as_deref())?;
    let ckpt = match (&args.checkpoint, &args.preset) {
        (Some(path), preset) => d2vla::engine::Checkpoint::open(path, preset.as_deref())?,
        (None, None) => checkpoint_or_cached(None, "tiny")?,
        (None, Some(_)) => {
            return fail("--preset names the config of a --checkpoint without metadata")
        }
    };
    let cfg = ckpt.config().clone();
    if cfg.cameras < 3 {
        return fail(format!(
            "the demo's scene has three cameras; the checkpoint's model has {}",
            cfg.cameras
        ));
    }
    let source = args.inputs.source(&cfg)?;
    let engine = Engine::load(&gpu, &ckpt, &options, ModelOptions::default())?;
    let o = options.resolve(&cfg)?;
    println!("d2vla demo on {}", adapter_line(&gpu));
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
    let load = engine.load_times();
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
    let drops: Vec<usize> = DROPOUT
        .iter()
        .copied()
        .filter(|&c| c < args.calls)
        .collect();
    if !drops.is_empty() {
        println!("camera 2 drops out at calls {drops:?}");
    }
    println!();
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

    // The π0.5 baseline on the same scene: a short single-frame episode, on
    // an engine of its own (loaded and checked like the first, which goes
    // first: one copy of the weights on the device at a time).
    drop(engine);
    let single = if mode == Mode::SingleFrame {
        None
    } else {
        let sf_options = EngineOptions {
            mode: Mode::SingleFrame,
            ..options.clone()
        };
        let sf = Engine::load(&gpu, &ckpt, &sf_options, ModelOptions::default())?;
        Some(episode(
            &sf,
            &sf_options,
            &scene,
            &source,
            args.calls.min(4),
            false,
            None,
        )?)
    };

    println!("\nlatency (median)       calls    latency");
    let name = mode.name();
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
    let sf_run = single.as_ref().unwrap_or(&main);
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
    let b = single.as_ref().map(|s| rows(&s.memory));
    for (i, label) in labels.iter().enumerate() {
        let other = b.map_or(String::new(), |b| format!("  {:>12}", fmt_bytes(b[i])));
        println!("  {label:<14} {:>12}{other}", fmt_bytes(a[i]));
    }
    println!(
        "\nactions checksum (FNV-1a of the f32 bits of all {} calls' [H, D] actions): {:#018x}",
        args.calls,
        fnv1a(&main.actions)
    );
    if !main.robot_actions.is_empty() {
        let dims = main.robot_actions.len() / (args.calls * cfg.action_horizon);
        let first = &main.robot_actions[..dims];
        println!(
            "robot actions [H, {dims}] per call, in robot units; call 0's first: {first:.4?}; checksum {:#018x}",
            fnv1a(&main.robot_actions)
        );
    }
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
