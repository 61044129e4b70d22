//! Whole calls of an episode at `tiny` (or `D2VLA_BENCH_MODEL`, e.g. `mid`) on each backend: a slow call (SigLIP,
//! VLM prefill against the slow memory, 10-step solve, score updates) and a
//! fast call (SigLIP, adapter, solve), each one submission, with the
//! analytical FLOPs of SPEC §8; then the per-call latencies of a 24-call
//! episode by kind, and GPU memory by component.

mod common;

use common::{bench, Cost};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::plan::flops;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Engine, EngineOptions, Mode, Observation};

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
    let obs = Observation { images: &images, camera_available: &cams, state: &state };
    let p = cfg.block_len();
    let slow_flops = flops::siglip(&cfg) + flops::prefill(&cfg, 3 * p) + 10.0 * flops::velocity(&cfg, 4 * p);
    let fast_flops = flops::siglip(&cfg) + flops::adapter(&cfg) + 10.0 * flops::velocity(&cfg, 2 * p);
    for (name, k) in common::backends() {
        for mode in [Mode::D2vla, Mode::FullKv, Mode::SingleFrame] {
            let opts = EngineOptions { mode, ..Default::default() };
            let engine = Engine::load(k.gpu(), &w, &opts, ModelOptions::default()).unwrap();
            let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
            let id = |b: &str| format!("episode/{preset}/{name}/{}/{b}", mode.name());
            bench(&mut c, &id("first call (slow, empty memory)"), Cost { flops: slow_flops, bytes: 0.0 }, || {
                ep.reset();
                ep.step(&obs).unwrap();
            });
            // A 24-call episode: medians by kind once the memories are full.
            ep.reset();
            let mut lat = (Vec::new(), Vec::new());
            for i in 0..24 {
                let chunk = ep.step(&obs).unwrap();
                if i >= 6 {
                    match chunk.kind {
                        CallKind::Slow => lat.0.push(chunk.latency.as_secs_f64()),
                        CallKind::Fast => lat.1.push(chunk.latency.as_secs_f64()),
                    }
                }
            }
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
                let parts: Vec<String> = profile.stages.iter().map(|(n, t)| format!("{n} {:.2} ms", t.as_secs_f64() * 1e3)).collect();
                println!(
                    "episode/{preset}/{name}/{}: {:?} call stages ({} clock): {}",
                    mode.name(),
                    chunk.kind,
                    if profile.gpu_clock { "GPU" } else { "host" },
                    parts.join(", ")
                );
            }
            let (slow, fast) = (median(&mut lat.0), median(&mut lat.1));
            let m = ep.memory();
            println!(
                "episode/{preset}/{name}/{}: median slow call {} ({:.4} GFLOP), fast call {} ({:.4} GFLOP), fast/slow {} (analytical {:.2}); GPU memory: weights {:.2} MB, slow memory {:.2} MB, fast memory {:.2} MB, scores {:.3} MB, scratch {:.2} MB",
                mode.name(),
                ms(slow),
                slow_flops / 1e9,
                ms(fast),
                fast_flops / 1e9,
                match (slow, fast) {
                    (Some(s), Some(f)) => format!("{:.2}", f / s),
                    _ => "-".into(),
                },
                fast_flops / slow_flops,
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
