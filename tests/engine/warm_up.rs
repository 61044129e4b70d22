//! The engine's warm-up (`Engine::warm_up`, run by `Engine::load`): an
//! episode of a warmed engine is bit for bit the episode of an engine that
//! did not warm up — actions, kinds, read views and scores, for model-space
//! images and camera frames — in every mode, and after `set_options`.

use crate::common;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Engine, EngineOptions, Frame, Mode, Observation};
use d2vla::kernels::DType;

const F32: ModelOptions = ModelOptions {
    matmul_dtype: DType::F32,
    fuse_norms: None,
};

fn weights(cfg: &ModelConfig) -> HostWeights {
    let mut w = HostWeights::random(cfg, 91).unwrap();
    w.perturb_adapter_heads(92, 1.0);
    w
}

/// Per call: kind, actions, read views and scores by age, as bits.
type Trace = Vec<(CallKind, Vec<u32>, String, Vec<u32>)>;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// `calls` calls of one episode; calls 2 and 5 bring camera frames (of two
/// sizes and orientations, camera 1 absent on call 5), the others
/// model-space images.
fn episode(engine: &Engine, calls: usize) -> Trace {
    let cfg = engine.config();
    let side = cfg.vision.image_size;
    let mut ep = engine.start_episode(&[2, 7, 11]).unwrap();
    (0..calls)
        .map(|i| {
            let mut rng = Rng::new(500 + i as u64);
            let images = rng.vec(cfg.cameras * 3 * side * side, 1.0);
            let state = rng.vec(cfg.action_dim, 1.0);
            let noise = rng.vec(cfg.action_horizon * cfg.action_dim, 1.0);
            let (h, w) = if i == 2 { (9, 13) } else { (17, 6) };
            let bytes: Vec<u8> = (0..h * w * 3).map(|j| (j * 37 + i * 11) as u8).collect();
            let cams: Vec<bool> = (0..cfg.cameras).map(|c| !(i == 5 && c == 1)).collect();
            let obs = if i == 2 || i == 5 {
                let frames = cams
                    .iter()
                    .map(|&a| match a {
                        true => Frame::new(&bytes, h, w),
                        false => Frame::absent(),
                    })
                    .collect();
                Observation::frames(frames, &cams, &state)
            } else {
                Observation::new(&images, &cams, &state)
            };
            let chunk = ep.step_with_noise(&obs, &noise).unwrap();
            let views = format!("{:?}", ep.last_views().unwrap());
            let scores: Vec<u32> = ep
                .scores_by_age()
                .unwrap()
                .iter()
                .flatten()
                .flatten()
                .flat_map(|row| bits(row))
                .collect();
            (chunk.kind, bits(&chunk.actions), views, scores)
        })
        .collect()
}

#[test]
fn a_warmed_engine_runs_the_same_episodes() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    for b in backends() {
        for mode in [Mode::D2vla, Mode::SingleFrame, Mode::FullKv] {
            let options = EngineOptions {
                mode,
                ..Default::default()
            };
            let cold = Engine::load_with_warm_up(b.gpu(), &w, &options, F32, false).unwrap();
            assert_eq!(cold.load_times().warm_up, None);
            let want = episode(&cold, 7);
            drop(cold);
            let warm = Engine::load_with_warm_up(b.gpu(), &w, &options, F32, true).unwrap();
            assert!(warm.load_times().warm_up.is_some());
            let got = episode(&warm, 7);
            if mode != Mode::SingleFrame {
                assert!(got.iter().any(|c| c.0 == CallKind::Fast), "{mode:?}");
            }
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    g == w,
                    "{} {mode:?} call {i}: the warmed engine differs",
                    b.name
                );
            }
            assert_eq!(got.len(), want.len());
            // A second warm-up and a second episode change nothing either.
            warm.warm_up().unwrap();
            assert!(
                episode(&warm, 7) == want,
                "{} {mode:?}: second episode",
                b.name
            );
        }
    }
}

/// `set_options` warms up for the new options; the episode is the same.
#[test]
fn set_options_warms_up_for_the_new_mode() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    for b in backends() {
        let single = EngineOptions {
            mode: Mode::SingleFrame,
            ..Default::default()
        };
        let d2vla = EngineOptions::default();
        let cold = Engine::load_with_warm_up(b.gpu(), &w, &d2vla, F32, false).unwrap();
        let want = episode(&cold, 5);
        drop(cold);
        let mut engine = Engine::load_with_warm_up(b.gpu(), &w, &single, F32, true).unwrap();
        engine.set_options(&d2vla).unwrap();
        assert!(episode(&engine, 5) == want, "{}", b.name);
    }
}

/// Compiled pipelines belong to the device (`Gpu`): a second engine loaded
/// on it builds none (d2vla and single-frame mode) and runs the first one's
/// episode.
#[test]
fn a_second_engine_builds_no_pipelines() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    for b in backends() {
        for mode in [Mode::D2vla, Mode::SingleFrame] {
            let options = EngineOptions {
                mode,
                ..Default::default()
            };
            let first = Engine::load_with_warm_up(b.gpu(), &w, &options, F32, true).unwrap();
            let want = episode(&first, 4);
            let built = b.gpu().pipelines_built();
            assert!(built > 0, "{}: no pipeline counted", b.name);
            let second = Engine::load_with_warm_up(b.gpu(), &w, &options, F32, true).unwrap();
            assert_eq!(
                b.gpu().pipelines_built(),
                built,
                "{} {mode:?}: the second engine built pipelines",
                b.name
            );
            assert!(episode(&second, 4) == want, "{} {mode:?}", b.name);
        }
    }
}

/// `Engine::warm_up_rtc` (what `serve --rtc` runs at load) builds every
/// pipeline of the guided calls: on a device of its own (this binary's
/// shared ones have built them long ago), a guided slow and a guided fast
/// call of a new episode after it build none, and give the actions of an
/// engine that did not warm them up. The slower tier (CI runs it): a new
/// device compiles every pipeline again (about a minute on lavapipe).
#[test]
#[ignore]
fn warm_up_rtc_leaves_no_pipeline_to_the_first_guided_call() {
    use d2vla::engine::rtc::RtcPrefix;
    use d2vla::kernels::{Gpu, GpuOptions};
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let b = common::first_backend();
    let guided = |engine: &Engine| {
        let (h, d, side) = (cfg.action_horizon, cfg.action_dim, cfg.vision.image_size);
        let mut ep = engine.start_episode(&[2, 7, 11]).unwrap();
        let mut rng = Rng::new(77);
        let images = rng.vec(cfg.cameras * 3 * side * side, 1.0);
        let cams = vec![true; cfg.cameras];
        let (state, prev) = (rng.vec(d, 1.0), rng.vec(h * d, 1.0));
        let mut out = Vec::new();
        for i in 0..2 {
            let noise = rng.vec(h * d, 1.0);
            let prefix = RtcPrefix {
                actions: &prev,
                delay: 1,
                end: h - 2,
            };
            let obs = Observation::new(&images, &cams, &state).with_rtc(Some(prefix));
            let chunk = ep.step_with_noise(&obs, &noise).unwrap();
            assert_eq!(chunk.kind, [CallKind::Slow, CallKind::Fast][i]);
            out.push(bits(&chunk.actions));
        }
        out
    };
    let want = guided(
        &Engine::load_with_warm_up(b.gpu(), &w, &EngineOptions::default(), F32, false).unwrap(),
    );
    let gpu = Gpu::with_options(&GpuOptions {
        backends: Some(wgpu::Backends::from_comma_list(&b.key)),
        ..GpuOptions::from_env()
    })
    .unwrap();
    let engine = Engine::load_with_warm_up(&gpu, &w, &EngineOptions::default(), F32, true).unwrap();
    let plain = gpu.pipelines_built();
    engine.warm_up_rtc().unwrap();
    let built = gpu.pipelines_built();
    assert!(built > plain, "{}: warm_up_rtc built nothing", b.name);
    assert!(
        guided(&engine) == want,
        "{}: the guided calls differ",
        b.name
    );
    assert_eq!(
        gpu.pipelines_built(),
        built,
        "{}: the first guided calls built pipelines after warm_up_rtc",
        b.name
    );
}
