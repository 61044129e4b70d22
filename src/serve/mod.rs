//! `d2vla serve`: openpi's websocket policy server (OPENPI.md §4), with an
//! episode per connection and the calls of many robots batched on one GPU.
//!
//! Shape: an axum server on a tokio runtime takes connections; each
//! connection's task decodes its messages and prepares its calls (policy
//! transforms, prompt ids) on tokio's blocking pool, then hands them to the
//! engine's worker thread ([`worker`]) through a channel and awaits the
//! reply. The worker owns the engine and every episode and steps the calls
//! waiting at the same moment in one submission, so the GPU never blocks the
//! runtime and a slow client only ever waits for itself.
//!
//! Everything is bounded ([`Limits`]): message size, connections, calls
//! queued for the GPU, calls per submission, idle time. A client over a
//! bound gets one text frame naming it and close code 1011 (a refused
//! connection: an HTTP status with the reason as its body), and the server
//! keeps serving the others.

pub mod bench;
pub mod protocol;
mod worker;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore};

use crate::engine::config::ModelConfig;
use crate::engine::model::ModelOptions;
use crate::engine::{
    CallKind, Checkpoint, Engine, EngineError, EngineOptions, Mode, NormStats, Policy,
    PolicyPreset, PromptFormat, Tokenizer, Value,
};
use crate::kernels::{Gpu, GpuOptions};

pub use crate::engine::{Robot, RobotCall};
pub use protocol::{CallInfo, Reply};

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
    /// A connection without a call for this long is closed.
    pub idle_timeout: Duration,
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
            idle_timeout: Duration::from_secs(300),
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
    pub gpu: GpuOptions,
    pub addr: SocketAddr,
    pub api_key: Option<String>,
    pub limits: Limits,
}

impl ServeConfig {
    /// The engine options the server runs: the mode, `E` from `--execute`.
    pub fn engine_options(&self) -> EngineOptions {
        EngineOptions {
            mode: self.mode,
            e: Some(self.execute.unwrap_or(self.policy.default_execute())),
            ..EngineOptions::default()
        }
    }

    /// The policy with its norm stats and the tokenizer, for the
    /// checkpoint's sizes.
    pub fn robot(&self) -> Result<Robot, ServeError> {
        let start = |what: &str, e: EngineError| ServeError::Start(format!("{what}: {e}"));
        let stats = NormStats::load(&self.norm_stats)
            .map_err(|e| start(&format!("--norm-stats {}", self.norm_stats.display()), e))?;
        let policy = Policy::new(self.policy, stats).map_err(|e| start("--norm-stats", e))?;
        let tokenizer = Tokenizer::load(&self.tokenizer)
            .map_err(|e| start(&format!("--tokenizer {}", self.tokenizer.display()), e))?;
        let ckpt = Checkpoint::open(&self.checkpoint, self.checkpoint_preset.as_deref())
            .map_err(|e| ServeError::Start(e.to_string()))?;
        Robot::new(policy, tokenizer, self.prompt_format, ckpt.config())
            .map_err(|e| start("--tokenizer", e))
    }

    /// Opens the GPU and loads the engine (on the calling thread).
    pub fn load_engine(&self) -> Result<(Gpu, Engine), ServeError> {
        let start = |e: String| ServeError::Start(e);
        let gpu = Gpu::with_options(&self.gpu).map_err(|e| start(e.to_string()))?;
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

/// What the connections share.
struct App {
    robot: Arc<Robot>,
    cfg: Arc<ModelConfig>,
    metadata: Vec<u8>,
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
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
    worker: Option<std::thread::JoinHandle<()>>,
    /// The adapter the engine runs on.
    pub adapter: String,
    /// The engine's `E`, `V`, `H` and `D_robot`, for the start line.
    pub summary: String,
}

impl Server {
    /// Loads the engine on its worker thread, binds the address and serves
    /// on a runtime of its own until [`Server::stop`] (or forever:
    /// [`Server::wait`]).
    pub fn start(config: ServeConfig) -> Result<Server, ServeError> {
        let robot = Arc::new(config.robot()?);
        let (tx, rx) = std::sync::mpsc::channel::<worker::Msg>();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let worker_config = config.clone();
        let max_batch = config.limits.max_batch.max(1);
        let worker = std::thread::Builder::new()
            .name("d2vla-engine".into())
            .spawn(move || match worker_config.load_engine() {
                Ok((gpu, engine)) => {
                    let info = (
                        engine.config().clone(),
                        crate_adapter_line(&gpu),
                        engine.options().e,
                        engine.options().v,
                    );
                    let _ = ready_tx.send(Ok(info));
                    worker::work(&engine, rx, max_batch);
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            })
            .map_err(|e| ServeError::Start(format!("cannot start the engine thread: {e}")))?;
        let (cfg, adapter, e, v) = ready_rx
            .recv()
            .map_err(|_| ServeError::Start("the engine thread stopped while loading".into()))??;
        let summary = format!(
            "policy {}, mode {}, H = {}, E = {e}, V = {v}, {} robot action dims",
            config.policy,
            config.mode.name(),
            cfg.action_horizon,
            config.policy.action_dims()
        );
        let listener = std::net::TcpListener::bind(config.addr)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .map_err(|e| ServeError::Start(format!("cannot listen on {}: {e}", config.addr)))?;
        let addr = listener
            .local_addr()
            .map_err(|e| ServeError::Start(format!("the listening address: {e}")))?;
        let metadata = protocol::encode(&protocol::to_mp(&robot.policy().metadata()));
        let limits = config.limits.clone();
        let app = Arc::new(App {
            robot,
            cfg: Arc::new(cfg),
            metadata,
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
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let router = Router::new()
            .route("/healthz", get(|| async { "OK\n" }))
            .fallback(upgrade)
            .with_state(app);
        let thread = std::thread::Builder::new()
            .name("d2vla-serve".into())
            .spawn(move || {
                runtime.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(listener) {
                        Ok(l) => l,
                        Err(e) => return eprintln!("d2vla serve: {e}"),
                    };
                    let served = axum::serve(listener, router)
                        .with_graceful_shutdown(async {
                            let _ = stop_rx.await;
                        })
                        .await;
                    if let Err(e) = served {
                        eprintln!("d2vla serve: {e}");
                    }
                });
                // Dropping the runtime ends the connections' tasks, their
                // senders go, and the engine's thread returns.
                runtime.shutdown_timeout(Duration::from_secs(1));
            })
            .map_err(|e| ServeError::Start(format!("cannot start the server thread: {e}")))?;
        Ok(Server {
            addr,
            stop: Some(stop_tx),
            thread: Some(thread),
            worker: Some(worker),
            adapter,
            summary,
        })
    }

    /// The address it listens on (the port chosen when 0 was asked).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves until the process ends.
    pub fn wait(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    /// Stops accepting, ends every connection, and waits for the engine.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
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

fn crate_adapter_line(gpu: &Gpu) -> String {
    let info = gpu.info();
    let kind = if gpu.is_software() { ", software" } else { "" };
    format!("{} ({:?}{kind})", info.name, info.backend)
}

/// The handshake: the API key, the connection bound, the size limits.
async fn upgrade(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if let Some(key) = &app.api_key {
        if !api_key_matches(&headers, key) {
            return (
                StatusCode::UNAUTHORIZED,
                "d2vla serve: missing or wrong API key: send the header `Authorization: Api-Key <key>`\n",
            )
                .into_response();
        }
    }
    let Ok(permit) = app.connections.clone().try_acquire_owned() else {
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "d2vla serve: the server has its {} connections (--max-connections); try again later\n",
                app.limits.max_connections
            ),
        )
            .into_response();
    };
    let size = app.limits.max_message_bytes;
    ws.max_message_size(size)
        .max_frame_size(size)
        .on_upgrade(move |socket| connection(app, socket, permit))
}

/// `Authorization: Api-Key <key>`, compared in constant time.
fn api_key_matches(headers: &HeaderMap, key: &str) -> bool {
    use subtle::ConstantTimeEq;
    let want = format!("Api-Key {key}");
    headers
        .get_all(axum::http::header::AUTHORIZATION)
        .iter()
        .any(|v| bool::from(v.as_bytes().ct_eq(want.as_bytes())))
}

/// One connection: the metadata, then lockstep calls until the client
/// leaves or a call fails.
async fn connection(app: Arc<App>, mut socket: WebSocket, _permit: OwnedSemaphorePermit) {
    let id = app.next_id.fetch_add(1, Ordering::Relaxed);
    let result = session(&app, &mut socket, id).await;
    let _ = app.worker.send(worker::Msg::Close(id));
    if let Err(e) = result {
        refuse(&mut socket, &e.to_string()).await;
    }
}

/// How a connection ends on an error: one text frame naming the problem,
/// then close code 1011 (its reason the same text, cut to fit), then the
/// client's close is awaited briefly (reading what it still sends, so it
/// sees both frames rather than a reset).
async fn refuse(socket: &mut WebSocket, problem: &str) {
    let text = format!("d2vla serve: {problem}");
    let reason: String = {
        let mut r = String::new();
        for c in text.chars() {
            if r.len() + c.len_utf8() > 123 {
                break;
            }
            r.push(c);
        }
        r
    };
    let t = Duration::from_secs(2);
    let _ = tokio::time::timeout(t, socket.send(Message::text(text))).await;
    let close = Message::Close(Some(CloseFrame {
        code: axum::extract::ws::close_code::ERROR,
        reason: reason.into(),
    }));
    let _ = tokio::time::timeout(t, socket.send(close)).await;
    let answered = tokio::time::timeout(t, async {
        while let Some(Ok(m)) = socket.recv().await {
            if matches!(m, Message::Close(_)) {
                return true;
            }
        }
        false
    })
    .await;
    if !matches!(answered, Ok(true)) {
        // The stream broke (a message over the size bound is left unread
        // mid-frame): closing now would reset the connection, and a reset
        // makes the client's kernel drop the two frames before its reader
        // sees them. Give it a moment to read them first.
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// The connection's calls; `Ok` when the client left.
async fn session(app: &App, socket: &mut WebSocket, id: u64) -> Result<(), ServeError> {
    if socket
        .send(Message::Binary(app.metadata.clone().into()))
        .await
        .is_err()
    {
        return Ok(());
    }
    let idle = app.limits.idle_timeout;
    let mut prev_total: Option<Duration> = None;
    loop {
        // As openpi's server: the total runs from before the wait for the
        // message to after the reply is sent.
        let start = Instant::now();
        let deadline = tokio::time::Instant::now() + idle;
        let bytes =
            loop {
                let msg = match tokio::time::timeout_at(deadline, socket.recv()).await {
                    Err(_) => {
                        return Err(ServeError::Limit(format!(
                            "closed after {} s without a call (--idle-timeout)",
                            idle.as_secs_f64()
                        )))
                    }
                    Ok(None) => return Ok(()),
                    Ok(Some(Err(e))) => return read_error(e, app.limits.max_message_bytes),
                    Ok(Some(Ok(m))) => m,
                };
                match msg {
                    Message::Binary(b) => break b,
                    Message::Text(_) => return Err(ServeError::Protocol(
                        "expected a binary frame holding a msgpack observation, got a text frame"
                            .into(),
                    )),
                    Message::Close(_) => return Ok(()),
                    // Keepalive pings do not count as calls (tungstenite answers them).
                    Message::Ping(_) | Message::Pong(_) => continue,
                }
            };
        let infer_start = Instant::now();
        let reply = call(app, id, bytes.to_vec()).await?;
        let server_ms = infer_start.elapsed().as_secs_f64() * 1e3;
        let out =
            protocol::encode_reply(&reply, server_ms, prev_total.map(|d| d.as_secs_f64() * 1e3));
        let sent = tokio::time::timeout(idle, socket.send(Message::Binary(out.into()))).await;
        if !matches!(sent, Ok(Ok(()))) {
            // The client is gone (or stopped reading): nobody to tell.
            return Ok(());
        }
        prev_total = Some(start.elapsed());
    }
}

/// A read that failed: over the size bound (tell the client), or a broken
/// connection or protocol violation (tell it what we can).
fn read_error(e: axum::Error, limit: usize) -> Result<(), ServeError> {
    use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError, ProtocolError};
    let inner = e.into_inner();
    match inner.downcast_ref::<WsError>() {
        Some(WsError::Capacity(CapacityError::MessageTooLong { size, .. })) => {
            Err(ServeError::Limit(format!(
                "a message of {size} bytes is over the {limit}-byte limit (--max-message-mib)"
            )))
        }
        Some(WsError::ConnectionClosed | WsError::AlreadyClosed | WsError::Io(_)) => Ok(()),
        Some(WsError::Protocol(ProtocolError::ResetWithoutClosingHandshake)) => Ok(()),
        _ => Err(ServeError::Protocol(format!("a websocket error: {inner}"))),
    }
}

/// One call through the shared pieces: decode and prepare on the blocking
/// pool, step on the engine's thread, the robot's actions here.
async fn call(app: &App, id: u64, bytes: Vec<u8>) -> Result<Reply, ServeError> {
    let (robot, cfg) = (app.robot.clone(), app.cfg.clone());
    let (reset, noise, call) = tokio::task::spawn_blocking(move || {
        let req = protocol::decode_request(&bytes, cfg.action_horizon, cfg.action_dim)?;
        let call = robot.prepare(&req.obs)?;
        Ok::<_, ServeError>((req.reset, req.noise, call))
    })
    .await
    .map_err(|e| ServeError::Engine(format!("preparing the call failed: {e}")))??;
    let permit = app.queue.clone().try_acquire_owned().map_err(|_| {
        ServeError::Limit(format!(
            "the server has {} calls queued for the GPU (--max-queued-calls); try again later",
            app.limits.max_queued_calls
        ))
    })?;
    let (tx, rx) = oneshot::channel();
    let job = worker::Job {
        conn: id,
        call,
        reset,
        noise,
        reply: tx,
        _permit: permit,
    };
    let gone = || ServeError::Engine("the engine's thread stopped".into());
    app.worker
        .send(worker::Msg::Call(Box::new(job)))
        .map_err(|_| gone())?;
    let done = rx.await.map_err(|_| gone())??;
    finish(&app.robot, done)
}

/// The engine's chunk → the reply (robot units).
fn finish(robot: &Robot, done: worker::Done) -> Result<Reply, ServeError> {
    let actions = robot.finish(&done.call, &done.chunk)?;
    let dims = robot.policy().preset().action_dims();
    Ok(Reply {
        horizon: actions.len() / dims,
        dims,
        actions,
        policy_ms: done.chunk.latency.as_secs_f64() * 1e3,
        info: CallInfo {
            kind: match done.chunk.kind {
                CallKind::Slow => "slow",
                CallKind::Fast => "fast",
            },
            t: done.chunk.t,
            history_tokens: done.history,
            new_episode: done.new_episode,
            batch: done.batch,
            warning: done.call.warning,
        },
    })
}

/// What the library returns for a client's messages stepped alone in one
/// episode, without a socket or the worker: the same decoding, `reset`,
/// `noise` and new-prompt rules as a connection, each call through
/// `Robot::prepare`, `Episode::step`/`step_with_noise`, `Robot::finish`.
/// The reference the client tests compare the server with
/// (`d2vla serve --offline`).
pub fn offline(
    engine: &Engine,
    robot: &Robot,
    messages: &[Vec<u8>],
) -> Result<Vec<Reply>, ServeError> {
    let cfg = engine.config();
    let mut episode: Option<(crate::engine::Episode<'_>, String)> = None;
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
        let (ep, _) = episode.as_mut().expect("started above");
        let obs = call.observation();
        let chunk = match &req.noise {
            Some(x) => ep.step_with_noise(&obs, x),
            None => ep.step(&obs),
        }
        .map_err(|e| at(e.into()))?;
        let views = ep.last_views().map_err(|e| at(e.into()))?;
        let done = worker::Done {
            history: worker::history(chunk.kind, &views),
            chunk,
            call,
            new_episode: new,
            batch: 1,
        };
        out.push(finish(robot, done)?);
    }
    Ok(out)
}

/// The metadata a client receives on connect, decoded.
pub fn metadata(robot: &Robot) -> Value {
    robot.policy().metadata()
}
