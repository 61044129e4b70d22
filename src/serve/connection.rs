//! One client: the handshake (API key, connection bound, the websocket
//! upgrade), `/healthz`, and the connection's lockstep calls.
//!
//! The upgrade is hyper's, the websocket tokio-tungstenite's, so that a
//! message over the size bound can be answered the way openpi's client
//! understands: the server's text frame and close, then the rest of the
//! message read and thrown away (never buffered) until the client has sent
//! it all and reads the text — its `RuntimeError` carries the server's
//! words, not a reset connection.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{ConnectInfo, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use hyper_util::rt::TokioIo;
use tokio::io::AsyncReadExt;
use tokio::sync::{oneshot, OwnedSemaphorePermit};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;
use tracing::{debug, info, warn};

use crate::engine::CallKind;

use super::{protocol, worker, App, CallInfo, Phase, Reply, Robot, ServeError};

type Ws = WebSocketStream<TokioIo<hyper::upgrade::Upgraded>>;

/// `GET /healthz`: 200 `OK` when serving (openpi's answer), else 503 with
/// a JSON body saying why (`loading`, `stopping`, `failed`): a balancer
/// sends no robot to a server that is not ready.
pub(crate) async fn healthz(State(app): State<Arc<App>>) -> Response {
    let unavailable = |body: serde_json::Value| {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::CONTENT_TYPE, "application/json")],
            format!("{body}\n"),
        )
            .into_response()
    };
    if *app.stopping.borrow() {
        return unavailable(serde_json::json!({"status": "stopping"}));
    }
    let phase = app.phase.borrow().clone();
    match phase {
        Phase::Ready(_) => "OK\n".into_response(),
        Phase::Loading { since } => unavailable(serde_json::json!({
            "status": "loading",
            "elapsed_s": (since.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        })),
        Phase::Failed(e) => unavailable(serde_json::json!({"status": "failed", "error": e})),
    }
}

/// Who is connecting: the socket's peer, and a balancer's
/// `X-Forwarded-For` where one sent it.
fn peer_of(addr: SocketAddr, headers: &HeaderMap) -> String {
    match headers.get("x-forwarded-for").and_then(|v| v.to_str().ok()) {
        Some(f) => format!("{addr} (for {f})"),
        None => addr.to_string(),
    }
}

fn refused(status: StatusCode, peer: &str, reason: String) -> Response {
    info!(%peer, status = status.as_u16(), %reason, "connection refused");
    (status, format!("d2vla serve: {reason}\n")).into_response()
}

/// The handshake: the API key, the stop, the connection bound, then the
/// websocket upgrade (a client may connect while the engine loads: it is
/// accepted and waits for the metadata).
pub(crate) async fn upgrade(
    State(app): State<Arc<App>>,
    ConnectInfo(addr): ConnectInfo<SocketAddr>,
    mut req: Request,
) -> Response {
    let peer = peer_of(addr, req.headers());
    if let Some(key) = &app.api_key {
        if !api_key_matches(req.headers(), key) {
            return refused(
                StatusCode::UNAUTHORIZED,
                &peer,
                "missing or wrong API key: send the header `Authorization: Api-Key <key>`".into(),
            );
        }
    }
    if *app.stopping.borrow() {
        return refused(
            StatusCode::SERVICE_UNAVAILABLE,
            &peer,
            "the server is stopping".into(),
        );
    }
    let Some(accept) = websocket_accept(req.headers()) else {
        return refused(
            StatusCode::UPGRADE_REQUIRED,
            &peer,
            "this is a websocket policy server (openpi's protocol): connect with a websocket client; GET /healthz for its health".into(),
        );
    };
    let Some(on_upgrade) = req.extensions_mut().remove::<hyper::upgrade::OnUpgrade>() else {
        return refused(
            StatusCode::BAD_REQUEST,
            &peer,
            "the connection cannot be upgraded".into(),
        );
    };
    let Ok(permit) = app.connections.clone().try_acquire_owned() else {
        return refused(
            StatusCode::SERVICE_UNAVAILABLE,
            &peer,
            format!(
                "the server has its {} connections (--max-connections); try again later",
                app.limits.max_connections
            ),
        );
    };
    let size = app.limits.max_message_bytes;
    let config = WebSocketConfig::default()
        .max_message_size(Some(size))
        .max_frame_size(Some(size));
    tokio::spawn(async move {
        match on_upgrade.await {
            Ok(upgraded) => {
                let ws = WebSocketStream::from_raw_socket(
                    TokioIo::new(upgraded),
                    Role::Server,
                    Some(config),
                )
                .await;
                connection(app, ws, permit, peer).await;
            }
            Err(e) => info!(%peer, error = %e, "the websocket upgrade failed"),
        }
    });
    let mut r = StatusCode::SWITCHING_PROTOCOLS.into_response();
    let h = r.headers_mut();
    h.insert(header::CONNECTION, HeaderValue::from_static("upgrade"));
    h.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
    h.insert(header::SEC_WEBSOCKET_ACCEPT, accept);
    r
}

/// A websocket handshake's `Sec-WebSocket-Accept` (RFC 6455 §4.2), or
/// `None` when the request is not one.
fn websocket_accept(h: &HeaderMap) -> Option<HeaderValue> {
    let has = |name: header::HeaderName, token: &str| {
        h.get_all(name).iter().any(|v| {
            v.to_str()
                .is_ok_and(|s| s.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
        })
    };
    if !has(header::CONNECTION, "upgrade") || !has(header::UPGRADE, "websocket") {
        return None;
    }
    if h.get(header::SEC_WEBSOCKET_VERSION)?.as_bytes() != b"13" {
        return None;
    }
    let key = h.get(header::SEC_WEBSOCKET_KEY)?;
    let accept = tokio_tungstenite::tungstenite::handshake::derive_accept_key(key.as_bytes());
    HeaderValue::from_str(&accept).ok()
}

/// `Authorization: Api-Key <key>`, compared in constant time.
fn api_key_matches(headers: &HeaderMap, key: &str) -> bool {
    use subtle::ConstantTimeEq;
    let want = format!("Api-Key {key}");
    headers
        .get_all(header::AUTHORIZATION)
        .iter()
        .any(|v| bool::from(v.as_bytes().ct_eq(want.as_bytes())))
}

/// How a connection ended.
enum End {
    /// The client closed or went away.
    Left,
    /// The server stops.
    Stopped,
    /// A bad message, a bound, a failed call: the client is told.
    Refused(ServeError),
    /// A message over the size bound: told, then the rest read and dropped.
    Oversized(ServeError, usize),
}

/// What a connection did, for its closing log line.
#[derive(Default)]
struct Tally {
    calls: u64,
    episodes: u64,
}

/// One connection: wait for the engine, the metadata, then lockstep calls
/// until the client leaves, a call fails or the server stops.
async fn connection(app: Arc<App>, mut ws: Ws, permit: OwnedSemaphorePermit, peer: String) {
    let id = app.next_id.fetch_add(1, Ordering::Relaxed);
    info!(connection = id, %peer, "connection opened");
    let mut tally = Tally::default();
    let end = session(&app, &mut ws, id, &mut tally).await;
    let _ = app.worker.send(worker::Msg::Close(id));
    let reason = match &end {
        End::Left => "the client left".to_string(),
        End::Stopped => "the server stops".to_string(),
        End::Refused(e) | End::Oversized(e, _) => e.to_string(),
    };
    match &end {
        End::Refused(_) | End::Oversized(..) => info!(
            connection = id, %peer, calls = tally.calls, episodes = tally.episodes, %reason,
            "connection closed: refused"
        ),
        _ => info!(
            connection = id, %peer, calls = tally.calls, episodes = tally.episodes, %reason,
            "connection closed"
        ),
    }
    match end {
        End::Left => {}
        End::Stopped => {
            let close = CloseFrame {
                code: CloseCode::Away,
                reason: "d2vla serve: the server is stopping".into(),
            };
            let _ = tokio::time::timeout(Duration::from_secs(2), ws.close(Some(close))).await;
        }
        End::Refused(e) => refuse(&mut ws, &e.to_string(), None).await,
        End::Oversized(e, size) => refuse(&mut ws, &e.to_string(), Some(size)).await,
    }
    drop(permit);
}

/// How a connection ends on an error: one text frame naming the problem,
/// then close code 1011 (its reason the same text, cut to fit). Then, after
/// an oversized message (`drain`: its announced size), the rest of it is
/// read and dropped until the client has sent it and gone quiet; otherwise
/// the client's close is awaited briefly, so it sees both frames rather
/// than a reset.
async fn refuse(ws: &mut Ws, problem: &str, drain: Option<usize>) {
    let text = format!("d2vla serve: {problem}");
    let mut reason = String::new();
    for c in text.chars() {
        if reason.len() + c.len_utf8() > 123 {
            break;
        }
        reason.push(c);
    }
    let t = Duration::from_secs(2);
    let _ = tokio::time::timeout(t, ws.send(Message::text(text))).await;
    let close = Message::Close(Some(CloseFrame {
        code: CloseCode::Error,
        reason: reason.into(),
    }));
    let _ = tokio::time::timeout(t, ws.send(close)).await;
    match drain {
        Some(size) => discard(ws, size).await,
        None => {
            let _ = tokio::time::timeout(t, async {
                while let Some(Ok(m)) = ws.next().await {
                    if matches!(m, Message::Close(_)) {
                        return;
                    }
                }
            })
            .await;
        }
    }
}

/// Reads and drops what the client still sends of an oversized message
/// (at most its size and a little more, 30 s at most, until 1 s of quiet),
/// through one small buffer.
async fn discard(ws: &mut Ws, size: usize) {
    let io = ws.get_mut();
    let mut buf = vec![0u8; 64 << 10];
    let (mut left, deadline) = (size + (1 << 20), Instant::now() + Duration::from_secs(30));
    while left > 0 && Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(1), io.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => left = left.saturating_sub(n),
            _ => break,
        }
    }
}

/// The connection's calls.
async fn session(app: &App, ws: &mut Ws, id: u64, tally: &mut Tally) -> End {
    let mut stopping = app.stopping.clone();
    let mut phase = app.phase.clone();
    // Wait for the engine (a client that connected while it loads).
    let metadata = loop {
        let now = phase.borrow_and_update().clone();
        match now {
            Phase::Ready(l) => break l.metadata.clone(),
            Phase::Failed(e) => {
                return End::Refused(ServeError::Start(format!("the model failed to load: {e}")))
            }
            Phase::Loading { .. } => {}
        }
        // The socket is read meanwhile, so the client's keepalive pings are
        // answered (openpi's client gives up after 20 s without a pong).
        tokio::select! {
            r = phase.changed() => if r.is_err() { return End::Stopped },
            _ = stopping.wait_for(|s| *s) => return End::Stopped,
            m = ws.next() => match m {
                Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => {}
                Some(Ok(Message::Binary(_) | Message::Text(_))) => {
                    return End::Refused(ServeError::Protocol(
                        "a message before the server's metadata frame: wait for it (the model is loading)".into(),
                    ))
                }
                _ => return End::Left,
            },
        }
    };
    if ws.send(Message::Binary(metadata.into())).await.is_err() {
        return End::Left;
    }
    let mut prev_total: Option<Duration> = None;
    // The previous call, message in to reply out (`--rtc --control-hz`).
    let mut prev_call: Option<Duration> = None;
    loop {
        if *stopping.borrow() {
            return End::Stopped;
        }
        // As openpi's server: the total runs from before the wait for the
        // message to after the reply is sent.
        let start = Instant::now();
        let bytes = tokio::select! {
            m = next_message(ws, app.limits.idle_timeout, app.limits.max_message_bytes) => match m {
                Ok(b) => b,
                Err(end) => return end,
            },
            _ = stopping.wait_for(|s| *s) => return End::Stopped,
        };
        let infer_start = Instant::now();
        let (reply, prepare_ms) = match call(app, id, bytes, prev_call).await {
            Ok(r) => r,
            Err(e) => return End::Refused(e),
        };
        tally.calls += 1;
        tally.episodes += reply.info.new_episode as u64;
        let server_ms = infer_start.elapsed().as_secs_f64() * 1e3;
        debug!(
            connection = id,
            episode = reply.info.episode,
            kind = reply.info.kind,
            t = reply.info.t,
            batch = reply.info.batch,
            prepare_ms,
            queue_ms = reply.queue_ms,
            infer_ms = reply.policy_ms,
            server_ms,
            "call"
        );
        let out =
            protocol::encode_reply(&reply, server_ms, prev_total.map(|d| d.as_secs_f64() * 1e3));
        let t = app.limits.idle_timeout.unwrap_or(Duration::from_secs(300));
        let sent = tokio::time::timeout(t, ws.send(Message::Binary(out.into()))).await;
        if !matches!(sent, Ok(Ok(()))) {
            // The client is gone (or stopped reading): nobody to tell.
            return End::Left;
        }
        prev_total = Some(start.elapsed());
        prev_call = Some(infer_start.elapsed());
    }
}

/// The next binary message (pings answered by tungstenite, not calls).
async fn next_message(ws: &mut Ws, idle: Option<Duration>, limit: usize) -> Result<Vec<u8>, End> {
    let deadline = idle.map(|d| tokio::time::Instant::now() + d);
    loop {
        let next = match deadline {
            Some(d) => match tokio::time::timeout_at(d, ws.next()).await {
                Ok(m) => m,
                Err(_) => {
                    return Err(End::Refused(ServeError::Limit(format!(
                        "closed after {} s without a call (--idle-timeout)",
                        idle.unwrap_or_default().as_secs_f64()
                    ))))
                }
            },
            None => ws.next().await,
        };
        match next {
            None => return Err(End::Left),
            Some(Err(e)) => return Err(read_error(e, limit)),
            Some(Ok(Message::Binary(b))) => return Ok(b.to_vec()),
            Some(Ok(Message::Text(_))) => {
                return Err(End::Refused(ServeError::Protocol(
                    "expected a binary frame holding a msgpack observation, got a text frame"
                        .into(),
                )))
            }
            Some(Ok(Message::Close(_))) => return Err(End::Left),
            Some(Ok(_)) => continue,
        }
    }
}

/// A read that failed: over the size bound (tell the client), or a broken
/// connection or protocol violation (tell it what we can).
fn read_error(e: tokio_tungstenite::tungstenite::Error, limit: usize) -> End {
    use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError, ProtocolError};
    match e {
        WsError::Capacity(CapacityError::MessageTooLong { size, .. }) => End::Oversized(
            ServeError::Limit(format!(
                "a message of {size} bytes is over the {limit}-byte limit (--max-message-mib)"
            )),
            size,
        ),
        WsError::ConnectionClosed | WsError::AlreadyClosed | WsError::Io(_) => End::Left,
        WsError::Protocol(ProtocolError::ResetWithoutClosingHandshake) => End::Left,
        e => End::Refused(ServeError::Protocol(format!("a websocket error: {e}"))),
    }
}

/// One call through the shared pieces: decode and prepare on the blocking
/// pool, step on the engine's thread, the robot's actions here. With the
/// reply, the milliseconds decoding and preparing took. `prev_latency`:
/// the connection's previous call, for `--rtc`'s delay.
async fn call(
    app: &App,
    id: u64,
    bytes: Vec<u8>,
    prev_latency: Option<Duration>,
) -> Result<(Reply, f64), ServeError> {
    let (robot, cfg) = (app.robot.clone(), app.cfg.clone());
    let started = Instant::now();
    let (req, call) = tokio::task::spawn_blocking(move || {
        let mut req = protocol::decode_request(&bytes, cfg.action_horizon, cfg.action_dim)?;
        let call = robot.prepare(&req.obs)?;
        req.obs = crate::engine::Value::Nil;
        Ok::<_, ServeError>((req, call))
    })
    .await
    .map_err(|e| ServeError::Engine(format!("preparing the call failed: {e}")))??;
    let prepare_ms = started.elapsed().as_secs_f64() * 1e3;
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
        reset: req.reset,
        noise: req.noise,
        executed: req.executed,
        rtc_delay: req.rtc_delay,
        prev_latency,
        prefix: None,
        reply: tx,
        _permit: permit,
        queued: Instant::now(),
    };
    let gone = || ServeError::Engine("the engine's thread stopped".into());
    app.worker
        .send(worker::Msg::Call(Box::new(job)))
        .map_err(|_| gone())?;
    let done = rx.await.map_err(|_| gone())??;
    Ok((finish(&app.robot, done, id)?, prepare_ms))
}

/// The engine's chunk → the reply (robot units).
pub(crate) fn finish(
    robot: &Robot,
    done: worker::Done,
    connection: u64,
) -> Result<Reply, ServeError> {
    let actions = robot.finish(&done.call, &done.chunk)?;
    let dims = robot.policy().preset().action_dims();
    if let Some(w) = &done.call.warning {
        warn!(connection, warning = %w, "prompt cut");
    }
    Ok(Reply {
        horizon: actions.len() / dims,
        dims,
        actions,
        model_actions: done.chunk.actions.clone(),
        policy_ms: done.chunk.latency.as_secs_f64() * 1e3,
        queue_ms: done.queue_ms,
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
            connection,
            episode: done.episode,
            rtc: done.rtc,
        },
    })
}
