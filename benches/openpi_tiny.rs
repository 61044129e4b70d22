//! Single-frame π0.5 calls on one checkpoint (by default openpi's own tiny
//! config, `shared/bench/openpi-tiny.config.json`), timed per stage: the
//! d2vla half of `benches/openpi-compare.sh`, which runs openpi's JAX model
//! on the same config in the same run and prints the ratios.
//!
//! ```sh
//! d2vla init --config openpi-tiny.config.json --out /tmp/openpi-tiny.safetensors
//! D2VLA_BENCH_BACKENDS=vulkan cargo bench --bench openpi_tiny -- \
//!     --checkpoint /tmp/openpi-tiny.safetensors [--warmup 3] [--calls 8] [--json-out FILE]
//! ```
//!
//! The checkpoint comes from `--checkpoint PATH` or `D2VLA_CHECKPOINT`;
//! without one, `--config FILE` (or `D2VLA_BENCH_CONFIG`) names a config
//! record whose seed-0 f32 checkpoint is written to the temp directory.
//! `--warmup N` / `--calls M` (or `D2VLA_BENCH_WARMUP` / `D2VLA_BENCH_CALLS`)
//! set the calls run before measuring and the measured ones; `--weights
//! f32|bf16` how the GPU holds the matmul weights (default f32, as openpi's
//! `bench.py --dtype float32`). The backends are
//! the benches' usual `D2VLA_BENCH_BACKENDS` (default `vulkan,gl`), the
//! adapter wgpu's `WGPU_ADAPTER_NAME`.
//!
//! Per backend it prints the median of `M` plain calls (`Episode::step`,
//! host wall time: input writes, submission, GPU work, readback), the
//! median of each stage over `M` profiled calls (`Episode::step_profiled`:
//! GPU timestamps where the adapter has them, else each stage submitted and
//! waited for on its own), the analytical GFLOP of the call (SPEC §8,
//! `engine::model::plan::flops`) and the GFLOP/s of the whole call and of
//! SigLIP / prefill / solve, then one JSON line starting `openpi_tiny_json: `.

mod common;

use std::path::{Path, PathBuf};

use d2vla::engine::config::ModelConfig;
use d2vla::engine::model::plan::flops;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{
    init_checkpoint, Checkpoint, Engine, EngineOptions, Mode, Observation, StoreDType,
};
use d2vla::kernels::DType;
use serde_json::json;

struct Args {
    checkpoint: PathBuf,
    warmup: usize,
    calls: usize,
    json_out: Option<PathBuf>,
    weights: DType,
    per_kernel: bool,
}

fn usage(msg: &str) -> ! {
    eprintln!(
        "openpi_tiny: {msg}\nusage: cargo bench --bench openpi_tiny -- \
         [--checkpoint PATH | --config FILE] [--warmup N] [--calls M] [--weights f32|bf16] [--per-kernel] [--json-out FILE]"
    );
    std::process::exit(2)
}

fn env_usize(name: &str, default: usize) -> usize {
    match std::env::var(name) {
        Ok(s) if !s.is_empty() => s
            .parse()
            .unwrap_or_else(|_| usage(&format!("{name}='{s}' is not a count"))),
        _ => default,
    }
}

fn parse_args() -> Args {
    let mut checkpoint = std::env::var_os("D2VLA_CHECKPOINT").map(PathBuf::from);
    let mut config = std::env::var_os("D2VLA_BENCH_CONFIG").map(PathBuf::from);
    let mut warmup = env_usize("D2VLA_BENCH_WARMUP", 3);
    let mut calls = env_usize("D2VLA_BENCH_CALLS", 8);
    let mut json_out = None;
    let mut weights = DType::F32;
    let mut per_kernel = false;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = |flag: &str| {
            it.next()
                .unwrap_or_else(|| usage(&format!("{flag} needs a value")))
        };
        let count = |flag: &str, v: String| {
            v.parse::<usize>()
                .unwrap_or_else(|_| usage(&format!("{flag} '{v}' is not a count")))
        };
        match a.as_str() {
            // What cargo passes to every bench binary.
            "--bench" => {}
            "--checkpoint" => checkpoint = Some(value("--checkpoint").into()),
            "--config" => config = Some(value("--config").into()),
            "--warmup" => warmup = count("--warmup", value("--warmup")),
            "--calls" => calls = count("--calls", value("--calls")),
            "--json-out" => json_out = Some(value("--json-out").into()),
            "--weights" => {
                weights = match value("--weights").as_str() {
                    "f32" => DType::F32,
                    "bf16" => DType::BF16,
                    w => usage(&format!("--weights '{w}': f32 or bf16")),
                }
            }
            "--per-kernel" => per_kernel = true,
            "-h" | "--help" => usage("help"),
            other => usage(&format!("unknown argument '{other}'")),
        }
    }
    if calls == 0 {
        usage("--calls must be at least 1");
    }
    let checkpoint = match (checkpoint, config) {
        (Some(p), _) => p,
        (None, Some(c)) => checkpoint_for(&c),
        (None, None) => usage("name a --checkpoint (or D2VLA_CHECKPOINT) or a --config"),
    };
    Args {
        checkpoint,
        warmup,
        calls,
        json_out,
        weights,
        per_kernel,
    }
}

/// The seed-0 f32 checkpoint of a config record, written once to the temp
/// directory (keyed by the record's contents).
fn checkpoint_for(config: &Path) -> PathBuf {
    let json = std::fs::read_to_string(config)
        .unwrap_or_else(|e| usage(&format!("{}: {e}", config.display())));
    let cfg = ModelConfig::from_json(&json)
        .unwrap_or_else(|e| usage(&format!("{}: {e}", config.display())));
    let hash = json.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let path = std::env::temp_dir().join(format!("d2vla-openpi-tiny-{hash:016x}.safetensors"));
    if Checkpoint::open(&path, None).is_err() {
        init_checkpoint(&cfg, 0, &path, StoreDType::F32)
            .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    }
    path
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn main() {
    let args = parse_args();
    let ckpt = Checkpoint::open(&args.checkpoint, None)
        .unwrap_or_else(|e| panic!("{}: {e}", args.checkpoint.display()));
    let cfg = ckpt.config().clone();
    let options = EngineOptions {
        mode: Mode::SingleFrame,
        ..Default::default()
    };
    let side = cfg.vision.image_size;
    // A fixed, non-constant image per camera.
    let images: Vec<f32> = (0..cfg.cameras * 3 * side * side)
        .map(|i| ((i % 251) as f32 / 125.0) - 1.0)
        .collect();
    let cams = vec![true; cfg.cameras];
    let state = vec![0.0; cfg.action_dim];
    let obs = Observation::new(&images, &cams, &state);
    let prompt: Vec<u32> = (1..=cfg.instruction_slots.min(8) as u32).collect();
    let mut lines = Vec::new();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let adapter = format!(
            "{} ({:?}{})",
            gpu.info().name,
            gpu.info().backend,
            if gpu.is_software() { ", software" } else { "" }
        );
        let t0 = std::time::Instant::now();
        let model_options = ModelOptions {
            matmul_dtype: args.weights,
            fuse_norms: None,
        };
        let engine = Engine::load(gpu, &ckpt, &options, model_options)
            .unwrap_or_else(|e| panic!("loading on {name}: {e}"));
        let load_s = t0.elapsed().as_secs_f64();
        let steps = engine.options().steps;
        let mut ep = engine.start_episode(&prompt).unwrap();
        let noise = vec![0.0; cfg.action_horizon * cfg.action_dim];
        let mut first = Vec::new();
        for _ in 0..args.warmup {
            first.push(ep.step(&obs).unwrap().latency.as_secs_f64());
        }
        // FLOPs from the views the call read (SPEC §8), as benches/episode.rs.
        let [p, s, _] = ep.last_views().unwrap().map(|v| v.len());
        let f_siglip = flops::siglip(&cfg);
        let f_prefill = flops::prefill(&cfg, p);
        let f_solve = steps as f64 * flops::velocity(&cfg, s);
        let f_total = f_siglip + f_prefill + f_solve;
        let mut whole: Vec<f64> = (0..args.calls)
            .map(|_| ep.step(&obs).unwrap().latency.as_secs_f64())
            .collect();
        let mut stage_names: Vec<&'static str> = Vec::new();
        let mut stage_times: Vec<Vec<f64>> = Vec::new();
        let mut profiled_whole = Vec::new();
        let mut gpu_clock = false;
        for _ in 0..args.calls {
            let (chunk, profile) = ep.step_profiled(&obs, &noise).unwrap();
            gpu_clock = profile.gpu_clock;
            profiled_whole.push(chunk.latency.as_secs_f64());
            for (n, t) in profile.stages {
                let i = match stage_names.iter().position(|&m| m == n) {
                    Some(i) => i,
                    None => {
                        stage_names.push(n);
                        stage_times.push(Vec::new());
                        stage_names.len() - 1
                    }
                };
                stage_times[i].push(t.as_secs_f64());
            }
        }
        let (dispatches, _) = ep.dispatches_per_call();
        let whole_s = median(&mut whole);
        let profiled_s = median(&mut profiled_whole);
        let stages: Vec<(&str, f64)> = stage_names
            .iter()
            .zip(stage_times.iter_mut())
            .map(|(n, t)| (*n, median(t)))
            .collect();
        let stage = |n: &str| stages.iter().find(|(m, _)| *m == n).map(|&(_, t)| t);
        let rate = |f: f64, t: Option<f64>| t.map(|t| f / t / 1e9);
        let id = format!("openpi_tiny/{name}");
        println!(
            "{id}: {adapter}; {} weights; load {load_s:.2} s; {dispatches} dispatches per call; warm-up calls {}",
            if args.weights == DType::F32 { "f32" } else { "bf16" },
            first
                .iter()
                .map(|t| format!("{:.1} ms", t * 1e3))
                .collect::<Vec<_>>()
                .join(", ")
        );
        println!(
            "{id}: whole call median {:.2} ms over {} calls ({:.3} GFLOP, {:.2} GFLOP/s); profiled call {:.2} ms",
            whole_s * 1e3,
            args.calls,
            f_total / 1e9,
            f_total / whole_s / 1e9,
            profiled_s * 1e3
        );
        let stage_flops = |n: &str| match n {
            "siglip" => Some(f_siglip),
            "vlm prefill" => Some(f_prefill),
            "expert solve" => Some(f_solve),
            _ => None,
        };
        for (n, t) in &stages {
            let extra = match stage_flops(n) {
                Some(f) => format!(" ({:.3} GFLOP, {:.2} GFLOP/s)", f / 1e9, f / t / 1e9),
                None => String::new(),
            };
            println!(
                "{id}: stage {n}: median {:.2} ms ({} clock){extra}",
                t * 1e3,
                if gpu_clock { "GPU" } else { "host" }
            );
        }
        if args.per_kernel {
            per_kernel(&id, &mut ep, &obs, &noise, args.calls);
        }
        let line = json!({
            "bench": "openpi_tiny",
            "backend": name,
            "adapter": adapter,
            "software": gpu.is_software(),
            "checkpoint": args.checkpoint.display().to_string(),
            "mode": "single-frame",
            "weights": if args.weights == DType::F32 { "f32" } else { "bf16" },
            "steps": steps,
            "warmup": args.warmup,
            "calls": args.calls,
            "load_s": load_s,
            "warmup_call_s": first,
            "dispatches_per_call": dispatches,
            "whole_s": whole_s,
            "profiled_whole_s": profiled_s,
            "stage_clock": if gpu_clock { "gpu" } else { "host" },
            "stages_s": stages.iter().map(|(n, t)| (n.to_string(), json!(t))).collect::<serde_json::Map<_, _>>(),
            "siglip_s": stage("siglip"),
            "prefill_s": stage("vlm prefill"),
            "solve_s": stage("expert solve"),
            "gflop": {
                "siglip": f_siglip / 1e9,
                "prefill": f_prefill / 1e9,
                "solve": f_solve / 1e9,
                "total": f_total / 1e9,
            },
            "gflops": {
                "whole": f_total / whole_s / 1e9,
                "siglip": rate(f_siglip, stage("siglip")),
                "prefill": rate(f_prefill, stage("vlm prefill")),
                "solve": rate(f_solve, stage("expert solve")),
            },
        })
        .to_string();
        println!("openpi_tiny_json: {line}");
        lines.push(line);
    }
    if let Some(path) = &args.json_out {
        let mut text = lines.join("\n");
        text.push('\n');
        use std::io::Write;
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}

/// `--per-kernel`: every dispatch timed on its own (the median over `calls`
/// calls), summed per stage and kernel label, largest first.
fn per_kernel(
    id: &str,
    ep: &mut d2vla::engine::Episode,
    obs: &Observation<'_>,
    noise: &[f32],
    calls: usize,
) {
    let mut runs = Vec::new();
    for _ in 0..calls {
        match ep.step_profiled_dispatches(obs, noise) {
            Ok((_, t)) => runs.push(t),
            Err(e) => {
                println!("{id}: per-kernel: {e}");
                return;
            }
        }
    }
    common::print_per_kernel(id, &runs);
}
