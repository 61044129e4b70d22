//! The `d2vla` tool's demo and bench, run as a user runs them, on every
//! backend named in `D2VLA_TEST_BACKENDS` (default `vulkan,gl`).
//!
//! Each run of the tool compiles its pipelines (tens of seconds on a
//! software adapter with Mesa's shader cache off), so the tests share what
//! they can: one cache directory (one tiny checkpoint, written by the first
//! demo), and per backend one recorded demo episode and its replay.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, OnceLock};

fn bin() -> Command {
    // The tool sets up XDG_RUNTIME_DIR for GL itself, as a user runs it.
    Command::new(env!("CARGO_BIN_EXE_d2vla"))
}

fn backends() -> Vec<String> {
    let list = std::env::var("D2VLA_TEST_BACKENDS").unwrap_or_else(|_| "vulkan,gl".into());
    list.split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

/// A temporary directory removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("d2vla-cli-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[track_caller]
fn ok(out: &Output) -> (String, String) {
    let (o, e) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "failed:\n{o}\n{e}");
    (o, e)
}

fn checksum(stdout: &str) -> String {
    let line = stdout
        .lines()
        .find(|l| l.contains("checksum"))
        .unwrap_or_else(|| panic!("no checksum in\n{stdout}"));
    line.rsplit(' ').next().unwrap().to_string()
}

/// The calls of the recorded demo episode.
const RECORDED_CALLS: usize = 7;

/// This run's shared directory under Cargo's target tmp dir, emptied when
/// the first test asks for it: `cache/` is every demo's `XDG_CACHE_HOME`,
/// the episode files sit beside it.
fn shared_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-shared");
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("cache")).unwrap();
        d
    })
}

/// The shared `XDG_CACHE_HOME`, its tiny checkpoint written by the first
/// backend's recorded demo (so that no other run writes it first).
fn cache() -> PathBuf {
    recording(&backends()[0]);
    shared_dir().join("cache")
}

/// One backend's recorded demo episode and its replay in another process.
struct Recording {
    demo_stdout: String,
    demo_stderr: String,
    episode: PathBuf,
    replay_stdout: String,
    replayed: PathBuf,
}

/// The tiny checkpoint the demo caches.
fn cached_checkpoint() -> PathBuf {
    cache().join("d2vla").join("tiny-seed0.safetensors")
}

/// `backend`'s recording, made on first use: `demo --calls 7 --record`,
/// then `replay` of the file it wrote. The first backend's comes first.
fn recording(backend: &str) -> &'static Recording {
    static MADE: Mutex<BTreeMap<String, &'static Recording>> = Mutex::new(BTreeMap::new());
    let first = backends().remove(0);
    if backend != first {
        recording(&first);
    }
    let mut made = MADE.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(r) = made.get(backend) {
        return r;
    }
    let dir = shared_dir();
    let episode = dir.join(format!("ep-{backend}.safetensors"));
    let out = bin()
        .env("XDG_CACHE_HOME", dir.join("cache"))
        .args(["demo", "--calls", &RECORDED_CALLS.to_string()])
        .args(["--backend", backend, "--record"])
        .arg(&episode)
        .output()
        .unwrap();
    let (demo_stdout, demo_stderr) = ok(&out);
    let ckpt = dir.join("cache/d2vla/tiny-seed0.safetensors");
    let replayed = dir.join(format!("out-{backend}.safetensors"));
    let out = bin()
        .args(["replay", "--backend", backend, "--checkpoint"])
        .arg(&ckpt)
        .arg("--episode")
        .arg(&episode)
        .arg("--out")
        .arg(&replayed)
        .output()
        .unwrap();
    let (replay_stdout, _) = ok(&out);
    let r: &'static Recording = Box::leak(Box::new(Recording {
        demo_stdout,
        demo_stderr,
        episode,
        replay_stdout,
        replayed,
    }));
    made.insert(backend.to_string(), r);
    r
}

/// The demo writes the tiny checkpoint into `$XDG_CACHE_HOME/d2vla` once and
/// reuses it; prints a line per call with its kind and cameras, the final
/// latency table, memory and checksum; and the episode it records replays,
/// in another process, to the same checksum (the demo is deterministic).
#[test]
fn demo_caches_its_checkpoint_and_its_recording_replays_to_its_checksum() {
    for (i, backend) in backends().iter().enumerate() {
        let rec = recording(backend);
        let (stdout, stderr) = (&rec.demo_stdout, &rec.demo_stderr);
        // Written by the first run, reused by the next.
        assert_eq!(
            stderr.contains("writing the tiny checkpoint"),
            i == 0,
            "{stderr}"
        );
        let calls: Vec<&str> = stdout
            .lines()
            .filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit()))
            .collect();
        assert_eq!(calls.len(), RECORDED_CALLS, "{stdout}");
        // E = 8, V = 24: slow, fast, fast, slow, …; camera 2 out at call 5 and 6.
        for (i, l) in calls.iter().enumerate() {
            let kind = if i % 3 == 0 { " slow " } else { " fast " };
            assert!(l.contains(kind), "call {i}: {l}");
            assert_eq!(l.contains("0 1 -"), i == 5 || i == 6, "call {i}: {l}");
        }
        for needle in [
            "slow (d2vla)",
            "fast (d2vla)",
            "single-frame",
            "GPU memory",
            "weights",
            "slow memory",
            "fast memory",
            "scores",
            "scratch",
            "total",
        ] {
            assert!(stdout.contains(needle), "no '{needle}' in\n{stdout}");
        }
        let sum = checksum(stdout);
        assert!(sum.starts_with("0x") && sum.len() == 18, "{sum}");
        assert!(cached_checkpoint().is_file());
        assert_eq!(
            checksum(&rec.replay_stdout),
            sum,
            "{backend}: the replay of the demo's recording differs"
        );
    }
    let cache = cache();
    // Bad flags and options: one clean line, a failing exit.
    for args in [
        &["demo", "--calls", "0"][..],
        &["demo", "--ratio", "1.5"],
        &["demo", "--mode", "fast"],
        &["demo", "--backend", "nope"],
    ] {
        let out = bin()
            .env("XDG_CACHE_HOME", &cache)
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.starts_with("d2vla: ") && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
}

/// `bench --json` is one JSON document with the three modes, the eight
/// ratios and the guided solve beside the plain one (also at openpi's tiny
/// config, `--rtc-config`); selection shrinks the history read; `--plot` writes an SVG;
/// `--preset pi05` is refused on a software adapter.
#[test]
fn bench_json_plot_and_the_pi05_refusal() {
    let cache = TempDir::new("bench-cache");
    let backend = backends()
        .into_iter()
        .next()
        .expect("D2VLA_TEST_BACKENDS names no backend");
    let svg = cache.0.join("bench.svg");
    let openpi = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/openpi-tiny.config.json"
    );
    let out = bin()
        .env("XDG_CACHE_HOME", &cache.0)
        .args([
            "bench",
            "--json",
            "--calls",
            "3",
            "--warmup",
            "3",
            "--backend",
            &backend,
            "--rtc-config",
            openpi,
            "--plot",
        ])
        .arg(&svg)
        .output()
        .unwrap();
    let (stdout, _) = ok(&out);
    let doc: serde_json::Value =
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}:\n{stdout}"));
    let modes: Vec<&str> = doc["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    assert_eq!(modes, ["single-frame", "full-kv", "d2vla"]);
    assert_eq!(doc["modes"][0]["fast"]["calls"], 0);
    for m in doc["modes"].as_array().unwrap() {
        assert!(m["slow"]["median_s"].as_f64().unwrap() > 0.0);
        assert!(
            m["memory_bytes"]["total"].as_u64().unwrap()
                > m["memory_bytes"]["weights"].as_u64().unwrap()
        );
    }
    let (full, sel) = (
        &doc["modes"][1]["history_read_mean"],
        &doc["modes"][2]["history_read_mean"],
    );
    for g in ["p", "s", "f"] {
        assert!(
            sel[g].as_f64().unwrap() < full[g].as_f64().unwrap(),
            "{g}: {sel} vs {full}"
        );
    }
    // The mean-call ratio in GFLOP, from the modes' own analytical GFLOP.
    // The guided solve (real-time chunking) timed beside the plain one, per
    // kind, with its GFLOP above the plain call's.
    let rtc = &doc["rtc"];
    for kind in ["slow", "fast"] {
        let k = &rtc[kind];
        assert!(
            k["guided_vs_plain"].as_f64().is_some_and(|r| r > 0.0)
                && k["guided_gflop"].as_f64() > k["plain_gflop"].as_f64(),
            "rtc {kind}: {rtc}"
        );
    }
    // `--rtc-config`: the same run at openpi's tiny config, in one run.
    let at = &doc["rtc_configs"][0];
    assert_eq!(at["config"], openpi, "{at}");
    assert!(
        at["slow"]["guided_vs_plain"]
            .as_f64()
            .is_some_and(|r| r > 0.0)
            && at["slow"]["guided_gflop"].as_f64() > at["slow"]["plain_gflop"].as_f64(),
        "rtc at openpi-tiny: {at}"
    );
    let dual = &doc["dual_rate"];
    let k = dual["calls_per_period"].as_f64().unwrap();
    let gflop = |mode: usize, kind: &str| doc["modes"][mode][kind]["gflop"].as_f64().unwrap();
    let want = (gflop(2, "slow") + (k - 1.0) * gflop(2, "fast")) / k / gflop(0, "slow");
    let got = dual["mean_d2vla_vs_single_frame_gflop"].as_f64().unwrap();
    assert!(
        k > 1.0 && (got - want).abs() <= 1e-9 * want,
        "{got} vs {want}: {dual}"
    );
    let ratios: Vec<f64> = doc["sweep"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["ratio"].as_f64().unwrap())
        .collect();
    assert_eq!(ratios, [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3]);
    let reads: Vec<f64> = doc["sweep"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["history_read_mean"]["p"].as_f64().unwrap())
        .collect();
    assert!(
        reads.windows(2).all(|w| w[1] <= w[0]),
        "history read must not grow as the ratio falls: {reads:?}"
    );
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>") && svg.contains("<polyline"),
        "{svg}"
    );

    if doc["adapter"]["software"] == true {
        let out = bin()
            .args(["bench", "--preset", "pi05", "--backend", &backend])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.starts_with("d2vla: ") && err.contains("hardware GPU"),
            "{err}"
        );
    }
}

/// `bench --rtc-config` with a record that cannot be read stops before any
/// run, naming the flag and the file.
#[test]
fn bench_refuses_a_bad_rtc_config_at_once() {
    let backend = backends()
        .into_iter()
        .next()
        .expect("D2VLA_TEST_BACKENDS names no backend");
    let dir = TempDir::new("bench-rtc-config");
    let bad = dir.0.join("broken.json");
    std::fs::write(&bad, "{\"vision\": 3}").unwrap();
    for path in [dir.0.join("missing.json"), bad] {
        let out = bin()
            .args(["bench", "--backend", &backend, "--rtc-config"])
            .arg(&path)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let named = format!("--rtc-config {}", path.display());
        assert!(
            !out.status.success() && err.starts_with("d2vla: ") && err.contains(&named),
            "{err}"
        );
    }
}

/// `init --config` writes a checkpoint for any config record (here openpi's
/// own tiny π0.5 sizes: no adapter, no state token) whose metadata is that
/// record; a bad record, or naming neither a preset nor a config, is a clear
/// error.
#[test]
fn init_writes_any_config_record() {
    let work = TempDir::new("init-config");
    let mut cfg = d2vla::engine::ModelConfig::tiny();
    cfg.adapter = None;
    cfg.state_token = false;
    cfg.instruction_slots = 24;
    cfg.vlm.vocab = 1000;
    let record = work.0.join("config.json");
    std::fs::write(&record, cfg.to_json()).unwrap();
    let out_path = work.0.join("m.safetensors");
    let out = bin()
        .args(["init", "--config"])
        .arg(&record)
        .arg("--out")
        .arg(&out_path)
        .output()
        .unwrap();
    let (stdout, _) = ok(&out);
    assert!(stdout.contains("config"), "{stdout}");
    let ck = d2vla::engine::Checkpoint::open(&out_path, None).unwrap();
    assert_eq!(ck.config(), &cfg);

    std::fs::write(&record, r#"{"vision": 3}"#).unwrap();
    let out = bin()
        .args(["init", "--config"])
        .arg(&record)
        .arg("--out")
        .arg(&out_path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("config.json"), "{err}");
    let out = bin()
        .args(["init", "--out"])
        .arg(&out_path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--preset"));
}

const TEST_TOKENIZER: &str = "tests/fixtures/tokenizer/test.model";

fn stats(preset: &str) -> String {
    format!("tests/fixtures/policy/{preset}_norm_stats.json")
}

/// The demo as a robot of each openpi preset: observation maps in the
/// preset's keys (uint8 frames the GPU resizes, a robot-unit state), the
/// prompt tokenized every call, actions back in the robot's units and
/// dims; every backend runs LIBERO (d2vla: a slow and a fast call), the
/// first also DROID and ALOHA (single-frame: the robot's inputs and
/// outputs do not depend on the mode, and one engine compiles less).
#[test]
fn demo_runs_a_robot_of_each_preset() {
    let cache = TempDir::new("robot-cache");
    for (i, backend) in backends().iter().enumerate() {
        let presets: &[(&str, usize, &str)] = match i {
            0 => &[
                ("libero", 7, "d2vla"),
                ("droid", 8, "single-frame"),
                ("aloha", 14, "single-frame"),
            ],
            _ => &[("libero", 7, "d2vla")],
        };
        for &(preset, dims, mode) in presets {
            let out = bin()
                .env("XDG_CACHE_HOME", &cache.0)
                .args(["demo", "--calls", "2", "--backend", backend])
                .args(["--mode", mode])
                .args([
                    "--tokenizer",
                    TEST_TOKENIZER,
                    "--prompt",
                    "put the bowl away",
                ])
                .args(["--policy", preset, "--norm-stats", &stats(preset)])
                .output()
                .unwrap();
            let (stdout, stderr) = ok(&out);
            assert!(stdout.contains(&format!("{preset} robot")), "{stdout}");
            assert!(
                stdout.contains(&format!("robot actions [H, {dims}]")),
                "{stdout}"
            );
            // tiny has 8 instruction slots: the prompt is cut, and said so once.
            assert_eq!(stderr.matches("truncating").count(), 1, "{stderr}");
        }
    }
}

/// The input flags' mistakes are clear errors, before any GPU work.
#[test]
fn input_flags_that_do_not_go_together_are_errors() {
    let cases: &[(&[&str], &str)] = &[
        (&["--prompt", "x"], "--tokenizer"),
        (
            &["--tokenizer", TEST_TOKENIZER, "--policy", "libero"],
            "--norm-stats",
        ),
        (
            &[
                "--norm-stats",
                "tests/fixtures/policy/libero_norm_stats.json",
            ],
            "--policy",
        ),
        (
            &[
                "--policy",
                "droid",
                "--norm-stats",
                "tests/fixtures/policy/droid_norm_stats.json",
            ],
            "--tokenizer",
        ),
        (&["--tokenizer", "Cargo.toml"], "Cargo.toml"),
        (
            &[
                "--tokenizer",
                TEST_TOKENIZER,
                "--prompt-format",
                "pi05-state",
            ],
            "D²-VLA",
        ),
    ];
    let cache = TempDir::new("flags-cache");
    for (args, needle) in cases {
        let out = bin()
            .env("XDG_CACHE_HOME", &cache.0)
            .args(["demo", "--calls", "1"])
            .args(*args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(needle), "{args:?}: '{err}' lacks '{needle}'");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// `replay --tokenizer --prompt --policy --norm-stats`: every call's ids
/// are the text tokenized (so the actions differ from the file's own
/// prompt's), and `actions_robot` holds the policy's robot-unit actions of
/// the replayed ones, `[calls, H, D_robot]`.
#[test]
fn replay_takes_a_prompt_and_writes_robot_actions() {
    use d2vla::engine::{NormStats, Policy, PolicyInput, PolicyPreset};
    let work = TempDir::new("replay-robot");
    let backend = &backends()[0];
    // The demo's recording and its plain replay, shared with the demo test.
    let rec = recording(backend);
    let (ep, plain) = (&rec.episode, &rec.replayed);
    let ckpt = cached_checkpoint();
    let with = work.0.join("with.safetensors");
    let out = bin()
        .args(["replay", "--checkpoint", ckpt.to_str().unwrap()])
        .args(["--episode", ep.to_str().unwrap()])
        .args(["--out", with.to_str().unwrap()])
        .args(["--tokenizer", TEST_TOKENIZER, "--prompt", "stack the cups"])
        .args(["--policy", "libero", "--norm-stats", &stats("libero")])
        .args(["--backend", backend])
        .output()
        .unwrap();
    ok(&out);
    let (a, b) = (std::fs::read(plain).unwrap(), std::fs::read(&with).unwrap());
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    let f32s = |d: &[u8]| -> Vec<f32> {
        d.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let actions = f32s(b.tensor("actions").unwrap().data());
    assert_ne!(
        f32s(a.tensor("actions").unwrap().data()),
        actions,
        "the prompt was not used"
    );
    assert!(a.tensor("actions_robot").is_err());
    let robot = b.tensor("actions_robot").unwrap();
    let cfg = d2vla::engine::ModelConfig::tiny();
    assert_eq!(robot.shape(), [RECORDED_CALLS, cfg.action_horizon, 7]);
    // The policy's output transform of each call's actions and state.
    let file = d2vla::engine::EpisodeFile::read(ep).unwrap();
    let stats = NormStats::load(std::path::Path::new(&stats("libero"))).unwrap();
    let policy = Policy::new(PolicyPreset::Libero, stats).unwrap();
    let per = cfg.action_horizon * cfg.action_dim;
    let mut want = Vec::new();
    for call in 0..RECORDED_CALLS {
        let input = PolicyInput {
            frames: Vec::new(),
            camera_available: Vec::new(),
            state: file.state[call * cfg.action_dim..(call + 1) * cfg.action_dim].to_vec(),
            state_unpadded_normalized: Vec::new(),
            raw_state: Vec::new(),
            prompt: String::new(),
        };
        want.extend(
            policy
                .output(
                    &input,
                    &actions[call * per..(call + 1) * per],
                    cfg.action_horizon,
                )
                .unwrap(),
        );
    }
    assert_eq!(f32s(robot.data()), want);
}

/// `d2vla info` names, per backend, every kernel family with the version
/// chosen for that adapter and why; `D2VLA_KERNELS` forces one, and an
/// unknown family or version is an error naming it.
#[test]
fn info_lists_every_family_with_its_version() {
    for backend in backends() {
        let (out, _) = ok(&bin()
            .args(["info", "--backend", &backend])
            .output()
            .unwrap());
        let families: Vec<&str> = out
            .lines()
            .skip_while(|l| !l.starts_with("kernels ("))
            .skip(1)
            .filter_map(|l| l.split_whitespace().next())
            .collect();
        for family in [
            "gemm",
            "attention",
            "mha",
            "norm",
            "resize",
            "softmax",
            "select",
        ] {
            assert!(
                families.contains(&family),
                "{backend}: no {family} in\n{out}"
            );
        }
        let want = if backend == "gl" { "rb" } else { "sg" };
        let gemm = out
            .lines()
            .find(|l| l.trim_start().starts_with("gemm "))
            .unwrap();
        assert_eq!(
            gemm.split_whitespace().nth(1),
            Some(want),
            "{backend}: {gemm}"
        );

        let forced = bin()
            .args(["info", "--backend", &backend])
            .env("D2VLA_KERNELS", "gemm=tiled,resize=fused")
            .output()
            .unwrap();
        let (out, _) = ok(&forced);
        let gemm = out
            .lines()
            .find(|l| l.trim_start().starts_with("gemm "))
            .unwrap();
        assert!(
            gemm.contains("tiled") && gemm.contains("forced by D2VLA_KERNELS"),
            "{gemm}"
        );

        let mut bad_specs = vec![
            ("gem=sg", "unknown kernel family 'gem'"),
            ("gemm=sg2", "unknown version 'sg2'"),
            (
                "gemm_backward=sg2",
                "unknown version 'sg2' (sg or portable)",
            ),
        ];
        if backend == "gl" {
            // llvmpipe through GL has no subgroups.
            bad_specs.push(("gemm_backward=sg", "subgroups of exactly 8 lanes"));
        }
        for (spec, named) in bad_specs {
            let bad = bin()
                .args(["info", "--backend", &backend])
                .env("D2VLA_KERNELS", spec)
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&bad.stderr);
            assert!(
                !bad.status.success() && err.contains(named),
                "{spec}: {err}"
            );
        }
    }
}
