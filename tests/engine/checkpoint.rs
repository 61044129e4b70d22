//! Checkpoints: `d2vla init`, the writer and the reader agree bit for bit
//! with `HostWeights::random`; openpi-style files (no metadata, token table
//! as `lm_head`, no D²-VLA groups) load by preset; and every kind of bad
//! file is an error naming the problem (and the tensor), never a panic.
//! No GPU needed.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};

use d2vla::engine::config::CONFIG_KEY;
use d2vla::engine::layout::{self, tensor_specs, HostWeights, SplitMix64, LM_HEAD};
use d2vla::engine::{
    checkpoint_header, init_checkpoint, write_checkpoint, Checkpoint, ModelConfig, StoreDType,
};

// ---------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------

/// A fresh path in the system temp dir, unique per process and call, removed on drop.
struct TempPath(PathBuf);

impl TempPath {
    fn new(tag: &str) -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        TempPath(std::env::temp_dir().join(format!(
            "d2vla-ckpt-{}-{n}-{tag}.safetensors",
            std::process::id()
        )))
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn tiny() -> ModelConfig {
    ModelConfig::tiny()
}

/// A valid tiny checkpoint's bytes (f32, seed 1).
fn tiny_file() -> Vec<u8> {
    let p = TempPath::new("valid");
    init_checkpoint(&tiny(), 1, &p.0, StoreDType::F32).unwrap();
    std::fs::read(&p.0).unwrap()
}

/// Splits a safetensors file into its header JSON and its data.
fn split(file: &[u8]) -> (String, Vec<u8>) {
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    (
        String::from_utf8(file[8..8 + n].to_vec()).unwrap(),
        file[8 + n..].to_vec(),
    )
}

fn join(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Rewrites the header of a valid file through `edit` (keeping the data).
fn edit_header(file: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let (h, data) = split(file);
    let mut v: serde_json::Value = serde_json::from_str(&h).unwrap();
    edit(&mut v);
    join(&v.to_string(), &data)
}

fn open_bytes(bytes: &[u8], preset: Option<&str>) -> Result<Checkpoint, String> {
    let p = TempPath::new("case");
    std::fs::write(&p.0, bytes).unwrap();
    // The Checkpoint keeps its map after the file is removed (on Unix), so
    // the temp file may go as soon as this returns.
    Checkpoint::open(&p.0, preset).map_err(|e| e.to_string())
}

fn open_err(bytes: &[u8], preset: Option<&str>) -> String {
    match open_bytes(bytes, preset) {
        Ok(_) => panic!("a bad checkpoint opened"),
        Err(e) => e,
    }
}

fn assert_mentions(msg: &str, words: &[&str]) {
    for w in words {
        assert!(msg.contains(w), "error {msg:?} does not mention {w:?}");
    }
}

/// Weights as a file through our writer.
fn write_bytes(w: &HostWeights, dtype: StoreDType) -> Vec<u8> {
    let p = TempPath::new("write");
    write_checkpoint(&p.0, w, dtype).unwrap();
    std::fs::read(&p.0).unwrap()
}

/// A safetensors file written by the safetensors library, as openpi's
/// conversion writes them: no metadata of ours, tensors as given.
fn library_file(tensors: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, &None).unwrap()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn bf16_bytes(v: &[f32]) -> Vec<u8> {
    v.iter()
        .flat_map(|&x| half::bf16::from_f32(x).to_bits().to_le_bytes())
        .collect()
}

const VLM_O1: &str =
    "paligemma_with_expert.paligemma.model.language_model.layers.1.self_attn.o_proj.weight";

// ---------------------------------------------------------------------------
// Round trips
// ---------------------------------------------------------------------------

#[test]
fn init_f32_round_trips_exactly() {
    let cfg = tiny();
    let p = TempPath::new("f32");
    init_checkpoint(&cfg, 5, &p.0, StoreDType::F32).unwrap();
    let ck = Checkpoint::open(&p.0, None).unwrap();
    let want = HostWeights::random(&cfg, 5).unwrap();
    assert_eq!(ck.config(), &cfg);
    assert_eq!(ck.path(), p.0.as_path());
    assert!(ck.unused_tensors().is_empty());
    let host = ck.to_host().unwrap();
    assert_eq!(host.config, cfg);
    assert_eq!(host.tensors, want.tensors);
    let specs = tensor_specs(&cfg);
    assert_eq!(
        ck.tensor_names().collect::<Vec<_>>(),
        specs.iter().map(|s| s.name.as_str()).collect::<Vec<_>>()
    );
    let params: usize = specs.iter().map(|s| s.numel()).sum();
    assert_eq!(ck.total_bytes(), 4 * params as u64);
    let name = &specs[0].name;
    assert_eq!(ck.dtype_of(name).unwrap(), StoreDType::F32);
    assert_eq!(ck.shape_of(name).unwrap(), specs[0].shape.as_slice());
    assert_eq!(
        ck.bytes_of(name).unwrap(),
        f32_bytes(&want.tensors[name].data).as_slice()
    );
    // read_bf16 from f32 rounds to nearest even, as half does.
    let bits: Vec<u16> = want.tensors[name]
        .data
        .iter()
        .map(|&x| half::bf16::from_f32(x).to_bits())
        .collect();
    assert_eq!(ck.read_bf16(name).unwrap(), bits);
    assert_mentions(
        &ck.read_f32("no.such").unwrap_err().to_string(),
        &["no.such"],
    );
}

#[test]
fn init_bf16_and_f16_round_within_their_precision() {
    let cfg = tiny();
    let want = HostWeights::random(&cfg, 9).unwrap();
    for dtype in [StoreDType::BF16, StoreDType::F16] {
        let p = TempPath::new("half");
        init_checkpoint(&cfg, 9, &p.0, dtype).unwrap();
        let ck = Checkpoint::open(&p.0, None).unwrap();
        let specs = tensor_specs(&cfg);
        let params: usize = specs.iter().map(|s| s.numel()).sum();
        assert_eq!(ck.total_bytes(), 2 * params as u64);
        let host = ck.to_host().unwrap();
        for (name, t) in &want.tensors {
            assert_eq!(ck.dtype_of(name).unwrap(), dtype);
            let got = &host.tensors[name];
            assert_eq!(got.shape, t.shape, "{name}");
            for (i, (&g, &x)) in got.data.iter().zip(&t.data).enumerate() {
                let rounded = match dtype {
                    StoreDType::BF16 => half::bf16::from_f32(x).to_f32(),
                    _ => half::f16::from_f32(x).to_f32(),
                };
                assert_eq!(g.to_bits(), rounded.to_bits(), "{name}[{i}] in {dtype}");
                // bf16 keeps 8 significant bits; f16 keeps 11 (f16 subnormals below 6e-5 lose more).
                let tol = if dtype == StoreDType::BF16 {
                    x.abs() / 256.0
                } else {
                    x.abs() / 2048.0 + 6e-8
                };
                assert!((g - x).abs() <= tol, "{name}[{i}]: {g} vs {x}");
            }
            let bits = ck.read_bf16(name).unwrap();
            let expect: Vec<u16> = t
                .data
                .iter()
                .map(|&x| match dtype {
                    StoreDType::BF16 => half::bf16::from_f32(x).to_bits(),
                    _ => half::bf16::from_f32(half::f16::from_f32(x).to_f32()).to_bits(),
                })
                .collect();
            assert_eq!(bits, expect, "{name}");
        }
    }
}

#[test]
fn writer_and_streaming_init_write_the_same_file() {
    let cfg = tiny();
    for dtype in [StoreDType::F32, StoreDType::BF16, StoreDType::F16] {
        let p = TempPath::new("init");
        init_checkpoint(&cfg, 3, &p.0, dtype).unwrap();
        let streamed = std::fs::read(&p.0).unwrap();
        let written = write_bytes(&HostWeights::random(&cfg, 3).unwrap(), dtype);
        assert!(
            streamed == written,
            "{dtype}: init_checkpoint and write_checkpoint differ"
        );
        let (header, data_len) = checkpoint_header(&cfg, dtype);
        assert_eq!(streamed.len() as u64, header.len() as u64 + data_len);
        assert_eq!(&streamed[..header.len()], header.as_slice());
        assert_eq!(header.len() % 8, 0, "data starts 8-byte aligned");
    }
}

#[test]
fn metadata_round_trips_a_non_preset_config() {
    let mut cfg = tiny();
    cfg.action_horizon = 5;
    cfg.instruction_slots = 3;
    cfg.vlm.rope_theta = 500.0;
    cfg.norm_eps = 1e-5;
    let w = HostWeights::random(&cfg, 2).unwrap();
    let file = write_bytes(&w, StoreDType::F32);
    let ck = open_bytes(&file, None).unwrap();
    assert_eq!(ck.config(), &cfg);
    assert_eq!(ck.to_host().unwrap().tensors, w.tensors);
    let (h, _) = split(&file);
    let v: serde_json::Value = serde_json::from_str(&h).unwrap();
    let meta = v["__metadata__"][CONFIG_KEY].as_str().unwrap();
    assert_eq!(ModelConfig::from_json(meta).unwrap(), cfg);
    // The same config with its own preset name disagrees at the first differing field.
    assert_mentions(
        &open_err(&file, Some("tiny")),
        &["preset tiny", "action_horizon", "metadata 5", "preset 8"],
    );
}

#[test]
fn the_safetensors_library_reads_our_files() {
    let cfg = tiny();
    let w = HostWeights::random(&cfg, 4).unwrap();
    let file = write_bytes(&w, StoreDType::BF16);
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    assert_eq!(st.len(), w.tensors.len());
    for (name, t) in &w.tensors {
        let view = st.tensor(name).unwrap();
        assert_eq!(view.dtype(), safetensors::Dtype::BF16);
        assert_eq!(view.shape(), t.shape.as_slice());
        assert_eq!(view.data(), bf16_bytes(&t.data).as_slice(), "{name}");
    }
    let (_, meta) = safetensors::SafeTensors::read_metadata(&file).unwrap();
    let json = meta.metadata().as_ref().unwrap().get(CONFIG_KEY).unwrap();
    assert_eq!(ModelConfig::from_json(json).unwrap(), cfg);
}

// ---------------------------------------------------------------------------
// openpi-style files and the optional groups
// ---------------------------------------------------------------------------

#[test]
fn openpi_like_file_loads_only_with_a_preset() {
    // What openpi's converted π0.5 checkpoints look like: no d2vla metadata,
    // the token table only as lm_head, no state_proj.*, no adapter.*, mixed
    // bf16/f32 storage, and extra tensors the model does not read.
    let mut cfg = tiny();
    cfg.adapter = None;
    cfg.state_token = false;
    let w = HostWeights::random(&cfg, 6).unwrap();
    let [table, _] = layout::token_table_names();
    let mut tensors = Vec::new();
    for spec in tensor_specs(&cfg) {
        let data = &w.tensors[&spec.name].data;
        let name = if spec.name == table {
            LM_HEAD.to_string()
        } else {
            spec.name.clone()
        };
        let (dtype, bytes) = if spec.role == layout::Role::Matmul {
            (safetensors::Dtype::BF16, bf16_bytes(data))
        } else {
            (safetensors::Dtype::F32, f32_bytes(data))
        };
        tensors.push((name, dtype, spec.shape.clone(), bytes));
    }
    tensors.push((
        "extra.step".into(),
        safetensors::Dtype::I64,
        vec![1],
        7i64.to_le_bytes().to_vec(),
    ));
    tensors.push((
        "extra.inv_freq".into(),
        safetensors::Dtype::F64,
        vec![2],
        vec![0; 16],
    ));
    let file = library_file(&tensors);

    assert_mentions(
        &open_err(&file, None),
        &[
            "no d2vla.config metadata",
            "name a preset",
            &ModelConfig::PRESETS.join(", "),
        ],
    );
    assert_mentions(
        &open_err(&file, Some("pi05")),
        &["tensor", "expected shape", "found"],
    );

    let ck = open_bytes(&file, Some("tiny")).unwrap();
    assert_eq!(ck.config(), &cfg, "no adapter, no state token");
    assert_eq!(
        ck.unused_tensors(),
        ["extra.inv_freq".to_string(), "extra.step".to_string()]
    );
    assert_eq!(ck.stored_name_of(&table).unwrap(), LM_HEAD);
    let host = ck.to_host().unwrap();
    for spec in tensor_specs(&cfg) {
        let x = &w.tensors[&spec.name].data;
        let expect: Vec<f32> = if spec.role == layout::Role::Matmul {
            x.iter()
                .map(|&v| half::bf16::from_f32(v).to_f32())
                .collect()
        } else {
            x.clone()
        };
        assert_eq!(host.tensors[&spec.name].data, expect, "{}", spec.name);
    }
    assert_mentions(
        &ck.read_f32("extra.step").unwrap_err().to_string(),
        &["extra.step", "unused_tensors"],
    );
}

#[test]
fn lerobot_names_load_by_preset() {
    // lerobot's PI05Policy saves the model under `model.`, the token table
    // tied as lm_head, and (π0's naming) `action_time_mlp_*`.
    let mut cfg = tiny();
    cfg.adapter = None;
    cfg.state_token = false;
    let w = HostWeights::random(&cfg, 9).unwrap();
    let [table, _] = layout::token_table_names();
    let mut tensors = Vec::new();
    for spec in tensor_specs(&cfg) {
        let name = if spec.name == table {
            LM_HEAD.to_string()
        } else {
            spec.name.replace("time_mlp_", "action_time_mlp_")
        };
        let data = f32_bytes(&w.tensors[&spec.name].data);
        tensors.push((
            format!("model.{name}"),
            safetensors::Dtype::F32,
            spec.shape.clone(),
            data,
        ));
    }
    let file = library_file(&tensors);
    let ck = open_bytes(&file, Some("tiny")).unwrap();
    assert_eq!(ck.config(), &cfg);
    assert!(ck.unused_tensors().is_empty(), "{:?}", ck.unused_tensors());
    assert_eq!(
        ck.stored_name_of(&table).unwrap(),
        format!("model.{LM_HEAD}")
    );
    assert_eq!(
        ck.stored_name_of("time_mlp_in.weight").unwrap(),
        "model.action_time_mlp_in.weight"
    );
    let host = ck.to_host().unwrap();
    for spec in tensor_specs(&cfg) {
        assert_eq!(
            host.tensors[&spec.name].data, w.tensors[&spec.name].data,
            "{}",
            spec.name
        );
    }

    // A missing tensor names every name it was looked for under.
    tensors.retain(|t| t.0 != "model.action_in_proj.weight");
    let file = library_file(&tensors);
    assert_mentions(
        &open_err(&file, Some("tiny")),
        &[
            "action_in_proj.weight",
            "model.action_in_proj.weight",
            "missing",
        ],
    );
}

#[test]
fn token_table_may_be_stored_as_lm_head() {
    let cfg = tiny();
    let mut w = HostWeights::random(&cfg, 8).unwrap();
    let [table, _] = layout::token_table_names();
    let t = w.tensors.remove(&table).unwrap();
    w.tensors.insert(LM_HEAD.to_string(), t.clone());
    let ck = open_bytes(&write_bytes(&w, StoreDType::F32), None).unwrap();
    assert!(ck.unused_tensors().is_empty());
    assert_eq!(ck.stored_name_of(&table).unwrap(), LM_HEAD);
    for name in [table.as_str(), LM_HEAD] {
        assert_eq!(ck.read_f32(name).unwrap(), t.data);
        assert_eq!(ck.shape_of(name).unwrap(), t.shape.as_slice());
    }
    assert_eq!(ck.to_host().unwrap().token_table().unwrap(), &t);

    // Both present: the model reads embed_tokens, lm_head is unused.
    let mut both = HostWeights::random(&cfg, 8).unwrap();
    let mut other = t.clone();
    other.data.iter_mut().for_each(|x| *x += 1.0);
    both.tensors.insert(LM_HEAD.to_string(), other);
    let ck = open_bytes(&write_bytes(&both, StoreDType::F32), None).unwrap();
    assert_eq!(ck.unused_tensors(), [LM_HEAD.to_string()]);
    assert_eq!(ck.stored_name_of(&table).unwrap(), table);
    assert_eq!(ck.read_f32(&table).unwrap(), t.data);

    // Neither: the error names both.
    let mut none = HostWeights::random(&cfg, 8).unwrap();
    none.tensors.remove(&table);
    let p = TempPath::new("none");
    let e = write_checkpoint(&p.0, &none, StoreDType::F32)
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &[&table, LM_HEAD, "missing"]);
    assert!(!p.0.exists(), "a failed write leaves no file");
    // Through the reader too: a header without any token table.
    let file = edit_header(&tiny_file(), |v| {
        let o = v.as_object_mut().unwrap();
        let entry = o.remove(&table).unwrap();
        o.insert("renamed.table".into(), entry);
    });
    assert_mentions(
        &open_err(&file, None),
        &[&table, LM_HEAD, "missing", "[300, 64]"],
    );
}

fn without_group(cfg: &ModelConfig, seed: u64, prefix: &str) -> HostWeights {
    let mut w = HostWeights::random(cfg, seed).unwrap();
    w.tensors.retain(|n, _| !n.starts_with(prefix));
    w
}

/// Writes weights missing a group while the metadata config still names it
/// (as a file whose group was stripped by a tool would be).
fn stripped_file(w: &HostWeights, cfg_in_meta: &ModelConfig) -> Vec<u8> {
    let mut header_cfg = cfg_in_meta.clone();
    // The writer checks the weights against their config, so write with a
    // config matching the weights, then put the full config in the metadata.
    if !w.tensors.keys().any(|n| n.starts_with("adapter.")) {
        header_cfg.adapter = None;
    }
    if !w.tensors.keys().any(|n| n.starts_with("state_proj.")) {
        header_cfg.state_token = false;
    }
    let written = HostWeights {
        config: header_cfg,
        tensors: w.tensors.clone(),
    };
    let file = write_bytes(&written, StoreDType::F32);
    let json = cfg_in_meta.to_json();
    edit_header(&file, |v| {
        v["__metadata__"][CONFIG_KEY] = serde_json::Value::from(json)
    })
}

#[test]
fn no_adapter_tensors_turn_the_fast_path_off() {
    let cfg = tiny();
    let w = without_group(&cfg, 10, "adapter.");
    // Metadata naming the adapter, preset naming it, metadata without it: all load without it.
    let file = stripped_file(&w, &cfg);
    for preset in [None, Some("tiny")] {
        let ck = open_bytes(&file, preset).unwrap();
        assert_eq!(ck.config().adapter, None);
        assert!(ck.config().state_token);
        assert!(ck.tensor_names().all(|n| !n.starts_with("adapter.")));
        assert_eq!(ck.to_host().unwrap().tensors, w.tensors);
    }
    let mut no_adapter = cfg.clone();
    no_adapter.adapter = None;
    let ck = open_bytes(
        &write_bytes(
            &HostWeights::random(&no_adapter, 10).unwrap(),
            StoreDType::F32,
        ),
        None,
    )
    .unwrap();
    assert_eq!(ck.config(), &no_adapter);
}

#[test]
fn no_state_proj_runs_in_pi05_mode() {
    let cfg = tiny();
    let w = without_group(&cfg, 11, "state_proj.");
    let file = stripped_file(&w, &cfg);
    for preset in [None, Some("tiny")] {
        let ck = open_bytes(&file, preset).unwrap();
        assert!(!ck.config().state_token);
        assert!(ck.config().adapter.is_some());
        assert_eq!(ck.to_host().unwrap().tensors, w.tensors);
    }
}

#[test]
fn an_incomplete_adapter_is_a_missing_tensor() {
    // The entry is renamed, not removed, so the data stays covered.
    let gone = "adapter.editor.layers.1.gate_v";
    let file = edit_header(&tiny_file(), |v| {
        let o = v.as_object_mut().unwrap();
        let e = o.remove(gone).unwrap();
        o.insert("leftover.gate_v".into(), e);
    });
    assert_mentions(
        &open_err(&file, None),
        &[gone, "missing", "[1]", "adapter is incomplete"],
    );
}

// ---------------------------------------------------------------------------
// Bad checkpoints, one kind each
// ---------------------------------------------------------------------------

#[test]
fn missing_tensor_is_named_with_its_shape() {
    let file = edit_header(&tiny_file(), |v| {
        let o = v.as_object_mut().unwrap();
        let e = o.remove(VLM_O1).unwrap();
        o.insert("something.else".into(), e);
    });
    assert_mentions(
        &open_err(&file, None),
        &[VLM_O1, "missing", "expected shape [64, 64]"],
    );
}

#[test]
fn wrong_shape_names_expected_and_found() {
    let file = edit_header(&tiny_file(), |v| {
        v[VLM_O1]["shape"] = serde_json::json!([32, 128])
    });
    assert_mentions(
        &open_err(&file, None),
        &[VLM_O1, "expected shape [64, 64], found [32, 128]"],
    );
}

#[test]
fn unsupported_dtypes_are_named() {
    let good = tiny_file();
    // I32 keeps the byte size of F32; F64 with half the elements does too.
    let i32_file = edit_header(&good, |v| v[VLM_O1]["dtype"] = "I32".into());
    assert_mentions(
        &open_err(&i32_file, None),
        &[VLM_O1, "unsupported dtype I32", "F32, BF16 and F16"],
    );
    let f64_file = edit_header(&good, |v| {
        v[VLM_O1]["dtype"] = "F64".into();
        v[VLM_O1]["shape"] = serde_json::json!([32, 64]);
    });
    assert_mentions(
        &open_err(&f64_file, None),
        &[VLM_O1, "unsupported dtype F64"],
    );
    let odd = edit_header(&good, |v| v[VLM_O1]["dtype"] = "Q4_K".into());
    assert_mentions(&open_err(&odd, None), &[VLM_O1, "unsupported dtype Q4_K"]);
}

#[test]
fn truncated_files_are_errors() {
    let good = tiny_file();
    for len in [0, 3, 7] {
        assert_mentions(
            &open_err(&good[..len], None),
            &["truncated", &format!("{len} bytes")],
        );
    }
    let (h, _) = split(&good);
    let e = open_err(&good[..8 + h.len() / 2], None);
    assert_mentions(&e, &["header length", "larger than the file"]);
    let e = open_err(&good[..good.len() - 1], None);
    assert_mentions(&e, &["tensor", "outside the file", "truncated"]);
    // The last tensor written is the last one of the spec order.
    let last = tensor_specs(&tiny()).last().unwrap().name.clone();
    assert_mentions(&e, &[&last]);
}

#[test]
fn header_length_larger_than_the_file() {
    let mut file = tiny_file();
    file[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    assert_mentions(
        &open_err(&file, None),
        &["header length 18446744073709551615", "larger than the file"],
    );
    let len = file.len() as u64;
    file[..8].copy_from_slice(&(len - 7).to_le_bytes());
    assert_mentions(&open_err(&file, None), &["larger than the file"]);
}

#[test]
fn bad_json_headers() {
    let (h, data) = split(&tiny_file());
    let cut = join(&h[..h.len() / 2], &data);
    assert_mentions(&open_err(&cut, None), &["corrupt header"]);
    assert_mentions(
        &open_err(&join("[1, 2, 3]", &[]), None),
        &["corrupt header", "safetensors header"],
    );
    assert_mentions(&open_err(&join("not json", &[]), None), &["corrupt header"]);
    let mut bytes = join("{}", &[]);
    bytes[8] = 0xFF;
    assert_mentions(&open_err(&bytes, None), &["corrupt header", "UTF-8"]);
    let entry_missing_field = r#"{"a": {"dtype": "F32", "shape": [1]}}"#;
    assert_mentions(
        &open_err(&join(entry_missing_field, &[0; 4]), None),
        &["corrupt header", "tensor a", "data_offsets"],
    );
    let bad_meta = r#"{"__metadata__": {"d2vla.config": 5}}"#;
    assert_mentions(
        &open_err(&join(bad_meta, &[]), None),
        &["__metadata__", "strings"],
    );
}

#[test]
fn overlapping_offsets() {
    let good = tiny_file();
    let (h, _) = split(&good);
    let v: serde_json::Value = serde_json::from_str(&h).unwrap();
    let b = v[VLM_O1]["data_offsets"][0].as_u64().unwrap();
    // Move o_proj 4 bytes back into the tensor before it; keep its size.
    let file = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"] = serde_json::json!([b - 4, b - 4 + 64 * 64 * 4])
    });
    let e = open_err(&file, None);
    assert_mentions(&e, &["corrupt header", "overlap", VLM_O1]);
    // Two tensors on the very same bytes.
    let q = "paligemma_with_expert.paligemma.model.language_model.layers.1.self_attn.q_proj.weight";
    let file = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"] = v[q]["data_offsets"].clone()
    });
    assert_mentions(&open_err(&file, None), &["overlap", VLM_O1, q]);
}

#[test]
fn out_of_range_offsets() {
    let good = tiny_file();
    let (_, data) = split(&good);
    let n = data.len() as u64;
    let file = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"] = serde_json::json!([n, n + 64 * 64 * 4])
    });
    assert_mentions(
        &open_err(&file, None),
        &[VLM_O1, "outside the file", &format!("{n} bytes")],
    );
    let backwards = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"] = serde_json::json!([100, 50])
    });
    assert_mentions(&open_err(&backwards, None), &[VLM_O1, "backwards"]);
    let huge = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"] = serde_json::json!([0, u64::MAX])
    });
    assert_mentions(&open_err(&huge, None), &[VLM_O1, "outside the file"]);
    let size = edit_header(&good, |v| {
        v[VLM_O1]["data_offsets"][1] = (v[VLM_O1]["data_offsets"][1].as_u64().unwrap() - 4).into()
    });
    assert_mentions(&open_err(&size, None), &[VLM_O1, "needs 16384"]);
    // A hole, and bytes after the last tensor: the format forbids both.
    let mut trailing = good.clone();
    trailing.extend_from_slice(&[0; 8]);
    assert_mentions(
        &open_err(&trailing, None),
        &["corrupt header", "tensors end at"],
    );
    let hole = edit_header(&good, |v| {
        v.as_object_mut().unwrap().remove(VLM_O1);
    });
    assert_mentions(
        &open_err(&hole, None),
        &["corrupt header", "belong to no tensor"],
    );
}

#[test]
fn repeated_names() {
    let (h, data) = split(&tiny_file());
    let v: serde_json::Value = serde_json::from_str(&h).unwrap();
    let entry = v[VLM_O1].to_string();
    let body = h.trim_end();
    let dup = format!("{},\"{VLM_O1}\":{entry}}}", &body[..body.len() - 1]);
    assert_mentions(
        &open_err(&join(&dup, &data), None),
        &["corrupt header", VLM_O1, "appears twice"],
    );
    let meta2 = format!("{},\"__metadata__\":{{}}}}", &body[..body.len() - 1]);
    assert_mentions(
        &open_err(&join(&meta2, &data), None),
        &["__metadata__ appears twice"],
    );
}

#[test]
fn invalid_config_metadata() {
    let good = tiny_file();
    let not_json = edit_header(&good, |v| v["__metadata__"][CONFIG_KEY] = "{vision".into());
    assert_mentions(
        &open_err(&not_json, None),
        &["invalid d2vla.config metadata"],
    );
    let mut bad = tiny();
    bad.expert.depth = 3;
    let bad_cfg = edit_header(&good, |v| {
        v["__metadata__"][CONFIG_KEY] = bad.to_json().into()
    });
    assert_mentions(
        &open_err(&bad_cfg, None),
        &["invalid d2vla.config metadata", "depth"],
    );
    let extra_key = tiny().to_json().replacen('{', r#"{"colour": 1, "#, 1);
    let extra = edit_header(&good, |v| v["__metadata__"][CONFIG_KEY] = extra_key.into());
    assert_mentions(
        &open_err(&extra, None),
        &["invalid d2vla.config metadata", "colour"],
    );
    // Other metadata keys alone (openpi writes {"format": "pt"}) are not a config.
    let other = edit_header(&good, |v| {
        v["__metadata__"] = serde_json::json!({"format": "pt"})
    });
    assert_mentions(&open_err(&other, None), &["name a preset"]);
    assert!(open_bytes(&other, Some("tiny")).is_ok());
    assert_mentions(&open_err(&other, Some("pi0")), &["unknown preset", "pi0"]);
}

#[test]
fn preset_mismatch_names_the_first_differing_field() {
    let good = tiny_file();
    let e = open_err(&good, Some("pi05"));
    assert_mentions(
        &e,
        &[
            "disagrees with preset pi05",
            "action_horizon",
            "metadata 8",
            "preset 25",
        ],
    );
    assert!(open_bytes(&good, Some("tiny")).is_ok());
}

#[test]
fn missing_files_and_directories_are_io_errors() {
    let p = TempPath::new("absent");
    let e = Checkpoint::open(&p.0, None).unwrap_err().to_string();
    assert_mentions(&e, &["I/O", &p.0.display().to_string()]);
    assert!(Checkpoint::open(std::env::temp_dir(), None).is_err());
}

// ---------------------------------------------------------------------------
// Property-style: corruption anywhere never panics
// ---------------------------------------------------------------------------

#[test]
fn corrupted_and_truncated_files_never_panic() {
    let good = tiny_file();
    let (h, _) = split(&good);
    let data_start = 8 + h.len();
    let original = tiny();
    let mut rng = SplitMix64::new(2024);
    let p = TempPath::new("fuzz");
    let mut header_ok = 0;
    for case in 0..200 {
        let (bytes, what) = match case % 4 {
            // Truncation anywhere.
            0 => {
                let len = (rng.next_u64() % good.len() as u64) as usize;
                (good[..len].to_vec(), format!("truncated to {len}"))
            }
            // A bit flip in the length prefix or the header (most cases land here).
            1 | 2 => {
                let pos = if case % 8 == 1 {
                    (rng.next_u64() % 8) as usize
                } else {
                    (rng.next_u64() % data_start as u64) as usize
                };
                let mut b = good.clone();
                b[pos] ^= 1 << (rng.next_u64() % 8);
                (b, format!("header bit flip at {pos}"))
            }
            // A bit flip in tensor data: undetectable, so it must open.
            _ => {
                let pos = data_start + (rng.next_u64() % (good.len() - data_start) as u64) as usize;
                let mut b = good.clone();
                b[pos] ^= 1 << (rng.next_u64() % 8);
                (b, format!("data bit flip at {pos}"))
            }
        };
        std::fs::write(&p.0, &bytes).unwrap();
        let result = std::panic::catch_unwind(|| {
            Checkpoint::open(&p.0, None).map(|ck| (ck.config().clone(), ck.to_host().is_ok()))
        });
        let Ok(result) = result else {
            panic!("open panicked on {what}")
        };
        match (case % 4, result) {
            (0, r) => assert!(r.is_err(), "{what} opened"),
            (3, r) => assert!(
                matches!(r, Ok((_, true))),
                "{what}: {:?}",
                r.err().map(|e| e.to_string())
            ),
            (_, Ok((cfg, read))) => {
                // A header flip that still opens must have changed a config
                // value no tensor shape depends on (a digit of action_horizon,
                // rope_theta, …): visible, never a silent shift of the data.
                assert!(read, "{what}");
                assert_ne!(cfg, original, "{what} opened with the original config");
                header_ok += 1;
            }
            (_, Err(e)) => {
                let msg = e.to_string();
                assert!(
                    !msg.is_empty() && msg.contains("checkpoint"),
                    "{what}: {msg}"
                );
            }
        }
    }
    // Most header flips must be caught.
    assert!(header_ok < 20, "{header_ok} header flips opened");
}

// ---------------------------------------------------------------------------
// pi05 layout without its 6.6 GB
// ---------------------------------------------------------------------------

#[test]
fn pi05_layout_opens_from_a_sparse_file() {
    // The header init_checkpoint writes for pi05, followed by a sparse hole
    // the size of its data: opening checks the whole layout and reads no data.
    let cfg = ModelConfig::pi05();
    let (header, data_len) = checkpoint_header(&cfg, StoreDType::BF16);
    let specs = tensor_specs(&cfg);
    let params: u64 = specs.iter().map(|s| s.numel() as u64).sum();
    assert_eq!(data_len, 2 * params);
    assert!((6.0e9..7.5e9).contains(&(data_len as f64)), "{data_len}");
    let p = TempPath::new("pi05");
    {
        let mut f = std::fs::File::create(&p.0).unwrap();
        std::io::Write::write_all(&mut f, &header).unwrap();
        f.set_len(header.len() as u64 + data_len).unwrap();
    }
    let ck = Checkpoint::open(&p.0, None).unwrap();
    assert_eq!(ck.config(), &cfg);
    assert_eq!(ck.total_bytes(), data_len);
    assert!(ck.unused_tensors().is_empty());
    assert_eq!(ck.tensor_names().count(), specs.len());
    let [table, _] = layout::token_table_names();
    assert_eq!(ck.shape_of(&table).unwrap(), [257152, 2048]);
    assert_eq!(ck.dtype_of(&table).unwrap(), StoreDType::BF16);
    // Agreeing with its preset, and the small tensors read (as zeros, from the hole).
    assert!(Checkpoint::open(&p.0, Some("pi05")).is_ok());
    assert_eq!(
        ck.read_f32("adapter.editor.layers.17.gate_k").unwrap(),
        [0.0]
    );
}

// ---------------------------------------------------------------------------
// The CLI
// ---------------------------------------------------------------------------

#[test]
fn cli_init_writes_a_loadable_checkpoint() {
    let bin = env!("CARGO_BIN_EXE_d2vla");
    let p = TempPath::new("cli");
    let out = Command::new(bin)
        .args(["init", "--preset", "tiny", "--seed", "7", "--out"])
        .arg(&p.0)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_mentions(&stdout, &["wrote", "tiny", "seed 7", "F32"]);
    let ck = Checkpoint::open(&p.0, None).unwrap();
    assert_eq!(
        ck.to_host().unwrap().tensors,
        HostWeights::random(&tiny(), 7).unwrap().tensors
    );

    let out = Command::new(bin)
        .args(["init", "--preset", "tiny", "--dtype", "bf16", "--out"])
        .arg(&p.0)
        .output()
        .unwrap();
    assert!(out.status.success());
    let ck = Checkpoint::open(&p.0, None).unwrap();
    assert_eq!(ck.dtype_of(VLM_O1).unwrap(), StoreDType::BF16);

    // Errors: clean message, non-zero exit, no panic, no file left behind.
    let missing_dir = std::env::temp_dir()
        .join(format!("d2vla-no-such-dir-{}", std::process::id()))
        .join("m.safetensors");
    let out = Command::new(bin)
        .args(["init", "--preset", "tiny", "--out"])
        .arg(&missing_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.starts_with("d2vla: "), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for args in [
        &["init", "--preset", "pi06", "--out", "x"][..],
        &["init", "--preset", "tiny", "--out", "x", "--dtype", "f8"],
    ] {
        let out = Command::new(bin).args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("invalid value"),
            "{stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
    let help = Command::new(bin).args(["init", "--help"]).output().unwrap();
    assert_mentions(
        &String::from_utf8_lossy(&help.stdout),
        &["bf16 for pi05", "f32 for the others"],
    );
}
