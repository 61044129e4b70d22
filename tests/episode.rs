//! Episodes on the GPU engine at `tiny`, on both software backends: the
//! dual-rate schedule, eviction, the modes, determinism, bad input.

mod common;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Engine, EngineOptions, Mode, Observation};
use d2vla::kernels::DType;

struct Obs {
    images: Vec<f32>,
    cams: Vec<bool>,
    state: Vec<f32>,
    noise: Vec<f32>,
}

/// Deterministic observations: call `i` sees images drawn from seed `i`;
/// camera 1 drops out on every fourth call.
fn observations(cfg: &ModelConfig, n: usize) -> Vec<Obs> {
    let side = cfg.vision.image_size;
    (0..n)
        .map(|i| {
            let mut rng = Rng::new(1000 + i as u64);
            Obs {
                images: rng.vec(cfg.cameras * 3 * side * side, 1.0),
                cams: (0..cfg.cameras).map(|c| !(c == 1 && i % 4 == 3)).collect(),
                state: rng.vec(cfg.action_dim, 1.0),
                noise: rng.vec(cfg.action_horizon * cfg.action_dim, 1.0),
            }
        })
        .collect()
}

fn weights(cfg: &ModelConfig) -> HostWeights {
    let mut w = HostWeights::random(cfg, 77).unwrap();
    w.perturb_adapter_heads(78, 1.0);
    w
}

const F32: ModelOptions = ModelOptions { matmul_dtype: DType::F32 };

#[test]
fn episode_follows_the_dual_rate_schedule() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 13);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let (e, v) = (engine.options.e, engine.options.v);
        let mut ep = engine.start_episode(&[1, 2, 3, 4]).unwrap();
        for (i, o) in obs.iter().enumerate() {
            let chunk = ep
                .step_with_noise(&Observation { images: &o.images, camera_available: &o.cams, state: &o.state }, &o.noise)
                .unwrap();
            let t = i * e;
            assert_eq!(chunk.t, t);
            assert_eq!(chunk.kind, if t % v == 0 { CallKind::Slow } else { CallKind::Fast }, "{} call {i}", b.name);
            assert!(chunk.actions.iter().all(|a| a.is_finite()), "{} call {i}", b.name);
            let [vp, vs, vf] = ep.last_views().unwrap();
            let slow_calls = i / 3 + 1;
            match chunk.kind {
                CallKind::Slow => {
                    assert!(vf.is_empty());
                    assert!(vp.iter().all(|&(age, _)| age >= 1 && age < engine.options.n_slow), "{vp:?}");
                    assert_eq!(vp.is_empty(), slow_calls == 1, "call {i}: {}", vp.len());
                    assert!(vs.iter().any(|&(age, _)| age == 0));
                }
                CallKind::Fast => {
                    assert!(vp.is_empty() && vs.is_empty());
                    assert!(vf.iter().any(|&(age, _)| age == 0));
                }
            }
            let [sp, ss, sf] = ep.scores_by_age().unwrap();
            assert!(sp.len() <= engine.options.n_slow && ss.len() == sp.len() && sf.len() <= engine.options.n_fast);
            for s in sp.iter().chain(&ss).chain(&sf).flatten().flatten() {
                assert!(s.is_finite() && (0.0..=1.0).contains(s), "score {s}");
            }
        }
    }
}
