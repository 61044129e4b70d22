//! Episode files and replay (SPEC §9) at `tiny`, on both software backends:
//! a file written by the library replays to exactly what stepping the same
//! episode through the API gives; the trace has the SPEC's shapes and
//! padding; the CLI writes the same file; every bad file is an error naming
//! the tensor.

use crate::common;

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::replay::OPTIONS_KEY;
use d2vla::engine::{
    replay, write_checkpoint, CallKind, Engine, EngineOptions, EpisodeFile, EpisodeImages, Frame,
    Mode, Observation, Prompts, StoreDType,
};
use d2vla::kernels::DType;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

const F32: ModelOptions = ModelOptions {
    matmul_dtype: DType::F32,
    fuse_norms: None,
};

fn weights(cfg: &ModelConfig) -> HostWeights {
    let mut w = HostWeights::random(cfg, 77).unwrap();
    // Fresh adapters refine nothing; perturbed ones make the fast calls differ.
    w.perturb_adapter_heads(78, 1.0);
    w
}

/// A temporary path removed on drop.
struct TempPath(PathBuf);

impl TempPath {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("d2vla-replay-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempPath(dir.join(name))
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// `calls` calls of random observations; camera 1 drops out on calls 2 and 3.
fn episode_file(cfg: &ModelConfig, options: EngineOptions, calls: usize) -> EpisodeFile {
    let side = cfg.vision.image_size;
    let mut file = EpisodeFile::new(options, &[5, 6, 7, 8], cfg);
    for i in 0..calls {
        let mut rng = Rng::new(500 + i as u64);
        let images = rng.vec(cfg.cameras * 3 * side * side, 1.0);
        let cams: Vec<bool> = (0..cfg.cameras)
            .map(|c| !(c == 1 && (i == 2 || i == 3)))
            .collect();
        let state = rng.vec(cfg.action_dim, 1.0);
        let noise = rng.vec(cfg.action_horizon * cfg.action_dim, 1.0);
        file.push(
            &d2vla::engine::Observation::new(&images, &cams, &state),
            &noise,
        )
        .unwrap();
    }
    file
}

/// Reads a tensor of an output file: dtype, shape, raw bytes.
fn tensor<'a>(st: &'a SafeTensors<'a>, name: &str) -> (Dtype, Vec<usize>, &'a [u8]) {
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("output has no {name}"));
    (t.dtype(), t.shape().to_vec(), t.data())
}

fn as_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn as_i32(b: &[u8]) -> Vec<i32> {
    b.chunks_exact(4)
        .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// The replay of a file written and read back by the library equals the
/// same episode stepped through the API, bit for bit on the same adapter:
/// actions, kinds, steps, and the trace's views and scores call by call.
/// The output file has the SPEC's tensors, dtypes and shapes, −1 padding
/// where a consumer did not run or a view was shorter than the longest,
/// and −1 scores where no block is stored.
#[test]
fn replay_equals_stepping_the_episode_and_traces_by_age() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    // 8 calls at E = 8, V = 24: slow at 0, 3, 6; the slow memory fills.
    let calls = 8;
    let file = episode_file(&cfg, EngineOptions::default(), calls);
    let path = TempPath::new("episode.safetensors");
    file.write(&path.0).unwrap();
    let back = EpisodeFile::read(&path.0).unwrap();
    // One prompt for every call is stored as [n]: the writer's S is not kept.
    assert_eq!(back.slots, 4);
    let back = EpisodeFile {
        slots: file.slots,
        ..back
    };
    assert_eq!(back, file, "the episode file does not round-trip");
    let (l, p) = (cfg.vlm.depth, cfg.block_len());
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &back.options, F32).unwrap();
        let out = replay(&engine, &back, true).unwrap();
        let (n_slow, n_fast) = (engine.options().n_slow, engine.options().n_fast);

        // The same episode through the API.
        let mut ep = engine.start_episode(file.prompt()).unwrap();
        let mut views = Vec::new();
        let mut scores = Vec::new();
        for i in 0..calls {
            let chunk = ep
                .step_with_noise(&file.observation(i), file.noise(i))
                .unwrap();
            let h = cfg.action_horizon * cfg.action_dim;
            assert_eq!(
                out.actions[i * h..(i + 1) * h]
                    .iter()
                    .map(|a| a.to_bits())
                    .collect::<Vec<_>>(),
                chunk
                    .actions
                    .iter()
                    .map(|a| a.to_bits())
                    .collect::<Vec<_>>(),
                "{}: call {i}: replayed actions differ from the API's",
                b.name
            );
            assert_eq!(
                (out.kind[i], out.t[i]),
                (chunk.kind, chunk.t),
                "{}: call {i}",
                b.name
            );
            views.push(ep.last_views().unwrap());
            scores.push(ep.scores_by_age().unwrap());
        }
        assert_eq!(out.kind.iter().filter(|k| **k == CallKind::Slow).count(), 3);

        let trace = out.trace.as_ref().unwrap();
        for g in 0..3 {
            let longest = views.iter().map(|v| v[g].len()).max().unwrap();
            assert_eq!(trace.max_len[g], longest, "{}: consumer {g}", b.name);
            assert!(longest > 0);
        }
        // Through the output file, as another tool reads it.
        let bytes = out.to_bytes(&back.options).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(
            EngineOptions::from_json(&meta.metadata().as_ref().unwrap()[OPTIONS_KEY]).unwrap(),
            back.options
        );
        let (dt, shape, data) = tensor(&st, "actions");
        assert_eq!(
            (dt, shape),
            (Dtype::F32, vec![calls, cfg.action_horizon, cfg.action_dim])
        );
        assert_eq!(as_f32(data), out.actions);
        let (dt, shape, data) = tensor(&st, "kind");
        assert_eq!((dt, shape), (Dtype::U8, vec![calls]));
        assert_eq!(data, &[0, 1, 1, 0, 1, 1, 0, 1]);
        let (dt, shape, data) = tensor(&st, "t");
        assert_eq!((dt, shape), (Dtype::I32, vec![calls]));
        assert_eq!(
            as_i32(data),
            (0..calls as i32).map(|i| i * 8).collect::<Vec<_>>()
        );

        for (g, name) in ["view_p", "view_s", "view_f"].into_iter().enumerate() {
            let (dt, shape, data) = tensor(&st, name);
            let max = trace.max_len[g];
            assert_eq!((dt, &shape), (Dtype::I32, &vec![calls, max, 2]), "{name}");
            let v = as_i32(data);
            for (i, call_views) in views.iter().enumerate() {
                let row = &v[i * max * 2..(i + 1) * max * 2];
                let want: Vec<i32> = call_views[g]
                    .iter()
                    .flat_map(|&(a, s)| [a as i32, s as i32])
                    .collect();
                assert_eq!(&row[..want.len()], &want[..], "{}: {name} call {i}", b.name);
                assert!(
                    row[want.len()..].iter().all(|&x| x == -1),
                    "{}: {name} call {i}: padding",
                    b.name
                );
                let ran = match out.kind[i] {
                    CallKind::Slow => g < 2,
                    CallKind::Fast => g == 2,
                };
                if !ran {
                    assert!(
                        row.iter().all(|&x| x == -1),
                        "{}: {name} call {i} did not run",
                        b.name
                    );
                }
                if g == 0 {
                    assert!(want.chunks(2).all(|e| e[0] >= 1), "view_p starts at age 1");
                }
            }
        }
        for (g, name) in ["scores_p", "scores_s", "scores_f"].into_iter().enumerate() {
            let cap = if g < 2 { n_slow } else { n_fast };
            let (dt, shape, data) = tensor(&st, name);
            assert_eq!((dt, shape), (Dtype::F32, vec![calls, cap, l, p]), "{name}");
            let s = as_f32(data);
            for (i, by_age) in scores.iter().enumerate() {
                let blocks = &by_age[g];
                for age in 0..cap {
                    let at = ((i * cap + age) * l) * p;
                    let got = &s[at..at + l * p];
                    match blocks.get(age) {
                        Some(block) => {
                            let want: Vec<f32> = block.iter().flatten().copied().collect();
                            assert_eq!(got, &want[..], "{}: {name} call {i} age {age}", b.name);
                        }
                        None => assert!(
                            got.iter().all(|&x| x == -1.0),
                            "{}: {name} call {i} age {age}: no block",
                            b.name
                        ),
                    }
                }
            }
        }
        // After the third slow call the slow memory holds three blocks and the FIFO one.
        assert_eq!(scores[6][0].len(), 3);
        assert_eq!(scores[7][2].len(), 1);
    }
}

/// Modes from the file's options: single-frame never runs `f` (view_f has
/// max_len 0, scores_f all −1, N_slow 1); full-kv reads every history slot;
/// a file without options replays at the defaults.
/// An episode of camera frames (uint8 HWC, resized by the engine) and
/// per-call prompts (π0.5's state prompt changes every call; some calls
/// keep the last ids): written by the library as `images_u8` and
/// `prompt_tokens [calls, S]`, it reads back equal and replays bit for bit
/// to stepping the original inputs through the API — an absent frame of an
/// unavailable camera is stored as openpi's zeros and gives the same.
#[test]
fn replay_of_frames_and_per_call_prompts_equals_stepping_them() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let (calls, h, wd) = (7, 37, 61);
    let mut inputs: Vec<Inputs> = Vec::new();
    for i in 0..calls {
        let mut rng = Rng::new(900 + i as u64);
        let frames: Vec<Vec<u8>> = (0..cfg.cameras)
            .map(|_| {
                (0..h * wd * 3)
                    .map(|_| (rng.next_u64() >> 56) as u8)
                    .collect()
            })
            .collect();
        let cams: Vec<bool> = (0..cfg.cameras).map(|c| !(c == 2 && i == 4)).collect();
        let state = rng.vec(cfg.action_dim, 1.0);
        let noise = rng.vec(cfg.action_horizon * cfg.action_dim, 1.0);
        let ids: Option<Vec<u32>> =
            (i % 3 != 1).then(|| (0..2 + i % 5).map(|k| (3 + 13 * i + k) as u32).collect());
        inputs.push((frames, cams, state, noise, ids));
    }
    type Inputs = (
        Vec<Vec<u8>>,
        Vec<bool>,
        Vec<f32>,
        Vec<f32>,
        Option<Vec<u32>>,
    );
    fn obs(x: &Inputs, h: usize, wd: usize) -> Observation<'_> {
        let (frames, cams, state, _, ids) = x;
        let frames = frames
            .iter()
            .zip(cams)
            .map(|(f, &c)| match c {
                true => Frame::new(f, h, wd),
                false => Frame::absent(),
            })
            .collect();
        let mut o = Observation::frames(frames, cams, state);
        o.prompt = ids.as_deref();
        o
    }
    let mut file = EpisodeFile::new(EngineOptions::default(), &[1, 2], &cfg);
    for x in &inputs {
        file.push(&obs(x, h, wd), &x.3).unwrap();
    }
    let bytes = file.to_bytes().unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (dt, shape, data) = tensor(&st, "images_u8");
    assert_eq!((dt, shape), (Dtype::U8, vec![calls, cfg.cameras, h, wd, 3]));
    let at = ((4 * cfg.cameras + 2) * h * wd * 3)..((4 * cfg.cameras + 3) * h * wd * 3);
    assert!(
        data[at].iter().all(|&b| b == 0),
        "an absent frame is stored as zeros"
    );
    assert!(st.tensor("images").is_err());
    let (dt, shape, data) = tensor(&st, "prompt_tokens");
    assert_eq!(
        (dt, shape),
        (Dtype::I32, vec![calls, cfg.instruction_slots])
    );
    let rows = as_i32(data);
    let s = cfg.instruction_slots;
    assert_eq!(
        &rows[..s],
        &[3, 4, -1, -1, -1, -1, -1, -1],
        "call 0's ids, −1 after"
    );
    assert_eq!(
        &rows[s..2 * s],
        &rows[..s],
        "call 1 keeps the ids of call 0"
    );
    let back = EpisodeFile::from_bytes(&bytes, "ep").unwrap();
    assert_eq!(back, file);
    assert!(matches!(back.prompts, Prompts::PerCall { .. }));
    for b in backends() {
        let engine = Engine::load(b.gpu(), &w, &back.options, F32).unwrap();
        let out = replay(&engine, &back, false).unwrap();
        let mut ep = engine.start_episode(&[1, 2]).unwrap();
        let n = cfg.action_horizon * cfg.action_dim;
        for (i, x) in inputs.iter().enumerate() {
            let chunk = ep.step_with_noise(&obs(x, h, wd), &x.3).unwrap();
            let bits = |v: &[f32]| v.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&out.actions[i * n..(i + 1) * n]),
                bits(&chunk.actions),
                "{} call {i}",
                b.name
            );
        }
    }
}

#[test]
fn replay_takes_the_mode_from_the_file() {
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    for b in backends() {
        let sf = episode_file(
            &cfg,
            EngineOptions {
                mode: Mode::SingleFrame,
                ..Default::default()
            },
            3,
        );
        let engine = Engine::load(b.gpu(), &w, &sf.options, F32).unwrap();
        let out = replay(&engine, &sf, true).unwrap();
        assert!(out.kind.iter().all(|k| *k == CallKind::Slow));
        let tr = out.trace.as_ref().unwrap();
        assert_eq!((tr.max_len[2], tr.n_slow), (0, 1), "{}", b.name);
        assert!(tr.views[2].is_empty() && tr.scores[2].iter().all(|&x| x == -1.0));
        let bytes = out.to_bytes(&sf.options).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(tensor(&st, "view_f").1, vec![3, 0, 2]);
        assert_eq!(
            tensor(&st, "scores_p").1,
            vec![3, 1, cfg.vlm.depth, cfg.block_len()]
        );
        // Every call of single-frame is a fresh episode's first call.
        let h = cfg.action_horizon * cfg.action_dim;
        for i in 0..3 {
            let mut ep = engine.start_episode(sf.prompt()).unwrap();
            let a = ep
                .step_with_noise(&sf.observation(i), sf.noise(i))
                .unwrap()
                .actions;
            assert_eq!(
                &out.actions[i * h..(i + 1) * h],
                &a[..],
                "{}: single-frame call {i}",
                b.name
            );
        }

        // full-kv: the s view of the second slow call is the whole first block plus the current one.
        let fk = episode_file(
            &cfg,
            EngineOptions {
                mode: Mode::FullKv,
                ..Default::default()
            },
            4,
        );
        let engine = Engine::load(b.gpu(), &w, &fk.options, F32).unwrap();
        let out = replay(&engine, &fk, true).unwrap();
        let tr = out.trace.unwrap();
        let valid = |cams: usize| cams * cfg.tokens_per_camera() + fk.prompt().len();
        let row = &tr.views[1][3 * tr.max_len[1] * 2..4 * tr.max_len[1] * 2];
        let entries = row.chunks(2).filter(|e| e[0] >= 0).count();
        // Call 0 saw every camera, call 3 lost camera 1.
        assert_eq!(entries, valid(3) + valid(2), "{}", b.name);

        // An engine loaded with other options refuses the file.
        let e = replay(&engine, &sf, false).unwrap_err().to_string();
        assert!(e.contains("options"), "{e}");
    }
}

/// Rewrites one tensor of a good file (or the metadata) and expects an
/// error that names it.
#[test]
fn bad_episode_files_are_errors_naming_the_tensor() {
    let cfg = ModelConfig::tiny();
    let good = episode_file(&cfg, EngineOptions::default(), 3)
        .to_bytes()
        .unwrap();
    let st = SafeTensors::deserialize(&good).unwrap();
    let meta = HashMap::from([(OPTIONS_KEY.to_string(), EngineOptions::default().to_json())]);
    /// A tensor as written: dtype, shape, bytes.
    type Raw = (Dtype, Vec<usize>, Vec<u8>);
    /// `None`: keep the tensor; `Some(None)`: drop it; `Some(Some(t))`: replace it.
    type Edit = Box<dyn Fn(&str, &TensorView) -> Option<Option<Raw>>>;
    let rebuild = |edit: &Edit, meta: &HashMap<String, String>| -> Vec<u8> {
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, t) in st.tensors() {
            match edit(&name, &t) {
                None => owned.push((name, t.dtype(), t.shape().to_vec(), t.data().to_vec())),
                Some(None) => {}
                Some(Some((dt, shape, data))) => owned.push((name, dt, shape, data)),
            }
        }
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, &Some(meta.clone())).unwrap()
    };
    let only = |target: &'static str, f: fn(&TensorView) -> Raw| -> Edit {
        Box::new(move |name, t| (name == target).then(|| Some(f(t))))
    };
    let remove = |target: &'static str| -> Edit {
        Box::new(move |name, _| (name == target).then_some(None))
    };
    let cases: Vec<(&str, Edit, &[&str])> = vec![
        ("missing tensor", remove("noise"), &["noise", "missing"]),
        (
            "wrong dtype",
            only("state", |t| {
                (
                    Dtype::F16,
                    t.shape().to_vec(),
                    t.data()[..t.data().len() / 2].to_vec(),
                )
            }),
            &["state", "F16", "F32"],
        ),
        (
            "wrong rank",
            only("images", |t| {
                (
                    Dtype::F32,
                    vec![t.shape()[0], t.data().len() / 4 / t.shape()[0]],
                    t.data().to_vec(),
                )
            }),
            &["images", "dimensions"],
        ),
        (
            "call counts disagree",
            only("noise", |t| {
                let per = t.data().len() / t.shape()[0];
                (
                    Dtype::F32,
                    vec![2, t.shape()[1], t.shape()[2]],
                    t.data()[..2 * per].to_vec(),
                )
            }),
            &["noise", "2 calls", "state has 3"],
        ),
        (
            "camera counts disagree",
            only("camera_available", |_| (Dtype::U8, vec![3, 2], vec![1; 6])),
            &["camera_available", "2 cameras", "images has 3"],
        ),
        (
            "NaN image",
            only("images", |t| {
                let mut d = t.data().to_vec();
                d[4 * 100..4 * 101].copy_from_slice(&f32::NAN.to_le_bytes());
                (Dtype::F32, t.shape().to_vec(), d)
            }),
            &["images", "NaN", "finite"],
        ),
        (
            "infinite noise",
            only("noise", |t| {
                let mut d = t.data().to_vec();
                let n = d.len();
                d[n - 4..].copy_from_slice(&f32::INFINITY.to_le_bytes());
                (Dtype::F32, t.shape().to_vec(), d)
            }),
            &["noise", "inf"],
        ),
        (
            "flag not 0 or 1",
            only("camera_available", |t| {
                let mut d = t.data().to_vec();
                d[4] = 7;
                (Dtype::U8, t.shape().to_vec(), d)
            }),
            &["camera_available", "7", "call 1, camera 1"],
        ),
        (
            "no camera",
            only("camera_available", |t| {
                let mut d = t.data().to_vec();
                d[3..6].fill(0);
                (Dtype::U8, t.shape().to_vec(), d)
            }),
            &["camera_available", "call 1"],
        ),
        (
            "negative token",
            only("prompt_tokens", |_| {
                (
                    Dtype::I32,
                    vec![2],
                    [1i32, -4].iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            }),
            &["prompt_tokens", "-4"],
        ),
        (
            "empty prompt",
            only("prompt_tokens", |_| (Dtype::I32, vec![0], vec![])),
            &["prompt_tokens", "empty"],
        ),
        (
            "non-square images",
            only("images", |t| {
                let s = t.shape();
                (
                    Dtype::F32,
                    vec![s[0], s[1], 3, s[3] * 2, s[4] / 2],
                    t.data().to_vec(),
                )
            }),
            &["images", "square"],
        ),
        (
            "prompt_tokens of rank 3",
            only("prompt_tokens", |_| {
                (Dtype::I32, vec![3, 1, 1], vec![1; 12])
            }),
            &["prompt_tokens", "3 dimensions", "[n] or [calls, S]"],
        ),
        (
            "per-call prompts for other calls",
            only("prompt_tokens", |_| (Dtype::I32, vec![2, 2], vec![1; 16])),
            &["prompt_tokens", "2 calls", "state has 3"],
        ),
        (
            "a per-call prompt empty",
            only("prompt_tokens", |_| {
                let v = [1i32, 2, -1, -1, -1, -1, 3, -1, -1];
                (
                    Dtype::I32,
                    vec![3, 3],
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            }),
            &["prompt_tokens", "call 1", "empty"],
        ),
        (
            "an id after the −1",
            only("prompt_tokens", |_| {
                let v = [1i32, 2, -1, 4, -1, 5, 3, -1, -1];
                (
                    Dtype::I32,
                    vec![3, 3],
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            }),
            &["prompt_tokens", "call 1", "after the −1"],
        ),
        (
            "a negative per-call id",
            only("prompt_tokens", |_| {
                let v = [1i32, 2, -1, 4, -7, -1, 3, -1, -1];
                (
                    Dtype::I32,
                    vec![3, 3],
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            }),
            &["prompt_tokens", "call 1", "-7"],
        ),
        (
            "noise width differs from state",
            only("noise", |t| {
                let s = t.shape();
                (
                    Dtype::F32,
                    vec![s[0], s[1] * 2, s[2] / 2],
                    t.data().to_vec(),
                )
            }),
            &["noise", "D as in state"],
        ),
    ];
    for (what, edit, needles) in &cases {
        let bytes = rebuild(edit, &meta);
        let e = EpisodeFile::from_bytes(&bytes, "ep.safetensors")
            .expect_err(what)
            .to_string();
        assert!(e.contains("ep.safetensors"), "{what}: {e}");
        for n in *needles {
            assert!(e.contains(n), "{what}: '{e}' lacks '{n}'");
        }
    }
    // Frames: both forms at once, a wrong layout, a zero or huge side.
    let frames = |shape: Vec<usize>, with_images: bool| -> Vec<u8> {
        let n: usize = shape.iter().product();
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .filter(|(name, _)| with_images || name != "images")
            .map(|(name, t)| (name, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
            .collect();
        owned.push(("images_u8".into(), Dtype::U8, shape, vec![7; n]));
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, &Some(meta.clone())).unwrap()
    };
    let ok = EpisodeFile::from_bytes(&frames(vec![3, 3, 5, 9, 3], false), "ep").unwrap();
    assert!(matches!(
        ok.images,
        EpisodeImages::Frames {
            height: 5,
            width: 9,
            ..
        }
    ));
    ok.check_model(&cfg, "ep").unwrap();
    for (shape, with_images, needles) in [
        (vec![3, 3, 5, 9, 3], true, &["images_u8", "both"][..]),
        (
            vec![3, 3, 3, 5, 9],
            false,
            &["images_u8", "[calls, C, h, w, 3]"],
        ),
        (vec![3, 3, 0, 9, 3], false, &["images_u8", "8192"]),
        (vec![3, 3, 8193, 1, 3], false, &["images_u8", "8192"]),
        (
            vec![3, 2, 5, 9, 3],
            false,
            &["camera_available", "images_u8 has 2"],
        ),
    ] {
        let e = EpisodeFile::from_bytes(&frames(shape.clone(), with_images), "ep")
            .unwrap_err()
            .to_string();
        for n in needles {
            assert!(e.contains(n), "{shape:?}: '{e}' lacks '{n}'");
        }
    }
    let none: Edit = Box::new(|_, _| None);
    // Options that do not parse, or contradict each other.
    let bad_meta = HashMap::from([(OPTIONS_KEY.to_string(), r#"{"mode": "fast"}"#.to_string())]);
    let e = EpisodeFile::from_bytes(&rebuild(&none, &bad_meta), "ep")
        .unwrap_err()
        .to_string();
    assert!(e.contains("d2vla.options") && e.contains("fast"), "{e}");
    let contradict = HashMap::from([(OPTIONS_KEY.to_string(), r#"{"V": 20, "E": 8}"#.to_string())]);
    let file = EpisodeFile::from_bytes(&rebuild(&none, &contradict), "ep").unwrap();
    let e = file.check_model(&cfg, "ep").unwrap_err().to_string();
    assert!(e.contains("d2vla.options") && e.contains("multiple"), "{e}");
    // Not a model's shapes.
    let e = EpisodeFile::from_bytes(&good, "ep")
        .unwrap()
        .check_model(&ModelConfig::pi05(), "ep")
        .unwrap_err()
        .to_string();
    assert!(e.contains("images") && e.contains("224"), "{e}");
    let mut many = cfg.clone();
    many.cameras = 4;
    let e = EpisodeFile::from_bytes(&good, "ep")
        .unwrap()
        .check_model(&many, "ep")
        .unwrap_err()
        .to_string();
    assert!(e.contains("3 cameras") && e.contains("has 4"), "{e}");
    let big_token = only("prompt_tokens", |_| {
        (Dtype::I32, vec![1], 300i32.to_le_bytes().to_vec())
    });
    let e = EpisodeFile::from_bytes(&rebuild(&big_token, &meta), "ep")
        .unwrap()
        .check_model(&cfg, "ep")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("prompt_tokens") && e.contains("vocabulary"),
        "{e}"
    );
    // Not safetensors at all, and truncated.
    for bytes in [
        b"definitely not safetensors".to_vec(),
        good[..good.len() - 10].to_vec(),
        Vec::new(),
    ] {
        let e = EpisodeFile::from_bytes(&bytes, "ep")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ep") && e.contains("safetensors"), "{e}");
    }
    // A missing file.
    let e = EpisodeFile::read("/nonexistent/ep.safetensors")
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/ep.safetensors"), "{e}");
}

/// `d2vla replay` writes what the library's replay gives on the same
/// backend (weights in f32, bit for bit), with the trace; bad input is a
/// `d2vla: …` message and a failing exit, never a panic.
#[test]
fn cli_replay_writes_the_library_replay() {
    let bin = env!("CARGO_BIN_EXE_d2vla");
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let ckpt = TempPath::new("ckpt.safetensors");
    write_checkpoint(&ckpt.0, &w, StoreDType::F32).unwrap();
    let file = episode_file(&cfg, EngineOptions::default(), 4);
    let ep = TempPath::new("cli-episode.safetensors");
    file.write(&ep.0).unwrap();
    for b in backends() {
        let backend = b.name.split(' ').next().unwrap();
        let out = TempPath::new(&format!("cli-out-{backend}.safetensors"));
        let run = Command::new(bin)
            .args([
                "replay",
                "--trace",
                "--weights",
                "f32",
                "--backend",
                backend,
                "--checkpoint",
            ])
            .arg(&ckpt.0)
            .arg("--episode")
            .arg(&ep.0)
            .arg("--out")
            .arg(&out.0)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(
            run.status.success(),
            "{}: {}\n{stdout}",
            b.name,
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(
            stdout.contains("replayed 4 calls (2 slow, 2 fast"),
            "{stdout}"
        );
        let engine = Engine::load(b.gpu(), &w, &file.options, F32).unwrap();
        let want = replay(&engine, &file, true).unwrap();
        assert!(
            stdout.contains(&format!("{:#018x}", want.checksum())),
            "{stdout}"
        );
        let bytes = std::fs::read(&out.0).unwrap();
        assert_eq!(
            bytes,
            want.to_bytes(&file.options).unwrap(),
            "{}: the CLI's file differs from the library's",
            b.name
        );
    }
    // Bad input: a clear message and a failing exit.
    let garbage = TempPath::new("garbage.safetensors");
    std::fs::write(&garbage.0, b"\x10\0\0\0\0\0\0\0{not json}      ").unwrap();
    let out = TempPath::new("never.safetensors");
    let cases: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (
            vec!["--episode".into(), garbage.0.clone().into()],
            "safetensors",
        ),
        (
            vec!["--episode".into(), "/nonexistent/e.safetensors".into()],
            "/nonexistent/e.safetensors",
        ),
    ];
    for (args, needle) in cases {
        let run = Command::new(bin)
            .args(["replay", "--out"])
            .arg(&out.0)
            .arg("--checkpoint")
            .arg(&ckpt.0)
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success());
        assert!(
            err.starts_with("d2vla: ") && err.contains(needle) && !err.contains("panicked"),
            "{err}"
        );
        assert!(!out.0.exists());
    }
    let run = Command::new(bin)
        .args([
            "replay",
            "--checkpoint",
            "/nonexistent/c.safetensors",
            "--episode",
        ])
        .arg(&ep.0)
        .arg("--out")
        .arg(&out.0)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success()
            && err.starts_with("d2vla: ")
            && err.contains("/nonexistent/c.safetensors"),
        "{err}"
    );
}

/// A replay's errors keep their kind (and name the call): a lost device is
/// the GPU error it is, not a problem of the episode file; non-finite
/// actions from a broken checkpoint are a numerics error; bad input in a
/// call stays an input error.
#[test]
fn replay_keeps_the_error_kind() {
    use d2vla::engine::EngineError;
    use d2vla::kernels::{Gpu, GpuOptions};
    let cfg = ModelConfig::tiny();
    let w = weights(&cfg);
    let file = episode_file(&cfg, EngineOptions::default(), 2);
    for b in backends() {
        let opts = GpuOptions {
            backends: Some(b.gpu().info().backend.into()),
            ..GpuOptions::from_env()
        };
        let gpu = Gpu::with_options(&opts).unwrap();
        // The device is lost before any call: a warm-up would compile every
        // pipeline on it for nothing.
        let engine = Engine::load_with_warm_up(&gpu, &w, &file.options, F32, false).unwrap();
        gpu.destroy_device();
        let err = replay(&engine, &file, false).unwrap_err();
        assert!(matches!(err, EngineError::Gpu(_)), "{}: {err:?}", b.name);
    }
    let b = common::first_backend();
    let mut nan = w.clone();
    nan.tensors.get_mut("action_out_proj.bias").unwrap().data[3] = f32::NAN;
    let engine = Engine::load(b.gpu(), &nan, &file.options, F32).unwrap();
    let err = replay(&engine, &file, false).unwrap_err();
    assert!(
        matches!(&err, EngineError::Numerics(m) if m.starts_with("call 0: ")),
        "{}: {err:?}",
        b.name
    );
    // A state that is not finite, written past the file reader's checks.
    let mut bad = file.clone();
    bad.state[cfg.action_dim + 1] = f32::NAN;
    let engine = Engine::load(b.gpu(), &w, &bad.options, F32).unwrap();
    let err = replay(&engine, &bad, false).unwrap_err();
    assert!(
        matches!(&err, EngineError::Input(m) if m.starts_with("call 1: ")),
        "{}: {err:?}",
        b.name
    );
}
