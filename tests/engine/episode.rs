//! Episodes on the GPU engine at `tiny`, on both software backends: the
//! dual-rate schedule, eviction, the modes, determinism, bad input.

use crate::common;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Engine, EngineOptions, Images, Mode, Observation};
use d2vla::kernels::DType;

struct Obs {
    images: Vec<f32>,
    cams: Vec<bool>,
    state: Vec<f32>,
    noise: Vec<f32>,
}

impl Obs {
    fn get(&self) -> Observation<'_> {
        Observation::new(&self.images, &self.cams, &self.state)
    }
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

const F32: ModelOptions = ModelOptions {
    matmul_dtype: DType::F32,
    fuse_norms: None,
};

/// Asserts `got` has `want`'s length and |g − w| ≤ `tol(w)` everywhere (a
/// NaN fails), naming the first entry that is not: a truncated or padded
/// result fails here rather than passing a `zip`.
#[track_caller]
fn assert_close(what: &str, got: &[f32], want: &[f32], tol: impl Fn(f32) -> f32) {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: {} values, the reference has {}",
        got.len(),
        want.len()
    );
    for (j, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol(w), "{what} {j}: {g} vs {w}");
    }
}

#[test]
fn episode_follows_the_dual_rate_schedule() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 13);
    // The default V = 3E, and V = 2E: the schedule comes from the options.
    let schedules = [
        EngineOptions::default(),
        EngineOptions {
            v: Some(2 * cfg.action_horizon),
            ..Default::default()
        },
    ];
    for (b, options) in backends()
        .iter()
        .flat_map(|b| schedules.iter().map(move |o| (b, o)))
    {
        let resolved = options.resolve(&cfg).unwrap();
        let engine = Engine::load(b.gpu(), &w, options, F32).unwrap();
        let (e, v) = (resolved.e, resolved.v);
        // The schedule must put fast calls between slow ones for this test to see both.
        assert!(v > e && v % e == 0, "V = {v}, E = {e}");
        let mut ep = engine.start_episode(&[1, 2, 3, 4]).unwrap();
        for (i, o) in obs.iter().enumerate() {
            let chunk = ep.step_with_noise(&o.get(), &o.noise).unwrap();
            let t = i * e;
            assert_eq!(chunk.t, t);
            assert_eq!(
                chunk.kind,
                if t % v == 0 {
                    CallKind::Slow
                } else {
                    CallKind::Fast
                },
                "{} V = {v} call {i}",
                b.name
            );
            assert!(
                chunk.actions.iter().all(|a| a.is_finite()),
                "{} call {i}",
                b.name
            );
            let [vp, vs, vf] = ep.last_views().unwrap();
            let slow_calls = i / (v / e) + 1;
            match chunk.kind {
                CallKind::Slow => {
                    assert!(vf.is_empty());
                    assert!(
                        vp.iter().all(|&(age, _)| age >= 1 && age < resolved.n_slow),
                        "{vp:?}"
                    );
                    assert_eq!(
                        vp.is_empty(),
                        slow_calls == 1,
                        "{} V = {v} call {i}: {} entries of p",
                        b.name,
                        vp.len()
                    );
                    assert!(vs.iter().any(|&(age, _)| age == 0));
                }
                CallKind::Fast => {
                    assert!(vp.is_empty() && vs.is_empty());
                    assert!(vf.iter().any(|&(age, _)| age == 0));
                }
            }
            let [sp, ss, sf] = ep.scores_by_age().unwrap();
            assert!(
                sp.len() <= resolved.n_slow && ss.len() == sp.len() && sf.len() <= resolved.n_fast
            );
            for s in sp.iter().chain(&ss).chain(&sf).flatten().flatten() {
                assert!(s.is_finite() && (0.0..=1.0).contains(s), "score {s}");
            }
        }
    }
}

fn run_episode(engine: &Engine, obs: &[Obs]) -> Vec<Vec<f32>> {
    let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
    obs.iter()
        .map(|o| ep.step_with_noise(&o.get(), &o.noise).unwrap().actions)
        .collect()
}

/// The same inputs give the same actions; a reset episode equals a new one;
/// `single-frame` equals a fresh episode at every call; a batched step
/// equals the episodes stepped one by one.
#[test]
fn modes_determinism_reset_and_batch() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 5);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let first = run_episode(&engine, &obs);
        assert_eq!(
            first,
            run_episode(&engine, &obs),
            "{}: not deterministic",
            b.name
        );

        // Seeded noise: reset gives the same actions as a new episode.
        let o0 = Observation::new(&obs[0].images, &obs[0].cams, &obs[0].state);
        let o1 = Observation::new(&obs[1].images, &obs[1].cams, &obs[1].state);
        let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
        let a = [ep.step(&o0).unwrap().actions, ep.step(&o1).unwrap().actions];
        ep.reset();
        let r = [ep.step(&o0).unwrap().actions, ep.step(&o1).unwrap().actions];
        assert_eq!(a, r, "{}: reset differs from new", b.name);

        // Batched: two episodes, one submission per call.
        let mut e1 = engine.start_episode(&[5, 6, 7]).unwrap();
        let mut e2 = engine.start_episode(&[5, 6, 7]).unwrap();
        e2.step(&o1).unwrap(); // e2 is one call ahead (a fast call next)
        let batch = engine
            .step_batch(&mut [&mut e1, &mut e2], &[o0.clone(), o1.clone()])
            .unwrap();
        let mut s1 = engine.start_episode(&[5, 6, 7]).unwrap();
        let mut s2 = engine.start_episode(&[5, 6, 7]).unwrap();
        s2.step(&o1).unwrap();
        assert_eq!(
            batch[0].actions,
            s1.step(&o0).unwrap().actions,
            "{}: batch 0",
            b.name
        );
        let single = s2.step(&o1).unwrap();
        assert_eq!(
            (batch[1].kind, &batch[1].actions),
            (single.kind, &single.actions),
            "{}: batch 1",
            b.name
        );

        let sf = Engine::load(
            b.gpu(),
            &w,
            &EngineOptions {
                mode: Mode::SingleFrame,
                ..Default::default()
            },
            F32,
        )
        .unwrap();
        let all = run_episode(&sf, &obs);
        for (i, o) in obs.iter().enumerate() {
            assert_eq!(
                all[i],
                run_episode(&sf, std::slice::from_ref(o))[0],
                "{}: single-frame call {i}",
                b.name
            );
        }
    }
}

/// Bad input is a clear error and leaves the episode usable: the next good
/// call gives what it would have given.
#[test]
fn bad_input_is_an_error_and_the_episode_goes_on() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 2);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let want = run_episode(&engine, &obs);
        let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
        let good = Obs::get;
        ep.step_with_noise(&good(&obs[0]), &obs[0].noise).unwrap();
        let mut nan = obs[1].images.clone();
        nan[17] = f32::NAN;
        let mut inf_state = obs[1].state.clone();
        inf_state[2] = f32::INFINITY;
        let two_cams = [true, true];
        let none = [false, false, false];
        let cases: Vec<(Observation, &str)> = vec![
            (
                Observation {
                    camera_available: &two_cams,
                    ..good(&obs[1])
                },
                "camera",
            ),
            (
                Observation {
                    images: Images::Model(&obs[1].images[1..]),
                    ..good(&obs[1])
                },
                "images must be",
            ),
            (
                Observation {
                    images: Images::Model(&nan),
                    ..good(&obs[1])
                },
                "not finite",
            ),
            (
                Observation {
                    state: &obs[1].state[1..],
                    ..good(&obs[1])
                },
                "state must have",
            ),
            (
                Observation {
                    state: &inf_state,
                    ..good(&obs[1])
                },
                "state value 2 is not finite",
            ),
            (
                Observation {
                    camera_available: &none,
                    ..good(&obs[1])
                },
                "all cameras",
            ),
        ];
        for (o, what) in cases {
            let e = ep
                .step_with_noise(&o, &obs[1].noise)
                .unwrap_err()
                .to_string();
            assert!(e.contains(what), "{}: {e} lacks {what}", b.name);
        }
        assert!(ep.step_with_noise(&good(&obs[1]), &[0.0; 3]).is_err());
        assert_eq!(
            ep.step_with_noise(&good(&obs[1]), &obs[1].noise)
                .unwrap()
                .actions,
            want[1],
            "{}",
            b.name
        );
        // Bad prompts and options.
        assert!(engine
            .start_episode(&[])
            .unwrap_err()
            .to_string()
            .contains("empty"));
        assert!(engine
            .start_episode(&vec![1; cfg.instruction_slots + 1])
            .is_err());
        assert!(engine.start_episode(&[cfg.vlm.vocab as u32]).is_err());
        let bad = EngineOptions {
            n_fast: 0,
            ..Default::default()
        };
        assert!(Engine::load(b.gpu(), &w, &bad, F32).is_err());
    }
}

/// The GPU engine against the CPU reference episode, call by call, over
/// more slow calls than N_slow (so eviction happens) with a camera dropping
/// out: the same kinds, the same read views (ring slots by age), actions
/// and scores within f32 accumulation differences.
#[test]
fn engine_matches_the_reference_episode() {
    use d2vla::engine::reference::episode::{CallKind as RefKind, RefEpisode, RefObservation};
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 14);
    let prompt = [9u32, 8, 7, 6, 5];
    for b in backends() {
        for opts in [
            EngineOptions::default(),
            EngineOptions {
                mode: Mode::FullKv,
                ..Default::default()
            },
        ] {
            let engine = Engine::load(b.gpu(), &w, &opts, F32).unwrap();
            let mut ep = engine.start_episode(&prompt).unwrap();
            // Full-kv reads no score again: kept here to compare them.
            ep.keep_scores(true);
            let mut reference = RefEpisode::new(&w, &opts, &prompt).unwrap();
            for (i, o) in obs.iter().enumerate() {
                let label = format!("{} {} call {i}", b.name, opts.mode.name());
                // Each call's own ids (π0.5's state prompt), of changing
                // length; every third call keeps the episode's.
                let ids: Vec<u32> = (0..1 + (i * 3) % cfg.instruction_slots)
                    .map(|k| ((i * 37 + k * 11) % cfg.vlm.vocab) as u32)
                    .collect();
                let ids = (i % 3 != 2).then_some(ids.as_slice());
                // Uneven calls (SPEC §5 `executed`): some come 3 or 13
                // steps after the last instead of E = 8, so t_s and δ leave
                // the multiples of V.
                let executed = match i % 5 {
                    2 => Some(3),
                    4 => Some(13),
                    _ => None,
                };
                let mut this = o.get();
                this.prompt = ids;
                this.executed = executed;
                let got = ep.step_with_noise(&this, &o.noise).unwrap();
                let want = reference
                    .step(&RefObservation {
                        images: &o.images,
                        camera_available: &o.cams,
                        state: &o.state,
                        noise: &o.noise,
                        prompt: ids,
                        executed,
                    })
                    .unwrap();
                let want_kind = match want.kind {
                    RefKind::Slow => CallKind::Slow,
                    RefKind::Fast => CallKind::Fast,
                };
                assert_eq!((got.kind, got.t), (want_kind, want.t), "{label}");
                let [vp, vs, vf] = ep.last_views().unwrap();
                assert_eq!(vp, want.view_p, "{label}: view p");
                assert_eq!(vs, want.view_s, "{label}: view s");
                assert_eq!(vf, want.view_f, "{label}: view f");
                let scale = want.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                assert_close(
                    &format!("{label}: action"),
                    &got.actions,
                    &want.actions,
                    |_| 1e-3 * scale,
                );
                let [sp, ss, sf] = ep.scores_by_age().unwrap();
                for (name, g, r) in [
                    ("p", &sp, &want.scores_p),
                    ("s", &ss, &want.scores_s),
                    ("f", &sf, &want.scores_f),
                ] {
                    let r: Vec<&Vec<Vec<f32>>> = r.iter().flatten().collect();
                    assert_eq!(g.len(), r.len(), "{label}: {name} blocks");
                    for (age, (gb, rb)) in g.iter().zip(r).enumerate() {
                        assert_eq!(gb.len(), rb.len(), "{label}: {name} block {age}: layers");
                        for (l, (gl, rl)) in gb.iter().zip(rb).enumerate() {
                            let what = format!("{label}: {name} block {age} layer {l}: score");
                            assert_close(&what, gl, rl, |y| 1e-5 + 1e-3 * y.abs());
                        }
                    }
                }
            }
        }
    }
}

/// RMSNorms fused into the GEMMs after them (the default) give the episode
/// of norms run as kernels of their own, up to f32 rounding: the same call
/// kinds, views and actions; and each call submits one dispatch fewer per
/// norm (the VLM's `2L − 1`, the expert's `2L + 1` per Euler step).
#[test]
fn fused_norms_equal_norms_apart() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 7);
    let steps = EngineOptions::default().steps;
    let vlm_norms = 2 * cfg.vlm.depth - 1;
    let solve_norms = steps * (2 * cfg.expert.depth + 1);
    for b in backends() {
        let load = |fuse| {
            let opts = ModelOptions {
                fuse_norms: Some(fuse),
                ..F32
            };
            Engine::load(b.gpu(), &w, &EngineOptions::default(), opts).unwrap()
        };
        let (fused, apart) = (load(true), load(false));
        let mut ef = fused.start_episode(&[3, 1, 4]).unwrap();
        let mut ea = apart.start_episode(&[3, 1, 4]).unwrap();
        let ((fs, ff), (as_, af)) = (ef.dispatches_per_call(), ea.dispatches_per_call());
        assert_eq!(
            (as_ - fs, af - ff),
            (vlm_norms + solve_norms, solve_norms),
            "{}: dispatches saved per slow and fast call",
            b.name
        );
        for (i, o) in obs.iter().enumerate() {
            let label = format!("{} call {i}", b.name);
            let got = ef.step_with_noise(&o.get(), &o.noise).unwrap();
            let want = ea.step_with_noise(&o.get(), &o.noise).unwrap();
            assert_eq!((got.kind, got.t), (want.kind, want.t), "{label}");
            assert_eq!(
                ef.last_views().unwrap(),
                ea.last_views().unwrap(),
                "{label}: views"
            );
            let scale = want.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert_close(
                &format!("{label}: action"),
                &got.actions,
                &want.actions,
                |_| 1e-4 * scale,
            );
        }
    }
}

/// A call's own ids encode its slow block: a slow call with other ids acts
/// otherwise from then on; ids brought by a fast call change nothing in it
/// (its block keeps the anchor's) and take effect at the next slow call;
/// bad ids are refused and change nothing.
#[test]
fn per_call_prompts_take_effect_at_slow_calls() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 7);
    let opts = EngineOptions::default();
    let other = [4u32, 44, 144];
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &opts, F32).unwrap();
        let (e, v) = (engine.options().e, engine.options().v);
        let slow: Vec<bool> = (0..obs.len()).map(|i| (i * e) % v == 0).collect();
        let (first_fast, next_slow) = (1, slow.iter().skip(1).position(|&s| s).unwrap() + 1);
        assert!(!slow[first_fast] && next_slow < obs.len());
        let run = |at: Option<usize>| {
            let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
            let mut out = Vec::new();
            for (i, o) in obs.iter().enumerate() {
                let mut this = o.get();
                if Some(i) == at {
                    this.prompt = Some(&other);
                }
                out.push(ep.step_with_noise(&this, &o.noise).unwrap().actions);
            }
            out
        };
        let base = run(None);
        let at_slow = run(Some(0));
        assert_ne!(
            at_slow[0], base[0],
            "{}: a slow call encodes its own ids",
            b.name
        );
        let at_fast = run(Some(first_fast));
        assert_eq!(
            at_fast[..next_slow],
            base[..next_slow],
            "{}: until the next slow call",
            b.name
        );
        assert_ne!(
            at_fast[next_slow], base[next_slow],
            "{}: ids of a fast call take effect at the next slow call",
            b.name
        );
        // Bad ids: refused, nothing changed.
        let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
        for (ids, what) in [
            (vec![], "empty"),
            (vec![1; cfg.instruction_slots + 1], "instruction slots"),
            (vec![cfg.vlm.vocab as u32], "vocab"),
        ] {
            let mut this = obs[0].get();
            this.prompt = Some(&ids);
            let e = ep
                .step_with_noise(&this, &obs[0].noise)
                .unwrap_err()
                .to_string();
            assert!(e.contains(what), "{}: {e} lacks {what}", b.name);
        }
        assert_eq!(ep.t(), 0);
        assert_eq!(
            ep.step_with_noise(&obs[0].get(), &obs[0].noise)
                .unwrap()
                .actions,
            base[0]
        );
    }
}

/// Camera frames as cameras give them (uint8 HWC of any size, a different
/// one per camera, growing and shrinking) equal their openpi-resized images
/// given in model space — the GPU resize writes each camera in its place,
/// an absent frame is black (−1) — and a frame size that stays the same
/// creates no buffers; bad frames are refused and change nothing.
#[test]
fn frames_equal_their_resized_images() {
    use d2vla::engine::Frame;
    use d2vla::kernels::resize;
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let side = cfg.vision.image_size;
    let obs = observations(&cfg, 5);
    let sizes = [(37, 61), (56, 56), (120, 30)];
    let frames: Vec<Vec<Vec<u8>>> = (0..obs.len())
        .map(|i| {
            let mut rng = Rng::new(70 + i as u64);
            sizes
                .iter()
                .map(|&(h, wd)| {
                    (0..h * wd * 3)
                        .map(|_| (rng.next_u64() >> 56) as u8)
                        .collect()
                })
                .collect()
        })
        .collect();
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let mut by_frames = engine.start_episode(&[1, 2, 3]).unwrap();
        let mut by_images = engine.start_episode(&[1, 2, 3]).unwrap();
        for (i, o) in obs.iter().enumerate() {
            let mut images = Vec::new();
            let mut given = Vec::new();
            for (c, &(h, wd)) in sizes.iter().enumerate() {
                if o.cams[c] {
                    images.extend(resize::reference(&frames[i][c], h, wd, side).unwrap());
                    given.push(Frame::new(&frames[i][c], h, wd));
                } else {
                    images.extend(std::iter::repeat_n(-1.0f32, 3 * side * side));
                    given.push(Frame::absent());
                }
            }
            let before = b.gpu().buffers_created();
            let got = by_frames
                .step_with_noise(&Observation::frames(given, &o.cams, &o.state), &o.noise)
                .unwrap();
            if i > 0 {
                assert_eq!(
                    b.gpu().buffers_created(),
                    before,
                    "{}: call {i} made buffers",
                    b.name
                );
            }
            let want = by_images
                .step_with_noise(&Observation::new(&images, &o.cams, &o.state), &o.noise)
                .unwrap();
            let scale = want.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert_close(
                &format!("{} call {i}", b.name),
                &got.actions,
                &want.actions,
                |_| 1e-4 * scale,
            );
        }
        // Bad frames: refused, the episode unchanged.
        let o = &obs[0];
        let f = &frames[0];
        let t = by_frames.t();
        let good = |c: usize| Frame::new(&f[c], sizes[c].0, sizes[c].1);
        let big = vec![0u8; 3];
        for (given, cams, what) in [
            (vec![good(0), good(1)], [true; 3], "2 frames for 3 cameras"),
            (
                vec![good(0), Frame::new(&f[1][1..], 56, 56), good(2)],
                [true; 3],
                "bytes",
            ),
            (
                vec![good(0), Frame::new(&[], 0, 5), good(2)],
                [true; 3],
                "each side must be",
            ),
            (
                vec![good(0), Frame::new(&big, 1, 8193), good(2)],
                [true; 3],
                "8192",
            ),
            (
                vec![good(0), Frame::absent(), good(2)],
                [true; 3],
                "no frame",
            ),
        ] {
            let e = by_frames
                .step_with_noise(&Observation::frames(given, &cams, &o.state), &o.noise)
                .unwrap_err()
                .to_string();
            assert!(e.contains(what), "{}: '{e}' lacks '{what}'", b.name);
        }
        assert_eq!(by_frames.t(), t);
    }
}

/// No buffer is created per call once an episode runs: the recorded passes
/// and the kept staging buffer serve every call (GPU memory stays flat).
#[test]
fn calls_create_no_buffers() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 9);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let mut ep = engine.start_episode(&[1, 2]).unwrap();
        let step = |ep: &mut d2vla::engine::Episode<'_>, o: &Obs| ep.step(&o.get()).unwrap();
        for o in &obs[..3] {
            step(&mut ep, o);
        }
        let before = b.gpu().buffers_created();
        for o in &obs[3..] {
            step(&mut ep, o);
        }
        assert_eq!(
            b.gpu().buffers_created(),
            before,
            "{}: buffers created during calls",
            b.name
        );
    }
}

/// One recording serves every ring slot: the prefill and the adapter read
/// their slots from a table written per call, so the dispatches an episode
/// records do not grow with the memories' capacities, and a call submits
/// exactly its pass (SigLIP and the pass's stages).
#[test]
fn one_recording_serves_every_slot() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    for b in backends() {
        let recorded = |n_slow: usize, n_fast: usize| {
            let opts = EngineOptions {
                n_slow,
                n_fast,
                ..Default::default()
            };
            let engine = Engine::load(b.gpu(), &w, &opts, F32).unwrap();
            let ep = engine.start_episode(&[1, 2]).unwrap();
            let (slow, fast) = ep.dispatches_per_call();
            (ep.recorded_dispatches(), slow, fast)
        };
        let (small, slow, fast) = recorded(2, 1);
        let (large, slow_l, fast_l) = recorded(6, 4);
        assert_eq!(
            small, large,
            "{}: dispatches recorded for 2/1 vs 6/4 slots",
            b.name
        );
        assert_eq!(
            (slow, fast),
            (slow_l, fast_l),
            "{}: dispatches per call",
            b.name
        );
        // SigLIP is shared by the passes: recorded once, submitted by both.
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let siglip = d2vla::engine::model::siglip::Siglip::new(engine.model())
            .unwrap()
            .pass()
            .len();
        assert_eq!(
            small,
            slow + fast - siglip,
            "{}: recorded = SigLIP + slow pass + fast pass",
            b.name
        );
    }
}

fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// A long episode keeps GPU memory flat (no buffer is created after the
/// first calls) and host memory flat: after warm-up the episode's two
/// halves each add to the resident size, and the smaller of the two must be
/// under 4 MiB (a leak grows both; another test of this binary allocating
/// at the same time, as 8 run at once, grows one). Every backend is held
/// meanwhile, so no other GPU work runs in the process. `D2VLA_SOAK_CALLS`
/// sets the length (default 120 in the suite; the issue's 1,000-call run
/// is `D2VLA_SOAK_CALLS=1000`).
#[test]
fn long_episode_keeps_memory_flat() {
    let calls: usize = std::env::var("D2VLA_SOAK_CALLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(120);
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 6);
    let all = backends();
    let half = 12 + calls.saturating_sub(12) / 2;
    for b in all.iter() {
        // f32 weights: the pipelines every other test here compiled (bf16
        // models are checked in model.rs; memory does not depend on it).
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
        let (mut buffers, mut rss, mut rss_half) = (0, 0, 0);
        let mut latency = Vec::with_capacity(calls);
        for i in 0..calls {
            let o = &obs[i % obs.len()];
            let chunk = ep.step(&o.get()).unwrap();
            latency.push(chunk.latency.as_secs_f64());
            assert!(
                chunk.actions.iter().all(|a| a.is_finite()),
                "{} call {i}",
                b.name
            );
            if i == 12 {
                buffers = b.gpu().buffers_created();
                rss = resident_bytes().unwrap_or(0);
            }
            if i == half {
                rss_half = resident_bytes().unwrap_or(0);
            }
            if i % 20 == 0 {
                eprintln!("{} call {i}: resident {:?}", b.name, resident_bytes());
            }
        }
        assert_eq!(
            b.gpu().buffers_created(),
            buffers,
            "{}: GPU buffers created during the episode",
            b.name
        );
        if let Some(end) = resident_bytes() {
            let halves = [rss_half.saturating_sub(rss), end.saturating_sub(rss_half)];
            let grown = halves[0].min(halves[1]);
            assert!(
                grown < 4 << 20,
                "{}: host memory grew by {halves:?} bytes in the two halves of {calls} calls",
                b.name
            );
            eprintln!(
                "{}: {calls} calls, host resident growth after warm-up {halves:?} bytes",
                b.name
            );
        }
        let [sp, ss, sf] = ep.scores_by_age().unwrap();
        for s in sp.iter().chain(&ss).chain(&sf).flatten().flatten() {
            assert!(s.is_finite() && (0.0..=1.0).contains(s));
        }
        // Latency stays stable: the median of the last third is within 3×
        // that of the second third (3× leaves room for a shared machine's
        // throttling; a leak or a growing pass would show as a steady climb).
        let third = calls / 3;
        if third >= 10 {
            let median = |v: &[f64]| {
                let mut v = v.to_vec();
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let (mid, last) = (
                median(&latency[third..2 * third]),
                median(&latency[2 * third..]),
            );
            assert!(
                last < 3.0 * mid,
                "{}: median latency rose from {mid:.4} s to {last:.4} s",
                b.name
            );
        }
    }
}

/// A profiled call reports every stage's time and computes what an
/// unprofiled call computes.
#[test]
fn profiled_calls_time_each_stage() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 2);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let want = run_episode(&engine, &obs);
        let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
        for (i, o) in obs.iter().enumerate() {
            let (chunk, profile) = ep.step_profiled(&o.get(), &o.noise).unwrap();
            assert_eq!(chunk.actions, want[i], "{} call {i}", b.name);
            let stages = &profile.stages;
            assert_eq!(profile.gpu_clock, b.gpu().has_timestamps());
            let names: Vec<&str> = stages.iter().map(|(n, _)| *n).collect();
            let block = if i == 0 { "vlm prefill" } else { "adapter" };
            assert!(
                names.contains(&"siglip")
                    && names.contains(&"expert solve")
                    && names.contains(&block),
                "{names:?}"
            );
            // Every stage did measurable work, and the stages fit in the call.
            for (name, t) in stages {
                assert!(
                    *t > std::time::Duration::ZERO,
                    "{} call {i}: stage {name} took {t:?}",
                    b.name
                );
            }
            let sum: std::time::Duration = stages.iter().map(|(_, t)| *t).sum();
            assert!(
                sum <= chunk.latency,
                "{} call {i}: stages {sum:?} > the call's {:?}",
                b.name,
                chunk.latency
            );
        }
    }
}

/// `full-kv` equals `d2vla` at ratio 1.0 without budgets; robot units go
/// through the norm stats (relative joints get the state added).
#[test]
fn full_kv_equals_ratio_one_and_robot_units() {
    use d2vla::engine::{NormStats, PerConsumer};
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 4);
    for b in backends() {
        let full = Engine::load(
            b.gpu(),
            &w,
            &EngineOptions {
                mode: Mode::FullKv,
                ..Default::default()
            },
            F32,
        )
        .unwrap();
        let one = EngineOptions {
            ratio: PerConsumer::all(1.0),
            ..Default::default()
        };
        let ratio1 = Engine::load(b.gpu(), &w, &one, F32).unwrap();
        assert_eq!(
            run_episode(&full, &obs),
            run_episode(&ratio1, &obs),
            "{}",
            b.name
        );
        let stats = NormStats::from_json(
            r#"{"norm_stats": {"state": {"q01": [-1, -1, 0], "q99": [1, 1, 1]}, "actions": {"q01": [-2, -2, 0], "q99": [2, 2, 1]}}}"#,
            vec![true, true, false],
        )
        .unwrap();
        let mut ep = ratio1.start_episode(&[5, 6, 7]).unwrap();
        let mut model_ep = ratio1.start_episode(&[5, 6, 7]).unwrap();
        let raw = [0.5f32, -0.25, 0.75];
        let robot = ep
            .step_robot(&obs[0].images, &obs[0].cams, &raw, &stats)
            .unwrap();
        let state = stats.normalize_state(&raw, cfg.action_dim).unwrap();
        let model = model_ep
            .step(&Observation::new(&obs[0].images, &obs[0].cams, &state))
            .unwrap();
        assert_eq!(robot.actions.len(), cfg.action_horizon * 3);
        assert_eq!(robot.execute().len(), one.resolve(&cfg).unwrap().e * 3);
        for h in 0..cfg.action_horizon {
            let a = &model.actions[h * cfg.action_dim..];
            let want = [
                (a[0] + 1.0) / 2.0 * 4.000001 - 2.0 + 0.5,
                (a[1] + 1.0) / 2.0 * 4.000001 - 2.0 - 0.25,
                (a[2] + 1.0) / 2.0 * 1.000001,
            ];
            for (j, want) in want.iter().enumerate() {
                assert!(
                    (robot.actions[h * 3 + j] - want).abs() < 1e-4,
                    "{} h {h} dim {j}",
                    b.name
                );
            }
        }
        assert!(ep
            .step_robot(&obs[1].images, &obs[1].cams, &[0.0, f32::NAN, 0.0], &stats)
            .is_err());
    }
}

/// The engine is `Send + Sync` and episodes are `Send`: two episodes
/// stepped from two threads give what they give stepped in turn.
#[test]
fn episodes_on_two_threads_equal_episodes_in_turn() {
    fn assert_send_sync<T: Send + Sync>() {}
    fn assert_send<T: Send>() {}
    assert_send_sync::<Engine>();
    assert_send::<d2vla::engine::Episode<'static>>();
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 4);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let want = run_episode(&engine, &obs);
        let (a, c) = std::thread::scope(|s| {
            let t1 = s.spawn(|| run_episode(&engine, &obs));
            let t2 = s.spawn(|| run_episode(&engine, &obs));
            (t1.join().unwrap(), t2.join().unwrap())
        });
        assert_eq!(a, want, "{}", b.name);
        assert_eq!(c, want, "{}", b.name);
    }
}

/// A lost device surfaces as an error on the next call, not a panic, and a
/// new engine works in the same process afterwards.
#[test]
fn device_loss_is_an_error_and_the_engine_can_be_rebuilt() {
    use d2vla::kernels::{Gpu, GpuOptions};
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 2);
    for b in backends() {
        let backend = b.gpu().info().backend;
        let opts = GpuOptions {
            backends: Some(backend.into()),
            ..GpuOptions::from_env()
        };
        let gpu = Gpu::with_options(&opts).unwrap();
        // The device is this test's own and is lost before its first call:
        // without a warm-up (same results: warm_up.rs) it compiles nothing.
        let engine =
            Engine::load_with_warm_up(&gpu, &w, &EngineOptions::default(), F32, false).unwrap();
        let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
        gpu.destroy_device();
        let err = ep
            .step_with_noise(&obs[0].get(), &obs[0].noise)
            .unwrap_err()
            .to_string();
        assert!(
            err.to_lowercase().contains("lost") || err.to_lowercase().contains("destroy"),
            "{}: {err}",
            b.name
        );
        drop(ep);
        drop(engine);
        // A new engine (here on the test binary's shared device, whose
        // pipelines are compiled once for every test) works after the loss.
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let want = run_episode(&engine, &obs);
        assert!(want.iter().flatten().all(|a| a.is_finite()), "{}", b.name);
    }
}

/// Non-finite actions are refused with a numerics error, never returned:
/// here from a checkpoint whose action head holds a NaN.
#[test]
fn non_finite_actions_are_an_error() {
    let cfg = ModelConfig::tiny();
    let mut w = weights(&cfg);
    w.tensors.get_mut("action_out_proj.bias").unwrap().data[3] = f32::NAN;
    let obs = observations(&cfg, 2);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let mut ep = engine.start_episode(&[5, 6, 7]).unwrap();
        let err = ep
            .step_with_noise(&obs[0].get(), &obs[0].noise)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("numerics") && err.contains("non-finite"),
            "{}: {err}",
            b.name
        );
    }
}

/// Reading the views and scores back after every call (what the demo, the
/// bench and traced replays do) creates no buffer either.
#[test]
fn trace_reads_create_no_buffers() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let obs = observations(&cfg, 6);
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &EngineOptions::default(), F32).unwrap();
        let mut ep = engine.start_episode(&[1, 2]).unwrap();
        ep.step(&obs[0].get()).unwrap();
        let before = b.gpu().buffers_created();
        for o in &obs[1..] {
            ep.step(&o.get()).unwrap();
            let [vp, vs, vf] = ep.last_views().unwrap();
            assert!(!(vp.is_empty() && vs.is_empty() && vf.is_empty()));
            ep.scores_by_age().unwrap();
        }
        assert_eq!(
            b.gpu().buffers_created(),
            before,
            "{}: buffers created by trace reads",
            b.name
        );
    }
}
