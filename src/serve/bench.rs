//! `d2vla serve-bench`: the server under load. One episode stepped alone
//! through the library (the same per-call work as a server call, no socket)
//! is the baseline; then 1, 4, 16 … websocket clients call a server on this
//! machine in lockstep, each its own episode, and the calls per second and
//! the round-trip latency percentiles are measured over the calls after a
//! warmup, all clients started together.

use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use rmpv::Value as Mp;
use tokio_tungstenite::tungstenite::Message;

use crate::engine::{Array, Value};

use super::{protocol, ServeConfig, ServeError, Server};

/// One load level's figures.
#[derive(Clone, Debug)]
pub struct Level {
    /// Clients (0: the baseline, one episode stepped alone without a server).
    pub clients: usize,
    pub calls: usize,
    pub calls_per_s: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    /// Mean calls per submission the server's replies report.
    pub mean_batch: f64,
}

impl Level {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "clients": self.clients,
            "calls": self.calls,
            "calls_per_s": self.calls_per_s,
            "p50_ms": self.p50_ms,
            "p99_ms": self.p99_ms,
            "mean_batch": self.mean_batch,
        })
    }
}

/// A LIBERO-shaped observation as openpi's LIBERO client sends it: two
/// 224×224 uint8 HWC frames, the 8-value state, the prompt.
pub fn libero_observation(seed: u8, prompt: &str) -> Value {
    let frame = |k: u8| {
        let data: Vec<u8> = (0..224 * 224 * 3)
            .map(|i| (i as u32 * 31 + k as u32 * 7 + seed as u32) as u8)
            .collect();
        Value::Array(Array::from_u8(vec![224, 224, 3], &data))
    };
    let state: Vec<f32> = (0..8)
        .map(|i| 0.1 * i as f32 - 0.2 + 0.01 * seed as f32)
        .collect();
    Value::map([
        ("observation/image", frame(0)),
        ("observation/wrist_image", frame(1)),
        (
            "observation/state",
            Value::Array(Array::from_f32(vec![8], &state)),
        ),
        ("prompt", Value::str(prompt)),
    ])
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

fn level(clients: usize, mut lat_ms: Vec<f64>, wall: Duration, batches: &[usize]) -> Level {
    lat_ms.sort_by(f64::total_cmp);
    Level {
        clients,
        calls: lat_ms.len(),
        calls_per_s: lat_ms.len() as f64 / wall.as_secs_f64(),
        p50_ms: percentile(&lat_ms, 0.5),
        p99_ms: percentile(&lat_ms, 0.99),
        mean_batch: if batches.is_empty() {
            1.0
        } else {
            batches.iter().sum::<usize>() as f64 / batches.len() as f64
        },
    }
}

/// The baseline: one episode, `calls` calls after `warmup`, each through
/// `Robot::prepare`, a step and `Robot::finish`.
pub fn alone(config: &ServeConfig, warmup: usize, calls: usize) -> Result<Level, ServeError> {
    let robot = config.robot()?;
    let (_gpu, engine) = config.load_engine()?;
    let msg = protocol::encode(&protocol::to_mp(&libero_observation(0, "pick up the bowl")));
    let cfg = engine.config().clone();
    let mut episode = None;
    let mut lat = Vec::with_capacity(calls);
    let mut wall = Duration::ZERO;
    for i in 0..warmup + calls {
        let t0 = Instant::now();
        let req = protocol::decode_request(&msg, cfg.action_horizon, cfg.action_dim)?;
        let call = robot.prepare(&req.obs)?;
        let ep = match &mut episode {
            Some(ep) => ep,
            None => episode.insert(engine.start_episode(&call.ids)?),
        };
        let chunk = ep.step(&call.observation())?;
        robot.finish(&call, &chunk)?;
        let dt = t0.elapsed();
        if i >= warmup {
            lat.push(dt.as_secs_f64() * 1e3);
            wall += dt;
        }
    }
    Ok(level(0, lat, wall, &[]))
}

/// `clients` websocket clients against a server of `config` (its address
/// replaced by a free loopback port).
pub fn served(
    config: &ServeConfig,
    clients: usize,
    warmup: usize,
    calls: usize,
) -> Result<Level, ServeError> {
    let mut config = config.clone();
    config.addr = ([127, 0, 0, 1], 0).into();
    config.limits.max_connections = config.limits.max_connections.max(clients);
    config.limits.max_queued_calls = config.limits.max_queued_calls.max(clients);
    let server = Server::start(config)?;
    let url = format!("ws://{}", server.addr());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| ServeError::Start(format!("the client runtime: {e}")))?;
    let barrier = Arc::new(tokio::sync::Barrier::new(clients));
    let results = rt.block_on(async {
        let mut tasks = Vec::new();
        for c in 0..clients {
            let (url, barrier) = (url.clone(), barrier.clone());
            tasks.push(tokio::spawn(async move {
                client(&url, c, barrier, warmup, calls).await
            }));
        }
        let mut out = Vec::new();
        for t in tasks {
            out.push(
                t.await
                    .map_err(|e| ServeError::Engine(format!("a bench client failed: {e}")))?,
            );
        }
        Ok::<_, ServeError>(out)
    })?;
    server.stop();
    let mut lat = Vec::new();
    let mut batches = Vec::new();
    let mut wall = Duration::ZERO;
    for r in results {
        let (l, b, w) = r?;
        lat.extend(l);
        batches.extend(b);
        wall = wall.max(w);
    }
    Ok(level(clients, lat, wall, &batches))
}

/// One client: warmup calls, the barrier, measured calls; returns the
/// latencies, the batch sizes the replies report, and its measured wall.
async fn client(
    url: &str,
    seed: usize,
    barrier: Arc<tokio::sync::Barrier>,
    warmup: usize,
    calls: usize,
) -> Result<(Vec<f64>, Vec<usize>, Duration), ServeError> {
    let fail = |e: String| ServeError::Engine(format!("bench client {seed}: {e}"));
    let (mut ws, _) = tokio_tungstenite::connect_async(url)
        .await
        .map_err(|e| fail(e.to_string()))?;
    ws.next()
        .await
        .ok_or_else(|| fail("no metadata".into()))?
        .map_err(|e| fail(e.to_string()))?;
    let obs = libero_observation(seed as u8, "pick up the bowl");
    let msg: Vec<u8> = protocol::encode(&protocol::to_mp(&obs));
    let mut lat = Vec::with_capacity(calls);
    let mut batches = Vec::with_capacity(calls);
    let mut measured = Instant::now();
    for i in 0..warmup + calls {
        if i == warmup {
            barrier.wait().await;
            measured = Instant::now();
        }
        let t0 = Instant::now();
        ws.send(Message::binary(msg.clone()))
            .await
            .map_err(|e| fail(e.to_string()))?;
        let reply = loop {
            match ws.next().await {
                Some(Ok(Message::Binary(b))) => break b,
                Some(Ok(Message::Text(t))) => return Err(fail(t.to_string())),
                Some(Ok(_)) => continue,
                Some(Err(e)) => return Err(fail(e.to_string())),
                None => return Err(fail("the server closed the connection".into())),
            }
        };
        if i >= warmup {
            lat.push(t0.elapsed().as_secs_f64() * 1e3);
            batches.push(reply_batch(&reply));
        }
    }
    let wall = measured.elapsed();
    let _ = ws.close(None).await;
    Ok((lat, batches, wall))
}

/// The `d2vla.batch` of a reply (1 if absent).
fn reply_batch(reply: &[u8]) -> usize {
    let Ok(mp) = rmpv::decode::read_value(&mut &reply[..]) else {
        return 1;
    };
    let get = |m: &Mp, k: &str| {
        m.as_map()
            .and_then(|m| m.iter().find(|(key, _)| key.as_str() == Some(k)))
            .map(|(_, v)| v.clone())
    };
    get(&mp, "d2vla")
        .and_then(|d| get(&d, "batch"))
        .and_then(|b| b.as_u64())
        .map_or(1, |b| b as usize)
}
