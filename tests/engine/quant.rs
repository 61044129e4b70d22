//! Quantized checkpoints (SPEC §11): `quantize_checkpoint` writes them, a
//! file that breaks §11 is an error naming the tensor, and the engine on a
//! quantized file is the f32 engine on the dequantized values, and the
//! engine quantizing at load is the file's, bit for bit, in every mode.

use crate::common;

use std::path::{Path, PathBuf};

use common::{backends, Rng};
use d2vla::engine::checkpoint::{quantize_checkpoint, Checkpoint, QUANT_KEY};
use d2vla::engine::layout::{token_table_names, HostWeights};
use d2vla::engine::model::ModelOptions;
use d2vla::engine::model::WeightSource;
use d2vla::engine::rtc::RtcPrefix;
use d2vla::engine::ModelConfig;
use d2vla::engine::{write_checkpoint, Engine, EngineOptions, Mode, Observation, StoreDType};
use d2vla::kernels::gemm::quant::{QuantRows, Scheme};
use d2vla::kernels::tensor::round_bf16;
use d2vla::kernels::DType;

fn dir() -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("quant");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `tiny` f32 checkpoint (adapter heads perturbed, so the fast path
/// computes something) and its int8 and int4 files, written once.
fn files() -> (PathBuf, PathBuf, PathBuf) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    let d = dir();
    let (f, i8p, i4p) = (
        d.join("tiny-f32.safetensors"),
        d.join("tiny-int8.safetensors"),
        d.join("tiny-int4.safetensors"),
    );
    ONCE.call_once(|| {
        let mut w = HostWeights::random(&ModelConfig::tiny(), 5).unwrap();
        w.perturb_adapter_heads(6, 1.0);
        write_checkpoint(&f, &w, StoreDType::F32).unwrap();
        let src = Checkpoint::open(&f, None).unwrap();
        quantize_checkpoint(&src, Scheme::Int8, 0, &i8p).unwrap();
        quantize_checkpoint(&src, Scheme::Int4, 0, &i4p).unwrap();
    });
    (f, i8p, i4p)
}

#[test]
fn quantize_writes_spec_11_with_the_records_kept() {
    let (f, i8p, i4p) = files();
    let src = Checkpoint::open(&f, None).unwrap();
    for (path, scheme, group) in [(&i8p, Scheme::Int8, 128), (&i4p, Scheme::Int4, 32)] {
        // The config record kept: opens without a preset.
        let q = Checkpoint::open(path, None).unwrap();
        let rec = q.quant().unwrap();
        assert_eq!((rec.scheme, rec.group), (scheme, group));
        assert!(q.unused_tensors().is_empty(), "{:?}", q.unused_tensors());
        let name =
            "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight";
        let shape = src.shape_of(name).unwrap().to_vec();
        let want = QuantRows::quantize(
            &src.read_f32(name).unwrap(),
            shape[0],
            shape[1],
            scheme,
            group,
        )
        .unwrap();
        assert_eq!(q.read_quant(name).unwrap().unwrap(), want, "{name}");
        // Embeddings, norms and biases as they were.
        for n in [&token_table_names()[0], "action_in_proj.bias"] {
            assert!(q.read_quant(n).unwrap().is_none(), "{n}");
            assert_eq!(q.read_f32(n).unwrap(), src.read_f32(n).unwrap(), "{n}");
        }
        // Quantizing a quantized file is refused.
        let e =
            quantize_checkpoint(&q, Scheme::Int8, 0, dir().join("twice.safetensors")).unwrap_err();
        assert!(e.to_string().contains("already quantized"), "{e}");
    }
}

/// lerobot's layout (every name under `model.`, the time MLP as
/// `action_time_mlp_*`) and openpi's (the token table only as `lm_head`,
/// no config record: named by a preset) quantize under their own names,
/// and the quantized file opens the same way.
#[test]
fn quantize_keeps_lerobot_and_openpi_names() {
    let (f, _, _) = files();
    let src = Checkpoint::open(&f, None).unwrap();
    let lerobot = edited(
        &f,
        "lerobot.safetensors",
        |h| {
            let m = h.as_object_mut().unwrap();
            let names: Vec<String> = m.keys().filter(|k| *k != "__metadata__").cloned().collect();
            for n in names {
                let v = m.remove(&n).unwrap();
                let n = n.replace("time_mlp_", "action_time_mlp_");
                m.insert(format!("model.{n}"), v);
            }
        },
        |_, _| {},
    );
    let table = token_table_names();
    let openpi = edited(
        &f,
        "openpi.safetensors",
        |h| {
            let m = h.as_object_mut().unwrap();
            m.remove("__metadata__");
            let v = m.remove(&table[0]).unwrap();
            m.insert(table[1].clone(), v);
        },
        |_, _| {},
    );
    for (path, preset, stored) in [
        (&lerobot, None, format!("model.{DOWN}")),
        (&openpi, Some("tiny"), DOWN.to_string()),
    ] {
        let c = Checkpoint::open(path, preset).unwrap();
        let out = dir().join(format!("q-{}", path.file_name().unwrap().to_string_lossy()));
        quantize_checkpoint(&c, Scheme::Int4, 0, &out).unwrap();
        let q = Checkpoint::open(&out, preset).unwrap();
        assert_eq!(q.stored_name_of(DOWN).unwrap(), stored);
        assert_eq!(
            q.read_quant(DOWN).unwrap(),
            Checkpoint::open(i4(), None)
                .unwrap()
                .read_quant(DOWN)
                .unwrap()
        );
        assert_eq!(
            q.read_f32(&table[0]).unwrap(),
            src.read_f32(&table[0]).unwrap()
        );
        assert!(q.unused_tensors().is_empty(), "{:?}", q.unused_tensors());
    }
}

fn i4() -> PathBuf {
    files().2
}

/// The file with its header JSON changed by `edit` and its data by `data`.
fn edited(
    from: &Path,
    to: &str,
    edit: impl Fn(&mut serde_json::Value),
    data: impl Fn(&mut [u8], &serde_json::Value),
) -> PathBuf {
    let bytes = std::fs::read(from).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let mut body = bytes[8 + n..].to_vec();
    data(&mut body, &header);
    edit(&mut header);
    let mut json = header.to_string();
    while !(8 + json.len()).is_multiple_of(8) {
        json.push(' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(json.as_bytes());
    out.extend_from_slice(&body);
    let path = dir().join(to);
    std::fs::write(&path, out).unwrap();
    path
}

const DOWN: &str =
    "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight";
const UP: &str = "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight";

#[test]
fn a_file_that_breaks_spec_11_is_an_error_naming_the_tensor() {
    let (_, i8p, i4p) = files();
    // The quant record set to `v`, or removed.
    let meta = |v: Option<&'static str>| {
        move |h: &mut serde_json::Value| {
            let m = h["__metadata__"].as_object_mut().unwrap();
            match v {
                Some(v) => m.insert(QUANT_KEY.into(), v.into()),
                None => m.remove(QUANT_KEY),
            };
        }
    };
    let none = |_: &mut [u8], _: &serde_json::Value| {};
    let swap = |name: String| {
        move |h: &mut serde_json::Value| {
            let s = h[&name]["shape"].as_array_mut().unwrap();
            s.swap(0, 1);
        }
    };
    let scale = format!("{DOWN}.scale");
    let cases: Vec<(PathBuf, Vec<&str>)> = vec![
        (
            edited(
                &i8p,
                "bad-scale-shape.safetensors",
                swap(scale.clone()),
                none,
            ),
            vec![&scale, "expected F32 [64, 1]", "found F32 [1, 64]"],
        ),
        (
            edited(&i4p, "bad-u8-shape.safetensors", swap(UP.to_string()), none),
            vec![UP, "expected U8 [128, 32]", "found U8 [32, 128]"],
        ),
        (
            edited(&i8p, "no-record.safetensors", meta(None), none),
            vec![
                "patch_embedding.weight",
                "no d2vla.quant record",
                "expected F32",
                "I8",
            ],
        ),
        (
            edited(
                &i8p,
                "bad-scheme.safetensors",
                meta(Some(r#"{"scheme":"int3","group":128}"#)),
                none,
            ),
            vec![QUANT_KEY, "found \"int3\""],
        ),
        (
            edited(
                &i4p,
                "group-0.safetensors",
                meta(Some(r#"{"scheme":"int4","group":0}"#)),
                none,
            ),
            vec![QUANT_KEY, "found 0"],
        ),
    ];
    for (path, wants) in &cases {
        let e = Checkpoint::open(path, None).unwrap_err().to_string();
        for w in wants {
            assert!(e.contains(w), "{}: {e:?} lacks {w:?}", path.display());
        }
    }
    // A scale that is not finite: found when the weight is read (the
    // engine's load), naming the scale tensor.
    let nan = |body: &mut [u8], h: &serde_json::Value| {
        let at = h[format!("{DOWN}.scale")]["data_offsets"][0]
            .as_u64()
            .unwrap() as usize;
        body[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    };
    let p = edited(&i8p, "nan-scale.safetensors", |_| {}, nan);
    let c = Checkpoint::open(&p, None).unwrap();
    let e = c.read_quant(DOWN).unwrap_err().to_string();
    assert!(
        e.contains(&scale) && e.contains("NaN") && e.contains("expected a finite"),
        "{e}"
    );
}

/// A call's images, camera flags, state and noise.
type Obs = (Vec<f32>, Vec<bool>, Vec<f32>, Vec<f32>);

fn observations(cfg: &ModelConfig, n: usize) -> Vec<Obs> {
    let side = cfg.vision.image_size;
    (0..n)
        .map(|i| {
            let mut rng = Rng::new(500 + i as u64);
            (
                rng.vec(cfg.cameras * 3 * side * side, 1.0),
                (0..cfg.cameras).map(|c| !(c == 2 && i == 2)).collect(),
                rng.vec(cfg.action_dim, 1.0),
                rng.vec(cfg.action_horizon * cfg.action_dim, 1.0),
            )
        })
        .collect()
}

/// Every call's actions of a 4-call episode in each mode; calls 1 and 3
/// are guided by real-time chunking (SPEC §10: the previous chunk shifted by
/// `E` as the prefix, `d` 2, `e` H − 2), so the backward GEMMs run on the
/// quantized weights too.
fn episode_actions(engine: &mut Engine, cfg: &ModelConfig) -> Vec<Vec<f32>> {
    let obs = observations(cfg, 4);
    let mut out = Vec::new();
    for mode in [Mode::D2vla, Mode::FullKv, Mode::SingleFrame] {
        engine
            .set_options(&EngineOptions {
                mode,
                ..Default::default()
            })
            .unwrap();
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        let e = engine.options().e.min(h);
        let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
        let mut prefix = vec![0.0f32; h * d];
        for (i, (images, cams, state, noise)) in obs.iter().enumerate() {
            let obs = Observation {
                rtc: (i % 2 == 1).then_some(RtcPrefix {
                    actions: &prefix,
                    delay: 2,
                    end: h - 2,
                }),
                ..Observation::new(images, cams, state)
            };
            let chunk = ep.step_with_noise(&obs, noise).unwrap();
            // The next call's prefix: this chunk from its executed E on.
            prefix = chunk.actions[e * d..].to_vec();
            prefix.resize(h * d, 0.0);
            out.push(chunk.actions);
        }
    }
    out
}

/// `d2vla plan --checkpoint FILE --json`: the weights and the total in bytes.
fn plan(file: &Path, weights: Option<&str>) -> (u64, u64) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_d2vla"));
    cmd.args(["plan", "--json", "--checkpoint"]).arg(file);
    if let Some(w) = weights {
        cmd.args(["--weights", w]);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    (
        v["weights_bytes"].as_u64().unwrap(),
        v["total_bytes"].as_u64().unwrap(),
    )
}

fn load(b: &common::Backend, src: &dyn WeightSource, dtype: DType) -> Engine {
    let opts = ModelOptions {
        matmul_dtype: dtype,
        fuse_norms: None,
    };
    Engine::load_with_warm_up(b.gpu(), src, &EngineOptions::default(), opts, false).unwrap()
}

/// The proof of SPEC §11 loading, on both backends and in every mode.
#[test]
fn a_quantized_engine_is_the_f32_engine_on_its_dequantized_values() {
    let (f, i8p, i4p) = files();
    let cfg = ModelConfig::tiny();
    let plain = Checkpoint::open(&f, None).unwrap();
    for b in backends() {
        for (path, scheme) in [(&i8p, Scheme::Int8), (&i4p, Scheme::Int4)] {
            let file = Checkpoint::open(path, None).unwrap();
            let label = format!("{} {}", b.name, scheme.name());
            let mut from_file = load(b, &file, DType::BF16);
            let got = episode_actions(&mut from_file, &cfg);
            // Quantized at load: the same engine, bit for bit.
            let mut at_load = load(b, &plain, scheme.dtype(0));
            assert_eq!(
                at_load.model().weights.quant,
                from_file.model().weights.quant
            );
            assert_eq!(
                episode_actions(&mut at_load, &cfg),
                got,
                "{label}: at load vs the file"
            );
            drop(at_load);
            // The f32 engine on q · scale (the token table as the bf16 it is held in).
            let mut host = file.to_host().unwrap();
            let table = host.tensors.get_mut(&token_table_names()[0]).unwrap();
            table.data.iter_mut().for_each(|v| *v = round_bf16(*v));
            let mut reference = load(b, &host, DType::F32);
            let want = episode_actions(&mut reference, &cfg);
            let mut worst = 0f32;
            for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
                worst = worst.max((g - w).abs());
            }
            eprintln!("{label}: max |quantized − f32 on q·scale| = {worst:e}");
            assert!(worst <= 1e-4, "{label}: {worst}");
            // Another format than the file's is an error naming both; the
            // device and the engine loaded before stay usable.
            let other = if scheme == Scheme::Int8 {
                Scheme::Int4
            } else {
                Scheme::Int8
            };
            for asked in [other.dtype(0), DType::F32] {
                let opts = ModelOptions {
                    matmul_dtype: asked,
                    fuse_norms: None,
                };
                let e = Engine::load_with_warm_up(
                    b.gpu(),
                    &file,
                    &EngineOptions::default(),
                    opts,
                    false,
                );
                let e = e.err().unwrap().to_string();
                assert!(e.contains(scheme.name()) && e.contains("asked for"), "{e}");
            }
            assert_eq!(
                episode_actions(&mut from_file, &cfg),
                got,
                "{label}: after a refused load"
            );
            // `d2vla plan` on the file and on the f32 checkpoint at f32: the
            // GPU memory the engine reports, within 5 %.
            for (engine, file, weights) in [
                (&mut from_file, path, None),
                (&mut reference, &f, Some("f32")),
            ] {
                engine.set_options(&EngineOptions::default()).unwrap();
                let mem = engine.start_episode(&[1]).unwrap().memory();
                let (planned_weights, planned) = plan(file, weights);
                let ratio = planned as f64 / mem.total() as f64;
                eprintln!(
                    "{label} {weights:?}: plan {planned} B (weights {planned_weights}), engine {} B (weights {}): {ratio:.4}",
                    mem.total(),
                    mem.weights
                );
                assert!(
                    (0.95..=1.05).contains(&ratio),
                    "{label} {weights:?}: {ratio}"
                );
            }
        }
    }
}

/// The actions' distance of int8 and int4 engines to the f32 engine on
/// openpi's tiny config (`tests/fixtures/openpi-tiny.config.json`, random
/// weights: a figure, not a pass/fail; it depends on the weights), and the
/// proof there: the int8 and int4 engines equal the f32 engine on `q · scale`
/// to 1e-4. Slow (three engines at 224×224 cameras): `--ignored`.
#[test]
#[ignore]
fn int8_and_int4_distance_to_f32_on_openpi_tiny() {
    use d2vla::engine::checkpoint::{out_in, quantizable};
    use d2vla::engine::layout::tensor_specs;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/openpi-tiny.config.json");
    let cfg = ModelConfig::from_json(&std::fs::read_to_string(path).unwrap()).unwrap();
    let host = HostWeights::random(&cfg, 11).unwrap();
    let obs = observations(&cfg, 2);
    let run = |engine: &Engine| -> Vec<f32> {
        let mut ep = engine.start_episode(&[1, 2, 3]).unwrap();
        obs.iter()
            .flat_map(|(images, cams, state, noise)| {
                ep.step_with_noise(&Observation::new(images, cams, state), noise)
                    .unwrap()
                    .actions
            })
            .collect()
    };
    let one = common::first_backend();
    let b = &*one;
    let f32_actions = run(&load(b, &host, DType::F32));
    let rms = |v: &[f32]| (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt();
    for scheme in [Scheme::Int8, Scheme::Int4] {
        let got = run(&load(b, &host, scheme.dtype(0)));
        let diff: Vec<f32> = got.iter().zip(&f32_actions).map(|(a, b)| a - b).collect();
        let max = diff.iter().fold(0f32, |m, d| m.max(d.abs()));
        eprintln!(
            "{} {}: actions vs f32: max |Δ| {max:.4}, RMS Δ {:.4} (RMS of the f32 actions {:.4}, relative {:.4})",
            b.name,
            scheme.name(),
            rms(&diff),
            rms(&f32_actions),
            rms(&diff) / rms(&f32_actions)
        );
        // The proof: the f32 engine on q · scale (the table in bf16).
        let mut deq = host.clone();
        for spec in tensor_specs(&cfg).iter().filter(|s| quantizable(s)) {
            let t = deq.tensors.get_mut(&spec.name).unwrap();
            let (rows, k) = out_in(spec);
            let g = scheme.default_group();
            t.data = QuantRows::quantize(&t.data, rows, k, scheme, g)
                .unwrap()
                .dequantize();
        }
        let table = deq.tensors.get_mut(&token_table_names()[0]).unwrap();
        table.data.iter_mut().for_each(|v| *v = round_bf16(*v));
        let want = run(&load(b, &deq, DType::F32));
        let worst = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!(
            "{} {}: max |quantized − f32 on q·scale| = {worst:e}",
            b.name,
            scheme.name()
        );
        assert!(worst <= 1e-4, "{worst}");
    }
}

/// `d2vla quantize` writes the file `quantize_checkpoint` writes, in the
/// group asked for; a group the GEMM cannot load is an error naming it.
#[test]
fn the_quantize_command_writes_spec_11() {
    let (f, _, _) = files();
    let out = dir().join("cli-int8-g64.safetensors");
    let run = |group: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_d2vla"))
            .args([
                "quantize",
                "--weights",
                "int8",
                "--group",
                group,
                "--checkpoint",
            ])
            .arg(&f)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let ok = run("64");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(String::from_utf8_lossy(&ok.stdout).contains("int8 (group 64)"));
    let q = Checkpoint::open(&out, None).unwrap();
    assert_eq!(q.quant().unwrap().group, 64);
    let want = dir().join("lib-int8-g64.safetensors");
    quantize_checkpoint(
        &Checkpoint::open(&f, None).unwrap(),
        Scheme::Int8,
        64,
        &want,
    )
    .unwrap();
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&want).unwrap());
    let bad = run("40");
    assert!(!bad.status.success());
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(e.starts_with("d2vla: ") && e.contains("group 40"), "{e}");
}
