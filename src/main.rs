//! The `d2vla` command-line tool: `demo` (the main job: a synthetic episode
//! on the cached `tiny` checkpoint), `bench` (the paper's comparison on this
//! adapter), `replay` (SPEC §9 episode files), `init`, `info` and
//! `tokenize` (a prompt through the checkpoint's tokenizer).

mod bench;
mod demo;
mod inputs;
mod tokenize;

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use d2vla::engine::layout::tensor_specs;
use d2vla::engine::model::ModelOptions;
use d2vla::engine::{
    init_checkpoint, CallKind, Checkpoint, Engine, EpisodeFile, Mode, ModelConfig, StoreDType,
};
use d2vla::kernels::{enumerate_adapters, DType as GpuDType, Gpu, GpuOptions, Kernels};

#[derive(Parser)]
#[command(name = "d2vla", version, about = "D²-VLA inference engine on wgpu")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

const MODES: [&str; 3] = ["d2vla", "full-kv", "single-frame"];

#[derive(Subcommand)]
enum Command {
    /// The main job: a synthetic episode on the tiny model, per call and summed up.
    ///
    /// Three cameras watch coloured discs move, one camera drops out for two
    /// calls; the model is the `tiny`
    /// checkpoint (written once with seed 0 and cached), printing each call's
    /// kind, latency and the history tokens each consumer read, then slow vs
    /// fast vs single-frame latency, GPU memory by component and a checksum
    /// of the actions.
    Demo {
        /// Checkpoint to run [default: the cached tiny checkpoint, written on first use].
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Preset of a checkpoint without `d2vla.config` metadata (an openpi one).
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
        preset: Option<String>,
        /// Engine mode.
        #[arg(long, default_value = "d2vla", value_parser = clap::builder::PossibleValuesParser::new(MODES))]
        mode: String,
        /// Calls in the episode.
        #[arg(long, default_value_t = 12)]
        calls: usize,
        /// Retention ratio of every consumer (p, s, f) [default: 0.7].
        #[arg(long)]
        ratio: Option<f64>,
        /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
        #[arg(long)]
        backend: Option<String>,
        /// Also write the episode's inputs as an episode file (SPEC §9) for `d2vla replay`.
        #[arg(long)]
        record: Option<PathBuf>,
        #[command(flatten)]
        inputs: inputs::InputArgs,
    },
    /// The paper's comparison on this adapter: modes and a ratio sweep.
    ///
    /// single-frame vs full-kv vs d2vla at the same sizes (median latency of slow and fast calls, GPU
    /// memory, load time and first calls), the dual rate's two ratios, then a sweep of the retention
    /// ratio 1.0 … 0.3 (d2vla, every consumer) with latency and the history tokens read.
    Bench {
        /// Model preset (pi05 needs a hardware GPU).
        #[arg(long, default_value = "tiny", value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
        preset: String,
        /// Checkpoint to run instead of the preset's cached random one (its config decides the sizes).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Measured calls per run, after the memories have filled.
        #[arg(long, default_value_t = 12)]
        calls: usize,
        /// Calls before measuring [default: enough to fill the slow memory, (N_slow − 1)·V/E].
        #[arg(long)]
        warmup: Option<usize>,
        /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
        #[arg(long)]
        backend: Option<String>,
        /// Print one JSON document instead of the tables.
        #[arg(long)]
        json: bool,
        /// Also write an SVG: latency against ratio, slow/fast bars per mode.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Time only these modes (repeat the flag or give a comma list) [default: all three].
        #[arg(long = "mode", value_delimiter = ',', value_parser = clap::builder::PossibleValuesParser::new(MODES))]
        modes: Vec<String>,
        /// Skip the retention ratio sweep.
        #[arg(long)]
        no_sweep: bool,
        #[command(flatten)]
        inputs: inputs::InputArgs,
    },
    /// Replays a recorded episode file (SPEC §9).
    ///
    /// The engine options come from its
    /// `d2vla.options` metadata, every call with the file's noise; writes
    /// `actions`, `kind`, `t` and, with --trace, each call's read views and
    /// the scores after it.
    Replay {
        /// The checkpoint (safetensors).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Preset of a checkpoint without `d2vla.config` metadata (an openpi one).
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
        preset: Option<String>,
        /// The episode file to replay.
        #[arg(long)]
        episode: PathBuf,
        /// The output file (replaced if it exists).
        #[arg(long)]
        out: PathBuf,
        /// Also write the read views (view_p, view_s, view_f) and scores (scores_p, scores_s, scores_f).
        #[arg(long)]
        trace: bool,
        /// How the GPU holds matmul weights: bf16 (the engine's default) or f32.
        #[arg(long, value_enum, default_value = "bf16")]
        weights: Weights,
        /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
        #[arg(long)]
        backend: Option<String>,
        /// With --tokenizer and --prompt: every call's prompt_tokens replaced by the text, tokenized
        /// (pi05-state: with that call's state, which needs --policy for the robot's state length);
        /// with --policy and --norm-stats: also `actions_robot` [calls, H, D_robot] in robot units.
        #[command(flatten)]
        inputs: inputs::InputArgs,
    },
    /// An openpi-compatible websocket policy server (OPENPI.md §4): an episode per connection.
    ///
    /// openpi's clients (`openpi_client.WebsocketClientPolicy`) connect
    /// unchanged; the calls of robots waiting at the same moment are stepped
    /// together on one GPU. A new episode starts on connect, when the prompt
    /// text changes, or on `"reset": true` in an observation; `"noise"`
    /// `[H, D]` f32 replaces the episode's generator for that call.
    Serve {
        #[command(flatten)]
        serve: ServeArgs,
        /// Bind this host (0.0.0.0 exposes the server beyond this machine).
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Port (0: any free one, printed).
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Require `Authorization: Api-Key <KEY>` at the handshake.
        #[arg(long)]
        api_key: Option<String>,
        /// Largest message a client may send, in MiB.
        #[arg(long, default_value_t = 32)]
        max_message_mib: usize,
        /// Open connections at most; one more is refused (HTTP 503).
        #[arg(long, default_value_t = 64)]
        max_connections: usize,
        /// Close a connection after this many seconds without a call.
        #[arg(long, default_value_t = 300)]
        idle_timeout: u64,
        /// Calls queued for the GPU at most, all connections together.
        #[arg(long, default_value_t = 64)]
        max_queued_calls: usize,
        /// Calls stepped in one submission at most.
        #[arg(long, default_value_t = 16)]
        max_batch: usize,
        /// No server: step these msgpack observation files (one message each,
        /// as a client sends them) alone in one episode and print the replies'
        /// actions, kind and t as JSON (what the server answers them).
        #[arg(long, num_args = 1..)]
        offline: Vec<PathBuf>,
    },
    /// The server under load: calls/s and p50/p99 latency at several client counts.
    ///
    /// The baseline is one episode stepped alone through the library (no
    /// socket); then N websocket clients on this machine call a server in
    /// lockstep, each its own episode (LIBERO-shaped observations: two
    /// 224×224 uint8 frames, the state, a prompt).
    ServeBench {
        #[command(flatten)]
        serve: ServeArgs,
        /// Client counts to measure.
        #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
        clients: Vec<usize>,
        /// Measured calls per client.
        #[arg(long, default_value_t = 40)]
        calls: usize,
        /// Calls per client before measuring.
        #[arg(long, default_value_t = 5)]
        warmup: usize,
        /// Print one JSON document instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// The adapters found, the one chosen, and the limits and features the kernels use.
    Info {
        /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
        #[arg(long)]
        backend: Option<String>,
    },
    /// Writes a checkpoint of deterministic random weights for a preset or any config record.
    ///
    /// Every
    /// tensor the model reads (openpi names, SPEC §1), the config in the header
    /// metadata, fresh adapters that refine nothing. One tensor is generated at
    /// a time, so `pi05` needs about 7 GB of disk but little memory.
    #[command(group(clap::ArgGroup::new("sizes").required(true).args(["preset", "config"])))]
    Init {
        /// Model preset.
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
        preset: Option<String>,
        /// A config record (SPEC §1b, JSON) instead of a preset: any size.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed of the SplitMix64 stream: one seed, one checkpoint.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The checkpoint file to write (replaced if it exists).
        #[arg(long)]
        out: PathBuf,
        /// Storage dtype of every tensor [default: bf16 for pi05, f32 for the others].
        #[arg(long, value_enum)]
        dtype: Option<DType>,
    },
    /// A prompt through a SentencePiece tokenizer, as openpi builds it: the ids as a JSON array.
    ///
    /// The text is cleaned as openpi does (stripped, `_` and newlines to
    /// spaces) and starts with BOS; `text` appends the "\n" token (π0,
    /// pi05_libero), `pi05-state` writes "Task: …, State: <256 bins>;\nAction: "
    /// (pi05_droid, pi05_aloha, pi05_base). A prompt longer than --max-len is
    /// cut, with a warning on stderr.
    Tokenize {
        /// The SentencePiece model file (PaliGemma's paligemma_tokenizer.model).
        #[arg(long)]
        tokenizer: PathBuf,
        /// Prompt format.
        #[arg(long, default_value = "text", value_parser = clap::builder::PossibleValuesParser::new(["text", "pi05-state"]))]
        format: String,
        /// The normalized state, comma-separated (negatives allowed: --state=-0.5,0.2); pi05-state needs it.
        #[arg(long, allow_hyphen_values = true)]
        state: Option<String>,
        /// The checkpoint's instruction slots (π0.5: 200, π0: 48).
        #[arg(long, default_value_t = 200)]
        max_len: usize,
        /// The prompt text.
        text: OsString,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum DType {
    F32,
    Bf16,
    F16,
}

impl From<DType> for StoreDType {
    fn from(d: DType) -> Self {
        match d {
            DType::F32 => StoreDType::F32,
            DType::Bf16 => StoreDType::BF16,
            DType::F16 => StoreDType::F16,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum Weights {
    Bf16,
    F32,
}

/// What `serve` and `serve-bench` load.
#[derive(clap::Args)]
struct ServeArgs {
    /// The checkpoint (safetensors) [serve-bench: the tiny one of seed 0, written to the temp dir].
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Model preset of a checkpoint without `d2vla.config` metadata (an openpi one).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    preset: Option<String>,
    /// The checkpoint's SentencePiece tokenizer (`paligemma_tokenizer.model`) [serve-bench: tests/fixtures/tokenizer/test.model].
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// The prompt format: text or pi05-state [default: the preset's; text for a D²-VLA checkpoint].
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["text", "pi05-state"]))]
    prompt_format: Option<String>,
    /// openpi's norm_stats.json for the robot [serve-bench: q01 = −1, q99 = 1].
    #[arg(long)]
    norm_stats: Option<PathBuf>,
    /// The openpi policy preset: observation keys, transforms, action dims.
    #[arg(long, default_value = "libero", value_parser = clap::builder::PossibleValuesParser::new(["droid", "libero", "aloha"]))]
    policy: String,
    /// Engine mode.
    #[arg(long, default_value = "d2vla", value_parser = clap::builder::PossibleValuesParser::new(MODES))]
    mode: String,
    /// Actions the client executes per call (the engine's E) [default: the preset's: libero 5, droid 8, aloha 25].
    #[arg(long)]
    execute: Option<usize>,
    /// How the GPU holds matmul weights: bf16 (the engine's default) or f32.
    #[arg(long, value_enum, default_value = "bf16")]
    weights: Weights,
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    backend: Option<String>,
}

impl ServeArgs {
    fn config(
        &self,
        checkpoint: PathBuf,
        tokenizer: PathBuf,
        norm_stats: PathBuf,
    ) -> Res<d2vla::serve::ServeConfig> {
        Ok(d2vla::serve::ServeConfig {
            checkpoint,
            checkpoint_preset: self.preset.clone(),
            tokenizer,
            prompt_format: self.prompt_format.as_deref().map(str::parse).transpose()?,
            norm_stats,
            policy: self.policy.parse()?,
            mode: parse_mode(&self.mode)?,
            execute: self.execute,
            model_options: ModelOptions {
                matmul_dtype: match self.weights {
                    Weights::Bf16 => GpuDType::BF16,
                    Weights::F32 => GpuDType::F32,
                },
                fuse_norms: None,
            },
            gpu: gpu_options(self.backend.as_deref())?,
            addr: ([127, 0, 0, 1], 0).into(),
            api_key: None,
            limits: d2vla::serve::Limits::default(),
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn serve_cmd(
    args: &ServeArgs,
    host: &str,
    port: u16,
    api_key: Option<String>,
    limits: d2vla::serve::Limits,
    offline: &[PathBuf],
) -> Res<()> {
    let Some(checkpoint) = args.checkpoint.clone() else {
        return fail("serve needs --checkpoint");
    };
    let Some(norm_stats) = args.norm_stats.clone() else {
        return fail("serve needs --norm-stats (openpi's norm_stats.json for the robot)");
    };
    let Some(tokenizer) = args.tokenizer.clone() else {
        return fail("serve needs --tokenizer (the checkpoint's SentencePiece model)");
    };
    let mut config = args.config(checkpoint, tokenizer, norm_stats)?;
    if !offline.is_empty() {
        let robot = config.robot()?;
        let (_gpu, engine) = config.load_engine()?;
        let mut messages = Vec::new();
        for p in offline {
            messages.push(std::fs::read(p).map_err(|e| Failure(format!("{}: {e}", p.display())))?);
        }
        let replies = d2vla::serve::offline(&engine, &robot, &messages)?;
        let json: Vec<serde_json::Value> = replies
            .iter()
            .map(|r| {
                serde_json::json!({
                    "actions": r.actions.chunks(r.dims).collect::<Vec<_>>(),
                    "kind": r.info.kind,
                    "t": r.info.t,
                    "new_episode": r.info.new_episode,
                })
            })
            .collect();
        println!("{}", serde_json::Value::Array(json));
        return Ok(());
    }
    let ip: std::net::IpAddr = match host {
        "localhost" => std::net::Ipv4Addr::LOCALHOST.into(),
        h => h
            .parse()
            .map_err(|_| Failure(format!("--host {h}: not an IP address")))?,
    };
    config.addr = (ip, port).into();
    config.api_key = api_key;
    config.limits = limits;
    let server = d2vla::serve::Server::start(config)?;
    println!(
        "d2vla serve: ws://{} on {}: {}",
        server.addr(),
        server.adapter,
        server.summary
    );
    server.wait();
    Ok(())
}

/// serve-bench's default tokenizer.
const TEST_TOKENIZER: &[u8] = include_bytes!("../tests/fixtures/tokenizer/test.model");

fn serve_bench_cmd(
    args: &ServeArgs,
    clients: &[usize],
    calls: usize,
    warmup: usize,
    json: bool,
) -> Res<()> {
    if calls == 0 || clients.contains(&0) {
        return fail("serve-bench needs --calls and every --clients count above 0");
    }
    let dir = std::env::temp_dir().join(format!("d2vla-serve-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| Failure(format!("{}: {e}", dir.display())))?;
    let checkpoint = match &args.checkpoint {
        Some(p) => p.clone(),
        None => {
            let p = dir.join("tiny.safetensors");
            init_checkpoint(&ModelConfig::tiny(), CACHED_SEED, &p, StoreDType::F32)?;
            p
        }
    };
    let norm_stats = match &args.norm_stats {
        Some(p) => p.clone(),
        None => {
            let p = dir.join("norm_stats.json");
            let preset: d2vla::engine::PolicyPreset = args.policy.parse()?;
            let q = |n: usize, v: f64| vec![v; n];
            let stats = serde_json::json!({"norm_stats": {
                "state": {"q01": q(preset.state_dims(), -1.0), "q99": q(preset.state_dims(), 1.0)},
                "actions": {"q01": q(preset.action_dims(), -1.0), "q99": q(preset.action_dims(), 1.0)},
            }});
            std::fs::write(&p, stats.to_string())
                .map_err(|e| Failure(format!("{}: {e}", p.display())))?;
            p
        }
    };
    let tokenizer = match &args.tokenizer {
        Some(p) => p.clone(),
        None => {
            // The 300-piece test tokenizer fits the tiny checkpoint's vocabulary.
            let p = dir.join("test.model");
            std::fs::write(&p, TEST_TOKENIZER)
                .map_err(|e| Failure(format!("{}: {e}", p.display())))?;
            p
        }
    };
    let config = args.config(checkpoint, tokenizer, norm_stats)?;
    let mut levels = vec![d2vla::serve::bench::alone(&config, warmup, calls)?];
    for &n in clients {
        levels.push(d2vla::serve::bench::served(&config, n, warmup, calls)?);
    }
    let _ = std::fs::remove_dir_all(&dir);
    if json {
        let doc = serde_json::json!({
            "policy": args.policy,
            "mode": args.mode,
            "calls_per_client": calls,
            "warmup": warmup,
            "levels": levels.iter().map(|l| l.to_json()).collect::<Vec<_>>(),
        });
        println!("{doc}");
        return Ok(());
    }
    println!(
        "{:>10} {:>7} {:>9} {:>9} {:>9} {:>7}",
        "clients", "calls", "calls/s", "p50 ms", "p99 ms", "batch"
    );
    for l in &levels {
        let who = if l.clients == 0 {
            "alone".to_string()
        } else {
            l.clients.to_string()
        };
        println!(
            "{who:>10} {:>7} {:>9.1} {:>9.2} {:>9.2} {:>7.2}",
            l.calls, l.calls_per_s, l.p50_ms, l.p99_ms, l.mean_batch
        );
    }
    Ok(())
}

/// A failure to report as `d2vla: <message>`: any error's message.
pub struct Failure(pub String);

impl<E: std::fmt::Display> From<E> for Failure {
    fn from(e: E) -> Self {
        Failure(e.to_string())
    }
}

pub type Res<T> = Result<T, Failure>;

pub fn fail<T>(msg: impl Into<String>) -> Res<T> {
    Err(Failure(msg.into()))
}

/// The seed of the checkpoints `demo` and `bench` write and cache.
pub const CACHED_SEED: u64 = 0;

fn default_dtype(preset: &str) -> StoreDType {
    // pi05 in f32 would be 13 GB; bf16 is what the GPU keeps matmul weights in.
    if preset == "pi05" {
        StoreDType::BF16
    } else {
        StoreDType::F32
    }
}

fn init(
    preset: Option<&str>,
    config: Option<&Path>,
    seed: u64,
    out: &Path,
    dtype: Option<DType>,
) -> Res<()> {
    let (cfg, shown) = match (preset, config) {
        (Some(p), _) => (ModelConfig::preset(p)?, format!("preset {p}")),
        (None, Some(path)) => {
            let json = std::fs::read_to_string(path)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            let cfg = ModelConfig::from_json(&json)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            (cfg, format!("config {}", path.display()))
        }
        (None, None) => return fail("name a --preset or a --config file"),
    };
    let dtype = dtype
        .map(StoreDType::from)
        .unwrap_or(default_dtype(preset.unwrap_or("")));
    init_checkpoint(&cfg, seed, out, dtype)?;
    let specs = tensor_specs(&cfg);
    let params: usize = specs.iter().map(|s| s.numel()).sum();
    println!(
        "wrote {}: {shown}, seed {seed}, {} tensors, {params} parameters in {dtype}",
        out.display(),
        specs.len()
    );
    Ok(())
}

/// wgpu's options from the environment, with `--backend` over WGPU_BACKEND.
fn gpu_options(backend: Option<&str>) -> Res<GpuOptions> {
    let mut opts = GpuOptions::from_env();
    if let Some(b) = backend {
        let parsed = wgpu::Backends::from_comma_list(b);
        if parsed.is_empty() {
            return fail(format!("unknown backend '{b}' (vulkan, gl, metal, dx12)"));
        }
        opts.backends = Some(parsed);
    }
    Ok(opts)
}

pub fn open_gpu(backend: Option<&str>) -> Res<Gpu> {
    Ok(Gpu::with_options(&gpu_options(backend)?)?)
}

/// The adapter in one line: name, backend, and whether it is a software one.
pub fn adapter_line(gpu: &Gpu) -> String {
    let info = gpu.info();
    let kind = if gpu.is_software() { ", software" } else { "" };
    format!("{} ({:?}{kind})", info.name, info.backend)
}

fn info(backend: Option<String>) -> Res<()> {
    let opts = gpu_options(backend.as_deref())?;
    let found = enumerate_adapters(opts.backends);
    println!("adapters found: {}", found.len());
    for a in &found {
        println!("  - {a}");
    }
    let gpu = Gpu::with_options(&opts)?;
    let kernels = Kernels::new(&gpu)?;
    println!("\nchosen:");
    for line in gpu.describe().lines() {
        println!("  {line}");
    }
    println!("  GEMM version: {}", kernels.gemm_variant().name());
    Ok(())
}

/// Where `demo` and `bench` cache their checkpoints, in order of preference:
/// `$XDG_CACHE_HOME/d2vla`, `~/.cache/d2vla`, then the temp directory.
fn cache_dirs() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    let absolute = |v: std::ffi::OsString| Some(PathBuf::from(v)).filter(|p| p.is_absolute());
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").and_then(absolute) {
        dirs.push(x.join("d2vla"));
    }
    if let Some(h) = std::env::var_os("HOME").and_then(absolute) {
        dirs.push(h.join(".cache").join("d2vla"));
    }
    dirs.push(std::env::temp_dir().join("d2vla"));
    dirs
}

/// The preset's checkpoint of seed [`CACHED_SEED`]: reused from the cache
/// when it opens and holds the preset's config, else written there (the
/// first cache directory that takes it). Says on stderr when it writes.
pub fn cached_checkpoint(preset: &str) -> Res<Checkpoint> {
    let cfg = ModelConfig::preset(preset)?;
    let name = format!("{preset}-seed{CACHED_SEED}.safetensors");
    let mut tried = Vec::new();
    for dir in cache_dirs() {
        let path = dir.join(&name);
        if path.is_file() {
            if let Ok(ckpt) = Checkpoint::open(&path, None) {
                if ckpt.config() == &cfg {
                    return Ok(ckpt);
                }
            }
        }
        if let Err(e) = std::fs::create_dir_all(&dir) {
            tried.push(format!("{}: {e}", dir.display()));
            continue;
        }
        eprintln!(
            "writing the {preset} checkpoint (seed {CACHED_SEED}) to {}",
            path.display()
        );
        match init_checkpoint(&cfg, CACHED_SEED, &path, default_dtype(preset)) {
            Ok(()) => return Ok(Checkpoint::open(&path, None)?),
            Err(e) => tried.push(e.to_string()),
        }
    }
    fail(format!(
        "no cache directory takes the {preset} checkpoint ({}); pass --checkpoint",
        tried.join("; ")
    ))
}

/// Opens `--checkpoint` if given, else the preset's cached one.
pub fn checkpoint_or_cached(path: Option<&Path>, preset: &str) -> Res<Checkpoint> {
    match path {
        Some(p) => Ok(Checkpoint::open(p, None)?),
        None => cached_checkpoint(preset),
    }
}

pub fn parse_mode(name: &str) -> Res<Mode> {
    Ok(Mode::from_name(name)?)
}

/// The median (the mean of the middle two of an even count).
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.to_vec();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

pub fn fmt_ms(seconds: Option<f64>) -> String {
    seconds.map_or("-".to_string(), |s| format!("{:.2} ms", s * 1e3))
}

pub fn fmt_bytes(b: u64) -> String {
    if b >= 1 << 30 {
        format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
    } else if b >= 1 << 20 {
        format!("{:.2} MiB", b as f64 / (1u64 << 20) as f64)
    } else {
        format!("{:.1} KiB", b as f64 / 1024.0)
    }
}

/// History tokens each consumer read in the last call (view entries minus
/// the current block's, age 0); `None` for a consumer that did not run.
pub fn history_read(kind: CallKind, views: &[Vec<(usize, usize)>; 3]) -> [Option<usize>; 3] {
    let hist = |v: &Vec<(usize, usize)>| v.iter().filter(|&&(age, _)| age != 0).count();
    match kind {
        CallKind::Slow => [Some(hist(&views[0])), Some(hist(&views[1])), None],
        CallKind::Fast => [None, None, Some(hist(&views[2]))],
    }
}

#[allow(clippy::too_many_arguments)]
fn replay_cmd(
    checkpoint: &Path,
    preset: Option<&str>,
    episode: &Path,
    out: &Path,
    trace: bool,
    weights: Weights,
    backend: Option<&str>,
    inputs: &inputs::InputArgs,
) -> Res<()> {
    let mut file = EpisodeFile::read(episode)?;
    let ckpt = Checkpoint::open(checkpoint, preset)?;
    let policy = inputs::replay_inputs(inputs, &mut file, ckpt.config())?;
    file.check_model(ckpt.config(), &episode.display().to_string())?;
    let gpu = open_gpu(backend)?;
    let matmul_dtype = match weights {
        Weights::Bf16 => GpuDType::BF16,
        Weights::F32 => GpuDType::F32,
    };
    // Engine::load shows the upload's progress bar (large uploads, on a terminal).
    let engine = Engine::load(
        &gpu,
        &ckpt,
        &file.options,
        ModelOptions {
            matmul_dtype,
            fuse_norms: None,
        },
    )?;
    let mut output = d2vla::engine::replay(&engine, &file, trace)?;
    if let Some(policy) = &policy {
        output.robot_actions = Some(inputs::robot_actions(policy, &file, &output)?);
    }
    output.write(out, &file.options)?;
    let slow = output
        .kind
        .iter()
        .filter(|k| matches!(k, CallKind::Slow))
        .count();
    println!(
        "replayed {} calls ({slow} slow, {} fast, mode {}) on {}: wrote {}{}",
        output.calls,
        output.calls - slow,
        file.options.mode.name(),
        adapter_line(&gpu),
        out.display(),
        if trace { " with the trace" } else { "" }
    );
    println!(
        "actions checksum (FNV-1a of the f32 bits): {:#018x}",
        output.checksum()
    );
    Ok(())
}

fn main() -> ExitCode {
    d2vla::ensure_xdg_runtime_dir();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help, --version, and a bare `d2vla` (help on stderr): as clap does them.
        Err(e)
            if !e.use_stderr()
                || e.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand =>
        {
            e.exit()
        }
        Err(e) => {
            let msg = e.render().to_string();
            eprint!("d2vla: {}", msg.strip_prefix("error: ").unwrap_or(&msg));
            return ExitCode::from(2);
        }
    };
    let result = match cli.command {
        Command::Demo {
            checkpoint,
            preset,
            mode,
            calls,
            ratio,
            backend,
            record,
            inputs,
        } => demo::run(&demo::Args {
            checkpoint,
            preset,
            mode,
            calls,
            ratio,
            backend,
            record,
            inputs,
        }),
        Command::Bench {
            preset,
            checkpoint,
            calls,
            warmup,
            backend,
            json,
            plot,
            modes,
            no_sweep,
            inputs,
        } => bench::run(&bench::Args {
            preset,
            checkpoint,
            calls,
            warmup,
            backend,
            json,
            plot,
            modes,
            no_sweep,
            inputs,
        }),
        Command::Replay {
            checkpoint,
            preset,
            episode,
            out,
            trace,
            weights,
            backend,
            inputs,
        } => replay_cmd(
            &checkpoint,
            preset.as_deref(),
            &episode,
            &out,
            trace,
            weights,
            backend.as_deref(),
            &inputs,
        ),
        Command::Serve {
            serve,
            host,
            port,
            api_key,
            max_message_mib,
            max_connections,
            idle_timeout,
            max_queued_calls,
            max_batch,
            offline,
        } => serve_cmd(
            &serve,
            &host,
            port,
            api_key,
            d2vla::serve::Limits {
                max_message_bytes: max_message_mib << 20,
                max_connections,
                idle_timeout: std::time::Duration::from_secs(idle_timeout),
                max_queued_calls,
                max_batch,
            },
            &offline,
        ),
        Command::ServeBench {
            serve,
            clients,
            calls,
            warmup,
            json,
        } => serve_bench_cmd(&serve, &clients, calls, warmup, json),
        Command::Info { backend } => info(backend),
        Command::Init {
            preset,
            config,
            seed,
            out,
            dtype,
        } => init(preset.as_deref(), config.as_deref(), seed, &out, dtype),
        Command::Tokenize {
            tokenizer,
            format,
            state,
            max_len,
            text,
        } => tokenize::run(&tokenize::Args {
            tokenizer,
            format,
            state,
            max_len,
            text,
        }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(e)) => {
            eprintln!("d2vla: {e}");
            ExitCode::FAILURE
        }
    }
}
