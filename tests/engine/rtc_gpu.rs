//! The GPU's guided solve (`model::expert_rtc::GuidedSolve`, SPEC §10)
//! against the CPU reference's (`RefModel::guided_solve`, itself equal to
//! openpi's JAX `vjp` on the fixtures of `tests/rtc.rs`) at `tiny`, with and
//! without the state token, and `replay` of the JAX fixtures on the GPU
//! engine, on both software backends.

use crate::common;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::expert_rtc::GuidedSolve;
use d2vla::engine::model::{KvRing, Model, ModelOptions};
use d2vla::engine::reference::{Condition, RefBlock, RefModel};
use d2vla::engine::rtc::{RtcOptions, RtcPrefix, Schedule};
use d2vla::kernels::{DType, Tensor};

/// A stored block of random K/V with a masked camera and prompt padding.
fn block(cfg: &ModelConfig, rng: &mut Rng, masked: usize) -> RefBlock {
    let n = cfg.block_len() * cfg.kv_width();
    let t = cfg.tokens_per_camera();
    let valid = (0..cfg.block_len())
        .map(|p| match p / t {
            c if c < cfg.cameras => c != masked,
            _ => p - cfg.cameras * t < 5,
        })
        .collect();
    RefBlock {
        k: (0..cfg.vlm.depth).map(|_| rng.vec(n, 1.0)).collect(),
        v: (0..cfg.vlm.depth).map(|_| rng.vec(n, 1.0)).collect(),
        valid,
    }
}

#[test]
fn guided_solve_matches_the_reference() {
    for state_token in [false, true] {
        let mut cfg = ModelConfig::tiny();
        cfg.state_token = state_token;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        let w = HostWeights::random(&cfg, 26).unwrap();
        let rm = RefModel::new(&w);
        let mut rng = Rng::new(5);
        let blocks = vec![block(&cfg, &mut rng, 1), block(&cfg, &mut rng, 3)];
        let mut view = blocks[0].complete_view(0);
        view.retain(|&(_, s)| s % 3 != 0);
        view.extend(blocks[1].complete_view(1));
        let cond = Condition {
            blocks: &blocks,
            view: &view,
        };
        let noise = rng.vec(h * d, 1.0);
        let state = rng.vec(d, 1.0);
        let y = rng.vec(h * d, 1.0);
        let prefix = RtcPrefix {
            actions: &y,
            delay: 2,
            end: 6,
        };
        let options = RtcOptions {
            schedule: Schedule::Exp,
            max_guidance: 5.0,
        };
        let steps = 3;
        let want = rm
            .guided_solve(&noise, &state, &cond, steps, &prefix, &options)
            .unwrap();
        let plain = rm.solve(&noise, &state, &cond, steps).unwrap();
        for b in backends() {
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype: DType::F32,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let ring = KvRing::new(model.gpu(), &cfg, 2).unwrap();
            for (i, blk) in blocks.iter().enumerate() {
                ring.write_slot(model.gpu(), i, &blk.k, &blk.v).unwrap();
            }
            let cap = view.len() + 2;
            let mut pairs: Vec<u32> = view
                .iter()
                .flat_map(|&(b, s)| [b as u32, s as u32])
                .collect();
            pairs.resize(2 * cap, u32::MAX);
            let vt = Tensor::from_u32(model.gpu(), &[cap, 2], &pairs).unwrap();
            let vl = Tensor::from_u32(model.gpu(), &[1], &[view.len() as u32]).unwrap();
            let solve = GuidedSolve::new(&model, &ring, &vt, &vl, cap, steps, options).unwrap();
            solve.set_inputs(&model, &noise, &state, &prefix).unwrap();
            solve.run(&model).unwrap();
            let got = solve.actions(&model).unwrap();
            let scale = want.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&want.actions)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            let moved = plain
                .actions
                .iter()
                .zip(&want.actions)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            let (acts, grads) = solve.saved_bytes();
            println!(
                "{} state_token {state_token}: max |GPU − reference| {err:.2e} (scale {scale:.2}, guidance moved the actions by {moved:.2}); {} dispatches; saved activations {acts} B, gradients {grads} B",
                b.name,
                solve.dispatches()
            );
            // What `d2vla plan --rtc` counts per robot is what the device holds.
            let planned = d2vla::engine::rtc::saved_activation_floats(&cfg)
                + d2vla::engine::rtc::backward_scratch_floats(&cfg);
            assert_eq!(
                acts + grads,
                4 * planned as u64,
                "{}: planned bytes",
                b.name
            );
            assert!(moved > 1e-2, "the guidance does nothing");
            assert!(err <= 2e-4 * scale.max(1.0), "{}: max |Δ| {err}", b.name);
        }
    }
}

/// `d2vla replay` of the RTC episode files on the GPU engine equals
/// openpi's JAX (`sample_actions` on call 0, the authors' guided solve with
/// `jax.vjp` on call 1) ≤ 2e-4; without the RTC keys call 0 is bit for bit
/// the same, and a prefix whose weights are all 0 (`rtc_prefix_end` 0) is
/// the plain solve bit for bit.
#[test]
fn replay_of_rtc_episodes_equals_openpi_jax_vjp() {
    use d2vla::engine::{replay, Checkpoint, Engine, EpisodeFile};
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rtc");
    let w = Checkpoint::open(dir.join("model.safetensors"), None)
        .unwrap()
        .to_host()
        .unwrap();
    let n = w.config.action_horizon * w.config.action_dim;
    let mut cases: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains("case_"))
        .collect();
    cases.sort();
    let f32s = ModelOptions {
        matmul_dtype: DType::F32,
        fuse_norms: None,
    };
    for b in backends() {
        for (c, path) in cases.iter().enumerate() {
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            let file = EpisodeFile::read(path).unwrap();
            let bytes = std::fs::read(path).unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let want: Vec<f32> = st
                .tensor("expected_actions")
                .unwrap()
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            let engine = Engine::load(b.gpu(), &w, &file.options, f32s).unwrap();
            let out = replay(&engine, &file, false).unwrap();
            for i in 0..file.calls {
                let err = out.actions[i * n..(i + 1) * n]
                    .iter()
                    .zip(&want[i * n..(i + 1) * n])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                println!("{} {name} call {i}: max |replay − JAX| {err:.2e}", b.name);
                assert!(err <= 2e-4, "{} {name} call {i}: {err}", b.name);
            }
            if c == 0 {
                let plain = EpisodeFile {
                    rtc: None,
                    ..file.clone()
                };
                let p = replay(&engine, &plain, false).unwrap();
                assert_eq!(p.actions[..n], out.actions[..n], "a call without prefix");
                let mut zero = file.clone();
                zero.rtc.as_mut().unwrap().prefix_end[1] = 0;
                let z = replay(&engine, &zero, false).unwrap();
                assert_eq!(z.actions, p.actions, "a prefix of zero weights");
            }
        }
    }
}

/// Guided against plain solve time on this adapter (not a CI check: run
/// with `--ignored --nocapture`): 10 steps over one complete block, at
/// `tiny` and at openpi's tiny config (`tests/fixtures/openpi-tiny.config.json`),
/// f32 weights (`RTC_WEIGHTS=bf16`: bf16, as `d2vla bench` holds them).
#[test]
#[ignore]
fn guided_vs_plain_solve_time() {
    let matmul_dtype = match std::env::var("RTC_WEIGHTS").as_deref() {
        Ok("bf16") => DType::BF16,
        _ => DType::F32,
    };
    use d2vla::engine::model::expert::ExpertSolve;
    let mut configs = vec![("tiny", ModelConfig::tiny())];
    let openpi = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/openpi-tiny.config.json");
    if let Ok(json) = std::fs::read_to_string(&openpi) {
        configs.push(("openpi-tiny", ModelConfig::from_json(&json).unwrap()));
    }
    for b in backends() {
        for (name, cfg) in &configs {
            let w = HostWeights::random(cfg, 3).unwrap();
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let mut rng = Rng::new(1);
            let blk = block(cfg, &mut rng, 9);
            let ring = KvRing::new(model.gpu(), cfg, 1).unwrap();
            ring.write_slot(model.gpu(), 0, &blk.k, &blk.v).unwrap();
            let view = blk.complete_view(0);
            let cap = cfg.block_len();
            let mut pairs: Vec<u32> = view.iter().flat_map(|&(_, s)| [0, s as u32]).collect();
            pairs.resize(2 * cap, 0);
            let vt = Tensor::from_u32(model.gpu(), &[cap, 2], &pairs).unwrap();
            let vl = Tensor::from_u32(model.gpu(), &[1], &[view.len() as u32]).unwrap();
            let (h, d) = (cfg.action_horizon, cfg.action_dim);
            let noise = rng.vec(h * d, 1.0);
            let state = rng.vec(d, 1.0);
            let y = rng.vec(h * d, 1.0);
            let prefix = RtcPrefix {
                actions: &y,
                delay: 2,
                end: h - 2,
            };
            let plain = ExpertSolve::new(&model, &ring, &vt, &vl, cap, 10, false).unwrap();
            let guided =
                GuidedSolve::new(&model, &ring, &vt, &vl, cap, 10, RtcOptions::default()).unwrap();
            plain.set_inputs(&model, &noise, &state).unwrap();
            guided.set_inputs(&model, &noise, &state, &prefix).unwrap();
            let time = |f: &dyn Fn()| {
                f();
                let mut t: Vec<f64> = (0..5)
                    .map(|_| {
                        let s = std::time::Instant::now();
                        f();
                        s.elapsed().as_secs_f64() * 1e3
                    })
                    .collect();
                t.sort_by(f64::total_cmp);
                t[2]
            };
            let (tp, tg) = (
                time(&|| plain.run(&model).unwrap()),
                time(&|| guided.run(&model).unwrap()),
            );
            println!(
                "{} {name}: plain {tp:.2} ms ({} dispatches), guided {tg:.2} ms ({} dispatches): guided/plain {:.2}×",
                b.name,
                plain.dispatches(false),
                guided.dispatches(),
                tg / tp
            );
            if std::env::var_os("RTC_PROFILE").is_some() {
                profile(model.gpu(), "plain", plain.dispatch_list(false).collect());
                profile(model.gpu(), "guided", guided.dispatch_list().collect());
            }
        }
    }
}

/// Each dispatch's GPU time (its own timed pass), summed by kernel and grid,
/// largest first (`RTC_PROFILE=1` with [`guided_vs_plain_solve_time`]).
fn profile(gpu: &d2vla::kernels::Gpu, what: &str, list: Vec<&d2vla::kernels::Dispatch>) {
    use d2vla::kernels::StageTimer;
    let Some(timer) = StageTimer::new(gpu, list.len() as u32).unwrap() else {
        println!("  {what}: no timestamp queries");
        return;
    };
    let stages: Vec<Vec<&d2vla::kernels::Dispatch>> = list.iter().map(|&d| vec![d]).collect();
    timer.run(gpu, &stages).unwrap();
    let times = timer.run(gpu, &stages).unwrap();
    type Row<'a> = ((&'a str, [u32; 3]), (f64, usize));
    let mut by: Vec<Row> = Vec::new();
    for (d, t) in list.iter().zip(&times) {
        let key = (d.label, d.workgroups());
        let ms = t.as_secs_f64() * 1e3;
        match by.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => *v = (v.0 + ms, v.1 + 1),
            None => by.push((key, (ms, 1))),
        }
    }
    by.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    let total: f64 = by.iter().map(|(_, v)| v.0).sum();
    println!(
        "  {what}: {total:.2} ms summed over {} dispatches",
        list.len()
    );
    for ((label, grid), (ms, n)) in by.iter().take(14) {
        println!("    {ms:8.2} ms {n:4}× {label} {grid:?}");
    }
}

/// Guided slow and fast calls of a D²-VLA episode (`tiny`: adapter, state
/// token) on the GPU engine against the reference episode: actions and the
/// scores the guided solve's `ā` feeds, plain calls between them.
#[test]
fn guided_slow_and_fast_calls_match_the_reference_episode() {
    use d2vla::engine::reference::episode::{RefEpisode, RefObservation};
    use d2vla::engine::{CallKind, Engine, EngineOptions, Observation};
    let cfg = ModelConfig::tiny();
    let mut w = HostWeights::random(&cfg, 77).unwrap();
    w.perturb_adapter_heads(78, 1.0);
    let opts = EngineOptions {
        rtc_schedule: Schedule::Linear,
        rtc_max_guidance: 3.0,
        ..Default::default()
    };
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let side = cfg.vision.image_size;
    let prompt = [3u32, 1, 4, 1, 5];
    let f32s = ModelOptions {
        matmul_dtype: DType::F32,
        fuse_norms: None,
    };
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &opts, f32s).unwrap();
        let mut ep = engine.start_episode(&prompt).unwrap();
        ep.keep_scores(true);
        let mut reference = RefEpisode::new(&w, &opts, &prompt).unwrap();
        let mut kinds = Vec::new();
        let mut prev = vec![0.0f32; h * d];
        for i in 0..5 {
            let mut rng = Rng::new(300 + i as u64);
            let images = rng.vec(cfg.cameras * 3 * side * side, 1.0);
            let cams = [true, i != 2, true];
            let state = rng.vec(d, 1.0);
            let noise = rng.vec(h * d, 1.0);
            // Calls at t = 0, 8, 16, 24, 32: slow, fast, fast, slow, fast.
            // Call 1 is plain; the others guided toward the previous chunk
            // (zeros before the first).
            let prefix = (i != 1).then(|| RtcPrefix {
                actions: &prev,
                delay: i % 3,
                end: h - i,
            });
            let obs = Observation {
                rtc: prefix,
                ..Observation::new(&images, &cams, &state)
            };
            let got = ep.step_with_noise(&obs, &noise).unwrap();
            let want = reference
                .step_guided(
                    &RefObservation {
                        images: &images,
                        camera_available: &cams,
                        state: &state,
                        noise: &noise,
                        prompt: None,
                        executed: None,
                    },
                    prefix,
                )
                .unwrap();
            kinds.push(got.kind);
            let scale = want.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let err = got
                .actions
                .iter()
                .zip(&want.actions)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            println!(
                "{} call {i} ({:?}, guided {}): max |GPU − reference| {err:.2e}",
                b.name,
                got.kind,
                prefix.is_some()
            );
            assert!(
                err <= 1e-3 * scale,
                "{} call {i}: {err} (scale {scale})",
                b.name
            );
            let [_, ss, sf] = ep.scores_by_age().unwrap();
            for (name, g, r) in [("s", &ss, &want.scores_s), ("f", &sf, &want.scores_f)] {
                let r: Vec<&Vec<Vec<f32>>> = r.iter().flatten().collect();
                assert_eq!(g.len(), r.len(), "call {i}: {name} blocks");
                for (gb, rb) in g.iter().zip(r) {
                    for (gl, rl) in gb.iter().zip(rb) {
                        for (x, y) in gl.iter().zip(rl) {
                            assert!(
                                (x - y).abs() <= 1e-5 + 1e-3 * y.abs(),
                                "call {i}: {name} score {x} vs {y}"
                            );
                        }
                    }
                }
            }
            prev = got.actions.clone();
        }
        assert!(
            kinds.contains(&CallKind::Fast) && kinds.contains(&CallKind::Slow),
            "{kinds:?}"
        );
    }
}

/// Two robots in one batch, one guided and one plain, each equal to its
/// episode stepped alone: the prefix is per robot. (The fixtures' model:
/// the replay test's pipelines.)
#[test]
fn a_batch_guides_each_robot_by_its_own_prefix() {
    use d2vla::engine::{Checkpoint, Engine, EngineOptions, Mode, Observation};
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rtc");
    let w = Checkpoint::open(dir.join("model.safetensors"), None)
        .unwrap()
        .to_host()
        .unwrap();
    let cfg = w.config.clone();
    let opts = EngineOptions {
        mode: Mode::SingleFrame,
        ..Default::default()
    };
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let side = cfg.vision.image_size;
    let f32s = ModelOptions {
        matmul_dtype: DType::F32,
        fuse_norms: None,
    };
    let b = common::first_backend();
    let engine = Engine::load(b.gpu(), &w, &opts, f32s).unwrap();
    let mut rng = Rng::new(8);
    let images: Vec<Vec<f32>> = (0..2)
        .map(|_| rng.vec(cfg.cameras * 3 * side * side, 1.0))
        .collect();
    let noise: Vec<Vec<f32>> = (0..2).map(|_| rng.vec(h * d, 1.0)).collect();
    let state = rng.vec(d, 1.0);
    let y = rng.vec(h * d, 1.0);
    let cams = [true; 3];
    let prefix = RtcPrefix {
        actions: &y,
        delay: 1,
        end: 5,
    };
    let obs = |r: usize| Observation {
        rtc: (r == 0).then_some(prefix),
        ..Observation::new(&images[r], &cams, &state)
    };
    let alone: Vec<Vec<f32>> = (0..2)
        .map(|r| {
            let mut ep = engine.start_episode(&[2, 17]).unwrap();
            ep.step_with_noise(&obs(r), &noise[r]).unwrap().actions
        })
        .collect();
    let mut e0 = engine.start_episode(&[2, 17]).unwrap();
    let mut e1 = engine.start_episode(&[2, 17]).unwrap();
    let both = engine
        .step_batch_with_noise(
            &mut [&mut e0, &mut e1],
            &[obs(0), obs(1)],
            &[Some(&noise[0]), Some(&noise[1])],
        )
        .unwrap();
    assert_eq!(both[0].actions, alone[0], "the guided robot");
    assert_eq!(both[1].actions, alone[1], "the plain robot");
    assert_ne!(alone[0], alone[1]);
}
