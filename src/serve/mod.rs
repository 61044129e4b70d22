//! `d2vla serve`: openpi's websocket policy server (`websocket_policy_server.py`
//! in openpi; the protocol in `protocol.rs`), with an episode per connection
//! and the calls of many robots batched on one GPU.
//!
//! Shape: the address is bound first and an axum server on a tokio runtime
//! answers at once (`GET /healthz` 503 while loading, 200 when ready); the
//! engine loads on its worker thread (`worker.rs`). Each connection's task
//! (`connection.rs`) waits for the engine, sends the metadata, decodes its
//! messages and prepares its calls (policy transforms, prompt ids) on
//! tokio's blocking pool, then hands them to the worker through a channel
//! and awaits the reply. The worker owns the engine and every episode,
//! draws each episode's noise from the run's seed, records episodes
//! (`record.rs`), guides each robot's chunk toward its last one with
//! `--rtc` (`rtc.rs`), and steps the calls waiting at the same moment in one
//! submission, so the GPU never blocks the runtime and a slow client only
//! ever waits for itself.
//!
//! Everything is bounded ([`Limits`]): message size, msgpack values per
//! message, connections, calls queued for the GPU, calls per submission,
//! idle time (off by default). A client over a bound gets one text frame
//! naming it and close code 1011 (a refused connection: an HTTP status with
//! the reason as its body), and the server keeps serving the others. A stop
//! (SIGTERM, Ctrl-C, [`Server::stop`]) refuses new connections, lets the
//! calls in flight finish, writes the records and returns.
//!
//! Logs go through `tracing` (the CLI sets the subscriber): the load, each
//! connection and refusal at info, each call at debug. The API key is never
//! logged.

pub mod bench;
mod connection;
mod meta;
pub mod protocol;
mod record;
mod rtc;
mod worker;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::routing::get;
use axum::Router;
use tokio::sync::{oneshot, watch, Semaphore};
use tracing::{info, warn};

use crate::engine::config::ModelConfig;
use crate::engine::model::ModelOptions;
use crate::engine::{
    Checkpoint, Engine, EngineError, EngineOptions, Mode, NormStats, Policy, PolicyPreset,
    PromptFormat, Tokenizer, Value,
};
use crate::kernels::{Gpu, GpuOptions};

pub use crate::engine::{Robot, RobotCall};
pub use protocol::{CallInfo, Reply, RtcUsed};
pub use rtc::{DelayFrom, RtcServe};
pub use worker::episode_noise;

/// What goes wrong serving: the text a client is sent names it.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The message is not an openpi message (msgpack, msgpack-numpy, the
    /// d2vla extensions).
    #[error("{0}")]
    Protocol(String),
    /// The observation is wrong for the policy or the engine.
    #[error("{0}")]
    Input(String),
    /// The engine failed on a good call (GPU, numerics, d2vla itself).
    #[error("{0}")]
    Engine(String),
    /// A bound of [`Limits`].
    #[error("{0}")]
    Limit(String),
    /// The server could not start (files, options, the address).
    #[error("{0}")]
    Start(String),
    /// The server was stopped (a signal) before the engine was ready.
    #[error("stopped while loading")]
    Stopped,
}

impl From<EngineError> for ServeError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Input(_) => ServeError::Input(e.to_string()),
            e => ServeError::Engine(e.to_string()),
        }
    }
}

/// The server's bounds.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest message (and frame) a client may send.
    pub max_message_bytes: usize,
    /// Open connections; one more is refused with HTTP 503.
    pub max_connections: usize,
    /// A connection without a call for this long is closed (`None`: never;
    /// robots pause between episodes).
    pub idle_timeout: Option<Duration>,
    /// Calls queued for or running on the GPU, all connections together.
    pub max_queued_calls: usize,
    /// Calls stepped in one submission.
    pub max_batch: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 32 << 20,
            max_connections: 64,
            idle_timeout: None,
            max_queued_calls: 64,
            max_batch: 16,
        }
    }
}

/// Everything `d2vla serve` takes.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    pub checkpoint: PathBuf,
    /// The model preset of a checkpoint without `d2vla.config` (openpi's).
    pub checkpoint_preset: Option<String>,
    /// The checkpoint's SentencePiece model.
    pub tokenizer: PathBuf,
    /// `None`: the preset's (or `text` for a D²-VLA checkpoint).
    pub prompt_format: Option<PromptFormat>,
    pub norm_stats: PathBuf,
    pub policy: PolicyPreset,
    pub mode: Mode,
    /// Actions the client executes per call (the engine's `E`); `None`:
    /// the preset's default.
    pub execute: Option<usize>,
    pub model_options: ModelOptions,
    /// The adapter to open, when `device` is `None`.
    pub gpu: GpuOptions,
    /// A device the application already holds (`Gpu::from_device`): the
    /// server's engine loads on it, and builds no pipeline that another
    /// engine on it built. `None`: the server opens one from `gpu`.
    pub device: Option<Gpu>,
    pub addr: SocketAddr,
    pub api_key: Option<String>,
    pub limits: Limits,
    /// The prompt of an observation without `prompt` (openpi's
    /// `--default_prompt`).
    pub default_prompt: Option<String>,
    /// The run's seed: episode `n` of connection `k` draws its noise from
    /// `(seed, k, n)` ([`episode_noise`]). `None`: one is picked and logged.
    pub seed: Option<u64>,
    /// Write each robot episode here as an episode file (SPEC §9).
    pub record: Option<PathBuf>,
    /// Real-time chunking (`--rtc`, SPEC §10): each robot's next chunk is
    /// guided toward its last one. `None`: the plain solve.
    pub rtc: Option<RtcServe>,
}

impl ServeConfig {
    /// The engine options the server runs: the mode, `E` from `--execute`,
    /// the RTC schedule and β from `--rtc-schedule`, `--rtc-max-guidance`.
    pub fn engine_options(&self) -> EngineOptions {
        let rtc = self.rtc.unwrap_or_default().options;
        EngineOptions {
            mode: self.mode,
            e: Some(self.execute.unwrap_or(self.policy.default_execute())),
            rtc_schedule: rtc.schedule,
            rtc_max_guidance: rtc.max_guidance,
            ..EngineOptions::default()
        }
    }

    /// The policy with its norm stats and default prompt, and the
    /// tokenizer, for the checkpoint's sizes.
    pub fn robot(&self) -> Result<Robot, ServeError> {
        let start = |what: &str, e: EngineError| ServeError::Start(format!("{what}: {e}"));
        let stats = NormStats::load(&self.norm_stats)
            .map_err(|e| start(&format!("--norm-stats {}", self.norm_stats.display()), e))?;
        let policy = Policy::new(self.policy, stats)
            .map_err(|e| start("--norm-stats", e))?
            .with_default_prompt(self.default_prompt.clone());
        let tokenizer = Tokenizer::load(&self.tokenizer)
            .map_err(|e| start(&format!("--tokenizer {}", self.tokenizer.display()), e))?;
        let ckpt = Checkpoint::open(&self.checkpoint, self.checkpoint_preset.as_deref())
            .map_err(|e| ServeError::Start(e.to_string()))?;
        Robot::new(policy, tokenizer, self.prompt_format, ckpt.config())
            .map_err(|e| start("--tokenizer", e))
    }

    /// Opens the GPU (or takes `device`) and loads the engine (on the
    /// calling thread).
    pub fn load_engine(&self) -> Result<(Gpu, Engine), ServeError> {
        let start = |e: String| ServeError::Start(e);
        let gpu = match &self.device {
            Some(gpu) => gpu.clone(),
            None => Gpu::with_options(&self.gpu).map_err(|e| start(e.to_string()))?,
        };
        let ckpt = Checkpoint::open(&self.checkpoint, self.checkpoint_preset.as_deref())
            .map_err(|e| start(e.to_string()))?;
        let options = self.engine_options();
        if let Err(e) = options.resolve(ckpt.config()) {
            return Err(start(format!(
                "--execute {} does not fit this checkpoint: {e}",
                options.e.unwrap_or(0)
            )));
        }
        let engine = Engine::load(&gpu, &ckpt, &options, self.model_options)
            .map_err(|e| start(e.to_string()))?;
        Ok((gpu, engine))
    }
}

/// Where the server is: loading, serving, or failed to load.
#[derive(Clone)]
enum Phase {
    Loading { since: Instant },
    Ready(Arc<Loaded>),
    Failed(String),
}

/// What a loaded server says about itself.
#[derive(Clone, Debug)]
pub struct Loaded {
    /// The adapter the engine runs on.
    pub adapter: String,
    /// The engine's `E`, `V`, `H` and `D_robot`, for the start line.
    pub summary: String,
    /// The run's seed (given or picked).
    pub seed: u64,
    /// Seconds from the start to ready.
    pub load_s: f64,
    /// The metadata frame sent on connect.
    metadata: Vec<u8>,
}

/// What the connections share.
struct App {
    robot: Arc<Robot>,
    cfg: Arc<ModelConfig>,
    phase: watch::Receiver<Phase>,
    /// Set when the server stops: idle connections close, calls finish.
    stopping: watch::Receiver<bool>,
    worker: std::sync::mpsc::Sender<worker::Msg>,
    api_key: Option<String>,
    limits: Limits,
    connections: Arc<Semaphore>,
    queue: Arc<Semaphore>,
    next_id: AtomicU64,
}

/// A running server: its address, and a handle to stop it.
pub struct Server {
    addr: SocketAddr,
    phase: watch::Receiver<Phase>,
    stopping: watch::Receiver<bool>,
    handle: tokio::runtime::Handle,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
    worker: Option<std::thread::JoinHandle<()>>,
}

/// How long a stop waits for the calls in flight and the connections to
/// end before it drops them.
const STOP_GRACE: Duration = Duration::from_secs(30);

impl Server {
    /// Binds and loads, and returns once the engine is ready
    /// ([`Server::bind`] then [`Server::ready`]).
    pub fn start(config: ServeConfig) -> Result<Server, ServeError> {
        let server = Server::bind(config, false)?;
        server.ready()?;
        Ok(server)
    }

    /// Binds the address (a port in use is an error now, before anything
    /// loads) and serves on a runtime of its own: `/healthz` answers 503
    /// and websocket clients wait while the engine loads on its thread.
    /// `signals`: SIGTERM and Ctrl-C stop the server (the CLI's).
    pub fn bind(config: ServeConfig, signals: bool) -> Result<Server, ServeError> {
        let started = Instant::now();
        let listener = std::net::TcpListener::bind(config.addr)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .map_err(|e| ServeError::Start(format!("cannot listen on {}: {e}", config.addr)))?;
        let addr = listener
            .local_addr()
            .map_err(|e| ServeError::Start(format!("the listening address: {e}")))?;
        info!(%addr, "listening; loading the model");
        let robot = Arc::new(config.robot()?);
        let ckpt = Checkpoint::open(&config.checkpoint, config.checkpoint_preset.as_deref())
            .map_err(|e| ServeError::Start(e.to_string()))?;
        let cfg = Arc::new(ckpt.config().clone());
        drop(ckpt);
        let seed = config.seed.unwrap_or_else(pick_seed);
        let (phase_tx, phase) = watch::channel(Phase::Loading { since: started });
        let (tx, rx) = std::sync::mpsc::channel::<worker::Msg>();
        let worker = spawn_worker(config.clone(), robot.clone(), seed, started, phase_tx, rx)?;
        let (stopping_tx, stopping) = watch::channel(false);
        let limits = config.limits.clone();
        let app = Arc::new(App {
            robot,
            cfg,
            phase: phase.clone(),
            stopping: stopping.clone(),
            worker: tx,
            api_key: config.api_key.clone(),
            connections: Arc::new(Semaphore::new(limits.max_connections)),
            queue: Arc::new(Semaphore::new(limits.max_queued_calls)),
            limits,
            next_id: AtomicU64::new(0),
        });
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_name("d2vla-serve")
            .build()
            .map_err(|e| ServeError::Start(format!("cannot start the async runtime: {e}")))?;
        let handle = runtime.handle().clone();
        // Registered now, so a signal right after the bind is not lost.
        let signals = signals.then(|| {
            let _in = runtime.enter();
            Signals::register()
        });
        let signals = match signals {
            Some(None) => {
                warn!("cannot listen for SIGTERM and Ctrl-C; stop the server some other way");
                None
            }
            s => s.flatten(),
        };
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("d2vla-serve".into())
            .spawn(move || {
                runtime.block_on(serve(listener, app, stop_rx, stopping_tx, signals));
                // Dropping the runtime ends what is left of the connections'
                // tasks, their senders go, and the engine's thread returns.
                runtime.shutdown_timeout(Duration::from_secs(1));
            })
            .map_err(|e| ServeError::Start(format!("cannot start the server thread: {e}")))?;
        Ok(Server {
            addr,
            phase,
            stopping,
            handle,
            stop: Some(stop_tx),
            thread: Some(thread),
            worker: Some(worker),
        })
    }

    /// Waits until the engine is loaded (or failed to load, or the server
    /// was stopped first: [`ServeError::Stopped`]).
    pub fn ready(&self) -> Result<Loaded, ServeError> {
        let (mut phase, mut stopping) = (self.phase.clone(), self.stopping.clone());
        self.handle.block_on(async {
            loop {
                match &*phase.borrow_and_update() {
                    Phase::Ready(l) => return Ok((**l).clone()),
                    Phase::Failed(e) => return Err(ServeError::Start(e.clone())),
                    Phase::Loading { .. } => {}
                }
                tokio::select! {
                    changed = phase.changed() => if changed.is_err() {
                        return Err(ServeError::Start(
                            "the engine thread stopped while loading".into(),
                        ));
                    },
                    _ = stopping.wait_for(|s| *s) => return Err(ServeError::Stopped),
                }
            }
        })
    }

    /// The address it listens on (the port chosen when 0 was asked).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves until the process ends or a signal stops it (with `signals`).
    pub fn wait(mut self) {
        self.join();
    }

    /// Stops accepting, lets the calls in flight finish, ends every
    /// connection, writes the records, and waits for the engine.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.join();
    }

    fn join(&mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A seed for a run without `--seed`: the clock and the process id.
fn pick_seed() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let mut g = crate::engine::layout::SplitMix64::new(nanos ^ (std::process::id() as u64) << 32);
    g.next_u64() >> 11 // fits a JSON number exactly
}

/// The engine's thread: loads, publishes the phase, then serves calls.
fn spawn_worker(
    config: ServeConfig,
    robot: Arc<Robot>,
    seed: u64,
    started: Instant,
    phase: watch::Sender<Phase>,
    rx: std::sync::mpsc::Receiver<worker::Msg>,
) -> Result<std::thread::JoinHandle<()>, ServeError> {
    std::thread::Builder::new()
        .name("d2vla-engine".into())
        .spawn(move || {
            info!(
                checkpoint = %config.checkpoint.display(),
                "loading: opening the GPU, uploading the weights, compiling the pipelines"
            );
            let (gpu, engine) = match config.load_engine() {
                Ok(loaded) => loaded,
                Err(e) => {
                    warn!(error = %e, "loading failed");
                    let _ = phase.send(Phase::Failed(e.to_string()));
                    return;
                }
            };
            let times = engine.load_times();
            // `--rtc`: the guided calls' pipelines too, so that no robot's
            // first guided call compiles them (where the engine warms up).
            let rtc_warm_up = match (&config.rtc, times.warm_up) {
                (Some(_), Some(_)) => match engine.warm_up_rtc() {
                    Ok(d) => Some(d.as_secs_f64()),
                    Err(e) => {
                        warn!(error = %e, "loading failed");
                        let _ = phase.send(Phase::Failed(e.to_string()));
                        return;
                    }
                },
                _ => None,
            };
            let adapter = adapter_line(&gpu);
            let o = engine.options();
            let summary = format!(
                "policy {}, mode {}, H = {}, E = {}, V = {}, {} robot action dims",
                config.policy,
                config.mode.name(),
                engine.config().action_horizon,
                o.e,
                o.v,
                config.policy.action_dims()
            );
            let metadata = meta::metadata(&config, &robot, &engine, &gpu, seed);
            let load_s = started.elapsed().as_secs_f64();
            info!(
                load_s,
                upload_s = times.upload.as_secs_f64(),
                warm_up_s = times.warm_up.map(|d| d.as_secs_f64()),
                rtc_warm_up_s = rtc_warm_up,
                %adapter,
                "loaded: {summary}"
            );
            match config.seed {
                Some(_) => info!(seed, "seed (--seed)"),
                None => info!(seed, "seed picked for this run (--seed {seed} repeats it)"),
            }
            let _ = phase.send(Phase::Ready(Arc::new(Loaded {
                adapter,
                summary,
                seed,
                load_s,
                metadata: protocol::encode(&protocol::to_mp(&metadata)),
            })));
            let run = worker::Run {
                max_batch: config.limits.max_batch.max(1),
                seed,
                rtc: config.rtc,
                record: config.record.clone().map(|dir| {
                    record::Recorder::new(
                        dir,
                        config.engine_options(),
                        config.policy.to_string(),
                        &config.norm_stats,
                        seed,
                    )
                }),
            };
            worker::work(&engine, rx, &run);
        })
        .map_err(|e| ServeError::Start(format!("cannot start the engine thread: {e}")))
}

/// The runtime's life: serve until a stop (or a signal), then drain.
async fn serve(
    listener: std::net::TcpListener,
    app: Arc<App>,
    stop: oneshot::Receiver<()>,
    stopping: watch::Sender<bool>,
    signals: Option<Signals>,
) {
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => return warn!(error = %e, "cannot serve"),
    };
    let router = Router::new()
        .route("/healthz", get(connection::healthz))
        .fallback(connection::upgrade)
        .with_state(app.clone());
    let shutdown = async move {
        tokio::select! {
            _ = stop => info!("stopping"),
            name = signal(signals) => info!(signal = name, "stopping: refusing new connections, finishing the calls in flight"),
        }
        let _ = stopping.send(true);
    };
    let served = axum::serve(
        listener,
        router.into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(shutdown)
    .await;
    if let Err(e) = served {
        warn!(error = %e, "serving failed");
    }
    // Every connection holds a permit until it has ended (its call
    // answered, its episode closed): all of them back means all ended.
    let all = app.limits.max_connections as u32;
    let drained = tokio::time::timeout(STOP_GRACE, app.connections.acquire_many(all)).await;
    if drained.is_err() {
        warn!(
            grace_s = STOP_GRACE.as_secs(),
            "connections still open at the stop; dropping them"
        );
    }
}

/// SIGTERM or Ctrl-C (never, without signals).
async fn signal(signals: Option<Signals>) -> &'static str {
    match signals {
        Some(mut s) => s.recv().await,
        None => std::future::pending().await,
    }
}

/// SIGTERM and SIGINT (Ctrl-C), registered in the runtime's context.
#[cfg(unix)]
struct Signals {
    term: tokio::signal::unix::Signal,
    int: tokio::signal::unix::Signal,
}

#[cfg(unix)]
impl Signals {
    fn register() -> Option<Self> {
        use tokio::signal::unix::{signal, SignalKind};
        Some(Signals {
            term: signal(SignalKind::terminate()).ok()?,
            int: signal(SignalKind::interrupt()).ok()?,
        })
    }

    async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.term.recv() => "SIGTERM",
            _ = self.int.recv() => "SIGINT",
        }
    }
}

/// Ctrl-C.
#[cfg(not(unix))]
struct Signals;

#[cfg(not(unix))]
impl Signals {
    fn register() -> Option<Self> {
        Some(Signals)
    }

    async fn recv(&mut self) -> &'static str {
        let _ = tokio::signal::ctrl_c().await;
        "Ctrl-C"
    }
}

fn adapter_line(gpu: &Gpu) -> String {
    let info = gpu.info();
    let kind = if gpu.is_software() { ", software" } else { "" };
    format!("{} ({:?}{kind})", info.name, info.backend)
}

/// What the library returns for a client's messages stepped alone in one
/// episode, without a socket or the worker: the same decoding, `reset`,
/// `noise`, `executed` and new-prompt rules as connection `connection` of
/// a server with `seed` (its episodes' noise, [`episode_noise`]), each call
/// through `Robot::prepare`, `Episode::step_with_noise`, `Robot::finish`.
/// The reference the client tests compare the server with
/// (`d2vla serve --offline`). With `rtc` each call of an episode but its
/// first is guided toward the episode's last chunk as `serve --rtc` guides
/// it; there is no latency here, so `d` is the observation's `rtc_delay`,
/// else 0.
pub fn offline(
    engine: &Engine,
    robot: &Robot,
    (seed, connection): (u64, u64),
    rtc: Option<&RtcServe>,
    messages: &[Vec<u8>],
) -> Result<Vec<Reply>, ServeError> {
    let cfg = engine.config();
    let mut episode: Option<(crate::engine::Episode<'_>, String)> = None;
    // The episode's last chunk, model space (with `rtc`).
    let mut last: Option<Vec<f32>> = None;
    let mut noise = worker::NoiseSource::new(seed, connection);
    let mut out = Vec::with_capacity(messages.len());
    for (i, bytes) in messages.iter().enumerate() {
        let at = |e: ServeError| ServeError::Input(format!("message {i}: {e}"));
        let req =
            protocol::decode_request(bytes, cfg.action_horizon, cfg.action_dim).map_err(at)?;
        let call = robot.prepare(&req.obs).map_err(|e| at(e.into()))?;
        let new = match &mut episode {
            Some((_, p)) if !req.reset && *p == call.input.prompt => false,
            Some((ep, p)) => {
                ep.reset();
                p.clone_from(&call.input.prompt);
                true
            }
            None => {
                let ep = engine.start_episode(&call.ids).map_err(|e| at(e.into()))?;
                episode = Some((ep, call.input.prompt.clone()));
                true
            }
        };
        if new {
            noise.next_episode();
            last = None;
        }
        let (ep, _) = episode.as_mut().expect("started above");
        let prefix = match (rtc, &last) {
            (Some(_), Some(prev)) => Some(rtc::ServedPrefix::new(
                prev,
                cfg.action_dim,
                req.executed.unwrap_or(engine.options().e),
                req.rtc_delay,
                None,
                None,
            )),
            _ => None,
        };
        let obs = call
            .observation()
            .with_executed(req.executed)
            .with_rtc(prefix.as_ref().map(rtc::ServedPrefix::prefix));
        let x = match req.noise {
            Some(x) => x,
            None => noise.draw(cfg.action_horizon * cfg.action_dim),
        };
        let chunk = ep.step_with_noise(&obs, &x).map_err(|e| at(e.into()))?;
        if rtc.is_some() {
            last = Some(chunk.actions.clone());
        }
        let views = ep.last_views().map_err(|e| at(e.into()))?;
        let done = worker::Done {
            history: worker::history(chunk.kind, &views),
            chunk,
            call,
            new_episode: new,
            batch: 1,
            episode: noise.episode(),
            queue_ms: 0.0,
            rtc: prefix.map(|p| RtcUsed {
                delay: p.delay,
                end: p.end,
                delay_from: p.from.name(),
            }),
        };
        out.push(connection::finish(robot, done, connection)?);
    }
    Ok(out)
}

/// The metadata a client receives on connect from the policy alone
/// (openpi's keys; a server adds its `d2vla` map).
pub fn metadata(robot: &Robot) -> Value {
    robot.policy().metadata()
}
