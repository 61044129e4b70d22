//! Whole calls of an episode at `tiny` (or `D2VLA_BENCH_MODEL`, e.g. `mid`)
//! on each backend and mode: the first call of an episode (slow, empty
//! memory) under criterion; then the median latency of slow and fast calls
//! once the slow memory is full, a profiled slow and fast call, and GPU
//! memory by component. Every FLOP figure is SPEC §8's analytical cost of
//! the views the calls actually read (`Episode::last_views`), so the
//! empty-memory call is not credited with a full memory's work, nor a
//! selecting mode with the entries it skipped. `D2VLA_BENCH_MODE` runs one
//! mode; `D2VLA_BENCH_PER_KERNEL` adds every dispatch of a slow and a fast
//! call timed alone, summed per kernel.

mod common;

use common::{bench, Cost};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::plan::flops;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Engine, EngineOptions, Episode, Mode, Observation};

/// SPEC §8's FLOPs of the last call of `ep` (of `kind`, with `steps` Euler
/// steps), from the read views it used: `p` (history only) feeds the
/// prefill, `s` (slow calls) or `f` (fast calls) the velocity, each with the
/// current block.
fn call_flops(cfg: &ModelConfig, steps: usize, kind: CallKind, ep: &Episode<'_>) -> f64 {
    let [p, s, f] = ep.last_views().unwrap().map(|v| v.len());
    let per_step = |view| steps as f64 * flops::velocity(cfg, view);
    match kind {
        CallKind::Slow => flops::siglip(cfg) + flops::prefill(cfg, p) + per_step(s),
        CallKind::Fast => flops::siglip(cfg) + flops::adapter(cfg) + per_step(f),
    }
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn main() {
    let mut c = common::criterion();
    let preset = std::env::var("D2VLA_BENCH_MODEL").unwrap_or_else(|_| "tiny".into());
    let cfg = ModelConfig::preset(&preset).unwrap_or_else(|e| panic!("D2VLA_BENCH_MODEL: {e}"));
    let mut w = HostWeights::random(&cfg, 1).unwrap();
    w.perturb_adapter_heads(2, 1.0);
    let side = cfg.vision.image_size;
    let images = vec![0.1; cfg.cameras * 3 * side * side];
    let state = vec![0.0; cfg.action_dim];
    let cams = vec![true; cfg.cameras];
    let obs = Observation::new(&images, &cams, &state);
    for (name, k) in common::backends() {
        for mode in [Mode::D2vla, Mode::FullKv, Mode::SingleFrame] {
            // D2VLA_BENCH_MODE: one mode only (d2vla, full-kv or single-frame).
            if std::env::var("D2VLA_BENCH_MODE").is_ok_and(|m| m != mode.name()) {
                continue;
            }
            let opts = EngineOptions {
                mode,
                ..Default::default()
            };
            let o = opts.resolve(&cfg).unwrap();
            let engine = Engine::load(k.gpu(), &w, &opts, ModelOptions::default()).unwrap();
            let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
            let id = |b: &str| format!("episode/{preset}/{name}/{}/{b}", mode.name());
            // The first call reads an empty memory: its cost from its own views.
            ep.reset();
            ep.step(&obs).unwrap();
            let first_flops = call_flops(&cfg, o.steps, CallKind::Slow, &ep);
            bench(
                &mut c,
                &id("first call (slow, empty memory)"),
                Cost {
                    flops: first_flops,
                    bytes: 0.0,
                },
                || {
                    ep.reset();
                    ep.step(&obs).unwrap();
                },
            );
            // Medians by kind once the slow memory is full: after
            // (N_slow − 1)·V/E warm-up calls, 15 measured ones (5 cycles at
            // the default V = 3E), each with the FLOPs of what it read.
            let warmup = (o.n_slow - 1) * o.v / o.e;
            ep.reset();
            let (mut lat, mut work) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
            for i in 0..warmup + 15 {
                let chunk = ep.step(&obs).unwrap();
                if i < warmup {
                    continue;
                }
                let (l, f) = match chunk.kind {
                    CallKind::Slow => (&mut lat.0, &mut work.0),
                    CallKind::Fast => (&mut lat.1, &mut work.1),
                };
                l.push(chunk.latency.as_secs_f64());
                f.push(call_flops(&cfg, o.steps, chunk.kind, &ep));
            }
            let (slow_flops, fast_flops) = (mean(&work.0), mean(&work.1));
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v.get(v.len() / 2).copied()
            };
            let ms = |v: Option<f64>| v.map_or("-".to_string(), |s| format!("{:.2} ms", s * 1e3));
            // One profiled slow and fast call: where the time goes.
            ep.reset();
            let noise = vec![0.0; cfg.action_horizon * cfg.action_dim];
            for _ in 0..2 {
                let (chunk, profile) = ep.step_profiled(&obs, &noise).unwrap();
                let parts: Vec<String> = profile
                    .stages
                    .iter()
                    .map(|(n, t)| format!("{n} {:.2} ms", t.as_secs_f64() * 1e3))
                    .collect();
                println!(
                    "episode/{preset}/{name}/{}: {:?} call stages ({} clock): {}",
                    mode.name(),
                    chunk.kind,
                    if profile.gpu_clock { "GPU" } else { "host" },
                    parts.join(", ")
                );
            }
            // D2VLA_BENCH_PER_KERNEL: each dispatch of a slow and a fast call
            // timed alone, once the memories are full again.
            if std::env::var_os("D2VLA_BENCH_PER_KERNEL").is_some() {
                ep.reset();
                for _ in 0..warmup {
                    ep.step(&obs).unwrap();
                }
                let mut by_kind: Vec<(String, Vec<Vec<d2vla::engine::DispatchTime>>)> = Vec::new();
                for _ in 0..o.v / o.e {
                    let (chunk, t) = ep.step_profiled_dispatches(&obs, &noise).unwrap();
                    let kind = format!("{:?}", chunk.kind);
                    match by_kind.iter_mut().find(|(k, _)| *k == kind) {
                        Some((_, runs)) => runs.push(t),
                        None => by_kind.push((kind, vec![t])),
                    }
                }
                for (kind, runs) in &by_kind {
                    common::print_per_kernel(
                        &format!("episode/{preset}/{name}/{}/{kind}", mode.name()),
                        &runs[..1],
                    );
                }
            }
            let (slow, fast) = (median(&mut lat.0), median(&mut lat.1));
            let m = ep.memory();
            let gflop =
                |f: Option<f64>| f.map_or("-".to_string(), |f| format!("{:.4} GFLOP", f / 1e9));
            let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
                (Some(a), Some(b)) => format!("{:.2}", a / b),
                _ => "-".into(),
            };
            println!(
                "episode/{preset}/{name}/{}: memory full after {warmup} calls: median slow call {} ({}), fast call {} ({}), fast/slow {} (analytical {}); GPU memory: weights {:.2} MB, slow memory {:.2} MB, fast memory {:.2} MB, scores {:.3} MB, scratch {:.2} MB",
                mode.name(),
                ms(slow),
                gflop(slow_flops),
                ms(fast),
                gflop(fast_flops),
                ratio(fast, slow),
                ratio(fast_flops, slow_flops),
                m.weights as f64 / 1e6,
                m.slow_memory as f64 / 1e6,
                m.fast_memory as f64 / 1e6,
                m.scores as f64 / 1e6,
                m.scratch as f64 / 1e6
            );
        }
    }
    c.final_summary();
}
