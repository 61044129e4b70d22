//! Real-time chunking (SPEC §10) against openpi's own JAX π0.5 run with the
//! authors' `realtime_action` and `jax.vjp`: the episode files in
//! `tests/fixtures/rtc/` (made by `make_fixtures.py` there; no Python here)
//! hold the inputs, the RTC keys of SPEC §9 and the expected actions of each
//! call. Six cases: the four schedules, delays 0 to 5, prefix ends below and
//! above the delay, β 1 and 5, a masked camera; each file's call 0 is a plain
//! call (`rtc_delay` −1: openpi's `sample_actions`).
//!
//! The CPU reference runs them here (the GPU engine's replay of them:
//! `rtc_gpu.rs`), with the files' own checks and how a file records a
//! call's prefix.

use std::path::PathBuf;

use d2vla::engine::reference::episode::{RefEpisode, RefObservation};
use d2vla::engine::{Checkpoint, EpisodeFile, Images};
use safetensors::SafeTensors;

/// The tolerance of the issue: JAX f32 against the f32/f64 reference.
const TOL: f32 = 2e-4;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rtc")
}

fn cases() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(fixtures())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("case_") && n.ends_with(".safetensors"))
        })
        .collect();
    v.sort();
    v
}

fn expected(path: &PathBuf) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensor("expected_actions")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn reference_guided_solve_equals_openpi_jax_vjp() {
    let w = Checkpoint::open(fixtures().join("model.safetensors"), None)
        .unwrap()
        .to_host()
        .unwrap();
    let cfg = w.config.clone();
    let n = cfg.action_horizon * cfg.action_dim;
    let cases = cases();
    assert!(cases.len() >= 6, "{} cases", cases.len());
    let (mut schedules, mut delays, mut masked) = (Vec::new(), Vec::new(), false);
    for path in &cases {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let file = EpisodeFile::read(path).unwrap();
        file.check_model(&cfg, &name).unwrap();
        assert!(file.has_rtc(), "{name}");
        let want = expected(path);
        let mut ep = RefEpisode::new(&w, &file.options, file.prompt()).unwrap();
        for i in 0..file.calls {
            let obs = file.observation(i);
            let Images::Model(images) = obs.images else {
                panic!("{name}: model-space images expected");
            };
            let cams: Vec<bool> = obs.camera_available.to_vec();
            masked |= cams.contains(&false);
            let prefix = file.rtc_prefix(i);
            if let Some(p) = &prefix {
                schedules.push(file.options.rtc_schedule);
                delays.push((p.delay, p.end));
            }
            let got = ep
                .step_guided(
                    &RefObservation {
                        images,
                        camera_available: &cams,
                        state: obs.state,
                        noise: file.noise(i),
                        prompt: obs.prompt,
                        executed: obs.executed,
                    },
                    prefix,
                )
                .unwrap();
            let err = got
                .actions
                .iter()
                .zip(&want[i * n..(i + 1) * n])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            println!(
                "{name} call {i} ({}): max |reference − JAX| = {err:.2e}",
                if prefix.is_some() { "guided" } else { "plain" }
            );
            assert!(err <= TOL, "{name} call {i}: max |Δ| = {err}");
        }
    }
    // The cases cover what the issue asks for.
    for s in d2vla::engine::rtc::Schedule::NAMES {
        assert!(schedules.iter().any(|x| x.name() == s), "schedule {s}");
    }
    for d in 0..=5 {
        assert!(delays.iter().any(|&(x, _)| x == d), "delay {d}");
    }
    assert!(delays.iter().any(|&(d, e)| e < d) && delays.iter().any(|&(d, e)| e > d));
    assert!(masked, "a masked camera");
}

#[test]
fn bad_rtc_keys_and_options_are_errors_naming_them() {
    let path = &cases()[0];
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let options = meta.metadata().clone().unwrap();
    // Rewrite the file with one tensor or option replaced.
    let rewrite = |name: &str, data: Option<Vec<u8>>, shape: Vec<usize>, opts: Option<&str>| {
        let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .filter(|(k, _)| k != name || data.is_some())
            .map(|(k, t)| {
                if k == name {
                    (k, t.dtype(), shape.clone(), data.clone().unwrap())
                } else {
                    (k, t.dtype(), t.shape().to_vec(), t.data().to_vec())
                }
            })
            .collect();
        owned.sort_by(|a, b| a.0.cmp(&b.0));
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = owned
            .iter()
            .map(|(k, d, s, b)| {
                (
                    k.clone(),
                    safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
                )
            })
            .collect();
        let mut meta = options.clone();
        if let Some(o) = opts {
            meta.insert("d2vla.options".into(), o.into());
        }
        let bytes = safetensors::serialize(views, &Some(meta)).unwrap();
        EpisodeFile::from_bytes(&bytes, "f").map(|_| ())
    };
    let i32s = |v: &[i32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    type Case<'a> = (
        &'a str,
        Option<Vec<u8>>,
        Vec<usize>,
        Option<&'a str>,
        &'a [&'a str],
    );
    let cases: Vec<Case> = vec![
        (
            "rtc_delay",
            Some(i32s(&[-1, 11])),
            vec![2],
            None,
            &["rtc_delay", "call 1", "11"],
        ),
        (
            "rtc_delay",
            Some(i32s(&[-2, 3])),
            vec![2],
            None,
            &["rtc_delay", "-2"],
        ),
        (
            "rtc_prefix_end",
            Some(i32s(&[0, 12])),
            vec![2],
            None,
            &["rtc_prefix_end", "12"],
        ),
        (
            "rtc_prefix_end",
            Some(i32s(&[0, 1, 2])),
            vec![3],
            None,
            &["rtc_prefix_end", "[3]"],
        ),
        (
            "rtc_prefix_end",
            None,
            vec![],
            None,
            &["rtc_prefix_end", "missing"],
        ),
        (
            "rtc_prev_actions",
            Some(vec![0; 2 * 9 * 32 * 4]),
            vec![2, 9, 32],
            None,
            &["rtc_prev_actions", "[2, 9, 32]"],
        ),
        (
            "",
            None,
            vec![],
            Some(r#"{"rtc_schedule": "cosine"}"#),
            &["rtc_schedule", "cosine"],
        ),
    ];
    for (name, data, shape, opts, words) in cases {
        let e = rewrite(name, data, shape, opts).unwrap_err().to_string();
        for w in words {
            assert!(e.contains(w), "{name}: {e:?} does not name {w:?}");
        }
    }
    // β is checked against the model with the other options.
    let w = Checkpoint::open(fixtures().join("model.safetensors"), None)
        .unwrap()
        .to_host()
        .unwrap();
    for beta in ["0", "-1"] {
        let json = format!(r#"{{"mode": "single-frame", "rtc_max_guidance": {beta}}}"#);
        let o = d2vla::engine::EngineOptions::from_json(&json).unwrap();
        let e = o.resolve(&w.config).unwrap_err().to_string();
        assert!(e.contains("rtc_max_guidance"), "{e}");
    }
}

/// `EpisodeFile::push` records a call's prefix (`Observation::with_rtc`):
/// the calls before the first prefix, and those after without one, get
/// `rtc_delay` −1; the keys survive a write and a read; a bad prefix is an
/// error naming it, and leaves the file as it was.
#[test]
fn push_records_each_calls_prefix() {
    use d2vla::engine::rtc::RtcPrefix;
    use d2vla::engine::{EngineOptions, ModelConfig, Observation};
    let cfg = ModelConfig::tiny();
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let n = cfg.cameras * 3 * cfg.vision.image_size * cfg.vision.image_size;
    let images = vec![0.25f32; n];
    let avail = vec![true; cfg.cameras];
    let state = vec![0.5f32; d];
    let noise = vec![0.1f32; h * d];
    let prev: Vec<f32> = (0..h * d).map(|i| i as f32 / 100.0).collect();
    let mut file = EpisodeFile::new(EngineOptions::default(), &[3, 1, 4], &cfg);
    let obs = || Observation::new(&images, &avail, &state);
    let prefix = |delay, end| RtcPrefix {
        actions: &prev,
        delay,
        end,
    };
    file.push(&obs(), &noise).unwrap();
    assert!(file.rtc.is_none(), "a plain call gave the file RTC keys");
    file.push(&obs().with_rtc(Some(prefix(2, h - 3))), &noise)
        .unwrap();
    file.push(&obs(), &noise).unwrap();
    let err = file
        .push(&obs().with_rtc(Some(prefix(h + 1, h))), &noise)
        .unwrap_err()
        .to_string();
    assert!(err.contains("call 3") && err.contains("delay"), "{err}");
    assert_eq!(file.calls, 3, "a refused call was counted");
    let path =
        std::env::temp_dir().join(format!("d2vla-rtc-push-{}.safetensors", std::process::id()));
    file.write(&path).unwrap();
    let back = EpisodeFile::read(&path);
    let _ = std::fs::remove_file(&path);
    let back = back.unwrap();
    assert_eq!(back.rtc, file.rtc);
    let rtc = back.rtc.as_ref().expect("the RTC keys were not written");
    assert_eq!(rtc.delay, [-1, 2, -1]);
    assert_eq!(rtc.prefix_end, [0, h as i32 - 3, 0]);
    assert!(back.rtc_prefix(0).is_none() && back.rtc_prefix(2).is_none());
    let p = back.rtc_prefix(1).unwrap();
    assert_eq!((p.actions, p.delay, p.end), (&prev[..], 2, h - 3));
    assert_eq!(&rtc.prev_actions[..h * d], &vec![0.0; h * d][..]);
}
