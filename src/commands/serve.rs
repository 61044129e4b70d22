//! `d2vla serve`: the openpi-compatible websocket policy server
//! ([`d2vla::serve`]), or with `--offline` its replies to observation files
//! stepped alone in one episode.

use std::path::PathBuf;

use d2vla::engine::model::ModelOptions;
use d2vla::engine::rtc::{RtcOptions, Schedule, DEFAULT_MAX_GUIDANCE};
use d2vla::engine::ModelConfig;
use d2vla::serve::{Limits, RtcServe, ServeConfig, Server};

use crate::cli::adapter::gpu_options;
use crate::cli::failure::{fail, parse_mode, Failure, Res};
use crate::cli::flags::{Weights, MODES};

/// What `serve` and `serve-bench` load.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// The checkpoint (safetensors) [serve-bench: the tiny one of seed 0, written to the temp dir].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Model preset of a checkpoint without `d2vla.config` metadata (an openpi one).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// The checkpoint's SentencePiece tokenizer (`paligemma_tokenizer.model`) [serve-bench: tests/fixtures/tokenizer/test.model].
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// The prompt format: text or pi05-state [default: the preset's; text for a D²-VLA checkpoint].
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["text", "pi05-state"]))]
    pub prompt_format: Option<String>,
    /// openpi's norm_stats.json for the robot [serve-bench: q01 = −1, q99 = 1].
    #[arg(long)]
    pub norm_stats: Option<PathBuf>,
    /// The openpi policy preset: observation keys, transforms, action dims.
    #[arg(long, default_value = "libero", value_parser = clap::builder::PossibleValuesParser::new(["droid", "libero", "aloha"]))]
    pub policy: String,
    /// Engine mode.
    #[arg(long, default_value = "d2vla", value_parser = clap::builder::PossibleValuesParser::new(MODES))]
    pub mode: String,
    /// Actions the client executes per call (the engine's E) [default: the preset's: libero 5, droid 8, aloha 25].
    #[arg(long)]
    pub execute: Option<usize>,
    /// How the GPU holds matmul weights: bf16 (the default; a quantized file: as it is), f32,
    /// or int8 / int4 (an unquantized checkpoint quantized at load, SPEC §11).
    #[arg(long, value_enum, default_value = "bf16")]
    pub weights: Weights,
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    pub backend: Option<String>,
}

impl ServeArgs {
    pub fn config(
        &self,
        checkpoint: PathBuf,
        tokenizer: PathBuf,
        norm_stats: PathBuf,
    ) -> Res<ServeConfig> {
        Ok(ServeConfig {
            checkpoint,
            checkpoint_preset: self.preset.clone(),
            tokenizer,
            prompt_format: self.prompt_format.as_deref().map(str::parse).transpose()?,
            norm_stats,
            policy: self.policy.parse()?,
            mode: parse_mode(&self.mode)?,
            execute: self.execute,
            model_options: ModelOptions {
                matmul_dtype: self.weights.matmul_dtype(),
                fuse_norms: None,
            },
            gpu: gpu_options(self.backend.as_deref())?,
            device: None,
            addr: ([127, 0, 0, 1], 0).into(),
            api_key: None,
            limits: Limits::default(),
            default_prompt: None,
            seed: None,
            record: None,
            rtc: None,
        })
    }
}

// No doc comment: the subcommand's help is the `Serve` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Bind this host (0.0.0.0 exposes the server beyond this machine).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port (0: any free one, printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Require `Authorization: Api-Key <KEY>` at the handshake.
    #[arg(long)]
    pub api_key: Option<String>,
    /// Largest message a client may send, in MiB.
    #[arg(long, default_value_t = 32)]
    pub max_message_mib: usize,
    /// Open connections at most; one more is refused (HTTP 503).
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Close a connection after this many seconds without a call [default: never; robots pause between episodes].
    #[arg(long, value_name = "SECS")]
    pub idle_timeout: Option<f64>,
    /// Calls queued for the GPU at most, all connections together.
    #[arg(long, default_value_t = 64)]
    pub max_queued_calls: usize,
    /// Calls stepped in one submission at most.
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    /// The prompt of an observation without `prompt` (openpi's --default_prompt).
    #[arg(long, value_name = "TEXT")]
    pub default_prompt: Option<String>,
    /// Seed of the run: episode n of connection k draws its noise from (SEED, k, n), so a restarted
    /// server with the same seed and clients answers the same [default: one picked and logged].
    /// An observation's `noise` still wins.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write each robot episode to this folder as an episode file (the README's "Replaying an
    /// episode") when it ends; `d2vla replay` gives the served actions bit for bit.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Log lines on stderr as text or JSON (one object a line); RUST_LOG filters them
    /// (info: load, connections, refusals; debug: every call).
    #[arg(long, default_value = "text", value_parser = clap::builder::PossibleValuesParser::new(["text", "json"]))]
    pub log_format: String,
    /// Real-time chunking (SPEC §10): keep each robot's last chunk and guide its next one toward
    /// it, aligned by the observation's `executed` (default E), with the delay from its `rtc_delay`
    /// (else the measured latency × --control-hz, else 0); the reply's `d2vla.rtc` says the d and e.
    /// With --offline: the same guidance, d from `rtc_delay`, else 0 (no latency offline).
    #[arg(long)]
    pub rtc: bool,
    /// With --rtc: the prefix weights' schedule.
    #[arg(long, requires = "rtc", default_value = "exp", value_parser = clap::builder::PossibleValuesParser::new(Schedule::NAMES))]
    pub rtc_schedule: String,
    /// With --rtc: β, the largest guidance weight.
    #[arg(long, requires = "rtc", default_value_t = DEFAULT_MAX_GUIDANCE)]
    pub rtc_max_guidance: f64,
    /// With --rtc: the robot's control rate; a call without `rtc_delay` then takes d =
    /// ⌈latency of the connection's previous call × HZ⌉, capped at e [default: d = 0].
    #[arg(long, value_name = "HZ", requires = "rtc")]
    pub control_hz: Option<f64>,
    /// With --offline: the messages are connection K's of a server with --seed (its noise).
    #[arg(long, value_name = "K", default_value_t = 0, requires = "offline")]
    pub offline_connection: u64,
    /// No server: step these msgpack observation files (one message each,
    /// as a client sends them) alone in one episode and print the replies'
    /// actions, kind and t as JSON (what the server answers them).
    #[arg(long, num_args = 1..)]
    pub offline: Vec<PathBuf>,
}

impl Args {
    /// The server's bounds, as the flags set them.
    fn limits(&self) -> Limits {
        Limits {
            max_message_bytes: self.max_message_mib << 20,
            max_connections: self.max_connections,
            idle_timeout: self.idle_timeout.map(std::time::Duration::from_secs_f64),
            max_queued_calls: self.max_queued_calls,
            max_batch: self.max_batch,
        }
    }
}

pub fn run(args: &Args) -> Res<()> {
    let serve = &args.serve;
    let Some(checkpoint) = serve.checkpoint.clone() else {
        return fail("serve needs --checkpoint");
    };
    let Some(norm_stats) = serve.norm_stats.clone() else {
        return fail("serve needs --norm-stats (openpi's norm_stats.json for the robot)");
    };
    let Some(tokenizer) = serve.tokenizer.clone() else {
        return fail("serve needs --tokenizer (the checkpoint's SentencePiece model)");
    };
    let mut config = serve.config(checkpoint, tokenizer, norm_stats)?;
    config.default_prompt = args.default_prompt.clone();
    config.seed = args.seed;
    if let Some(s) = args.idle_timeout {
        if !(s.is_finite() && s > 0.0) {
            return fail(format!("--idle-timeout {s}: a positive number of seconds"));
        }
    }
    config.rtc = rtc(args)?;
    if !args.offline.is_empty() {
        return offline(&config, &args.offline, args.offline_connection);
    }
    config.record = args.record.clone();
    logs(&args.log_format);
    listen(config, args)
}

/// `--rtc` and its settings, checked.
fn rtc(args: &Args) -> Res<Option<RtcServe>> {
    if !args.rtc {
        return Ok(None);
    }
    let options = RtcOptions::new(
        Some(args.rtc_schedule.as_str()),
        Some(args.rtc_max_guidance),
    )
    .map_err(|e| {
        let e = e.to_string();
        Failure(format!(
            "--rtc-max-guidance: {}",
            e.trim_start_matches("input: ")
        ))
    })?;
    if let Some(hz) = args.control_hz {
        if !(hz.is_finite() && hz > 0.0) {
            return fail(format!("--control-hz {hz}: a positive rate in Hz"));
        }
    }
    Ok(Some(RtcServe {
        options,
        control_hz: args.control_hz,
    }))
}

/// The server's log lines on stderr: RUST_LOG's filter (default `info`),
/// as text or one JSON object a line.
fn logs(format: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        "json" => builder.json().try_init(),
        _ => builder
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
    };
}

/// `--offline`: each file's message stepped alone in one episode, the
/// replies printed as one JSON array.
fn offline(config: &ServeConfig, files: &[PathBuf], connection: u64) -> Res<()> {
    let robot = config.robot()?;
    let (_gpu, engine) = config.load_engine()?;
    let mut messages = Vec::new();
    for p in files {
        messages.push(std::fs::read(p).map_err(|e| Failure(format!("{}: {e}", p.display())))?);
    }
    let seed = config.seed.unwrap_or(0);
    let replies = d2vla::serve::offline(
        &engine,
        &robot,
        (seed, connection),
        config.rtc.as_ref(),
        &messages,
    )?;
    let json: Vec<serde_json::Value> = replies
        .iter()
        .map(|r| {
            serde_json::json!({
                "actions": r.actions.chunks(r.dims).collect::<Vec<_>>(),
                "model_actions": r.model_actions.chunks(r.model_actions.len() / r.horizon.max(1)).collect::<Vec<_>>(),
                "kind": r.info.kind,
                "t": r.info.t,
                "new_episode": r.info.new_episode,
                "episode": r.info.episode,
                "rtc": r.info.rtc.map(|u| serde_json::json!({"d": u.delay, "e": u.end, "delay_from": u.delay_from})),
            })
        })
        .collect();
    println!("{}", serde_json::Value::Array(json));
    Ok(())
}

/// The server on `--host`:`--port` until it is stopped.
fn listen(mut config: ServeConfig, args: &Args) -> Res<()> {
    let ip: std::net::IpAddr = match args.host.as_str() {
        "localhost" => std::net::Ipv4Addr::LOCALHOST.into(),
        h => h
            .parse()
            .map_err(|_| Failure(format!("--host {h}: not an IP address")))?,
    };
    config.addr = (ip, args.port).into();
    config.api_key = args.api_key.clone();
    config.limits = args.limits();
    // Bound before loading: a port in use fails now, and /healthz says
    // "loading" (503) until the engine is ready.
    let server = Server::bind(config, true)?;
    println!(
        "d2vla serve: ws://{} (loading; GET /healthz answers 200 when ready)",
        server.addr()
    );
    let loaded = match server.ready() {
        Ok(l) => l,
        // A signal while loading: no call was served, nothing to write.
        Err(d2vla::serve::ServeError::Stopped) => std::process::exit(0),
        Err(e) => return Err(e.into()),
    };
    println!(
        "d2vla serve: ws://{} ready on {}: {} (seed {}, loaded in {:.1} s)",
        server.addr(),
        loaded.adapter,
        loaded.summary,
        loaded.seed,
        loaded.load_s
    );
    // Until SIGTERM or Ctrl-C: the calls in flight finish, the records are
    // written, and the process exits 0.
    server.wait();
    Ok(())
}
