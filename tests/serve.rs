//! `d2vla serve` over real websockets on the loopback: concurrent clients
//! each get their own episode's results (equal to the library stepping each
//! alone, `serve::offline`), bad input and bad clients end only their own
//! connection with a clear message, the bounds hold, and a soak keeps the
//! server's memory flat.
//!
//! Every test runs on each backend of `D2VLA_TEST_BACKENDS` (default
//! `vulkan,gl`), one test at a time. Every server and engine of a backend
//! loads on one device (`ServeConfig::device`), so each pipeline compiles
//! once (tens of seconds for the first engine on a software adapter with
//! Mesa's shader cache off); per backend the tests share one LIBERO server (API key, 1 MiB messages, a seed, a
//! default prompt, a record folder) and one engine stepping their scripts
//! alone and replaying the recorded episodes; only the bounds get a server
//! of their own (which also shows readiness: the port bound before the
//! load, `/healthz` 503 then 200, an early client served, the metadata map,
//! and the stop writing the open episode's record), and real-time chunking
//! another (`--rtc`: the d and e each reply says, guided calls replayed
//! from their record bit for bit).
//!
//! The soak makes 100 calls a client; its long form, 500 (or
//! `D2VLA_SOAK_CALLS`), is `--ignored`: `cargo test --test serve --
//! --ignored` (CI runs it).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use rmpv::Value as Mp;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};

use d2vla::engine::{
    init_checkpoint, Array, Engine, EpisodeFile, Mode, ModelConfig, PolicyInput, PolicyPreset,
    Robot, StoreDType, Value,
};
use d2vla::kernels::{Gpu, GpuOptions};
use d2vla::serve::{offline, protocol, Limits, ServeConfig, Server};

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// One test at a time: the servers and engines of a backend share one
/// device, and wgpu's GL backend panics when a thread waits more than 6 s
/// for its context (a pipeline's compile on llvmpipe can take that).
fn turn() -> std::sync::MutexGuard<'static, ()> {
    static TURN: Mutex<()> = Mutex::new(());
    TURN.lock().unwrap_or_else(|p| p.into_inner())
}

fn backends() -> Vec<(String, GpuOptions)> {
    d2vla::ensure_xdg_runtime_dir();
    let list = std::env::var("D2VLA_TEST_BACKENDS").unwrap_or_else(|_| "vulkan,gl".into());
    let out: Vec<_> = list
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|name| {
            let b = wgpu::Backends::from_comma_list(name);
            assert!(
                !b.is_empty(),
                "D2VLA_TEST_BACKENDS names an unknown backend '{name}'"
            );
            (
                name.to_string(),
                GpuOptions {
                    backends: Some(b),
                    ..GpuOptions::from_env()
                },
            )
        })
        .collect();
    assert!(!out.is_empty(), "D2VLA_TEST_BACKENDS names no backend");
    out
}

fn checkpoint() -> PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let p = std::env::temp_dir().join(format!(
            "d2vla-serve-test-{}.safetensors",
            std::process::id()
        ));
        init_checkpoint(&ModelConfig::tiny(), 0, &p, StoreDType::F32).expect("tiny checkpoint");
        p
    })
    .clone()
}

/// Backend `gpu`'s one device, shared by every server and engine of this
/// test binary (`ServeConfig::device`): each pipeline compiles once.
fn device(gpu: &GpuOptions) -> Gpu {
    static MADE: Mutex<Vec<(String, Gpu)>> = Mutex::new(Vec::new());
    let key = format!("{:?}", gpu.backends);
    let mut made = MADE.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, g)) = made.iter().find(|(k, _)| *k == key) {
        return g.clone();
    }
    let g = Gpu::with_options(gpu).expect("an adapter on the backend");
    made.push((key, g.clone()));
    g
}

fn config(gpu: &GpuOptions, policy: PolicyPreset) -> ServeConfig {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let tokenizer = root.join("tests/fixtures/tokenizer/test.model");
    ServeConfig {
        checkpoint: checkpoint(),
        checkpoint_preset: None,
        tokenizer,
        prompt_format: None,
        norm_stats: root.join(format!("tests/fixtures/policy/{policy}_norm_stats.json")),
        policy,
        mode: Mode::D2vla,
        execute: None,
        model_options: Default::default(),
        gpu: gpu.clone(),
        device: Some(device(gpu)),
        addr: ([127, 0, 0, 1], 0).into(),
        api_key: None,
        limits: Limits::default(),
        default_prompt: None,
        seed: Some(SEED),
        record: None,
        rtc: None,
    }
}

/// The servers' seed.
const SEED: u64 = 11;

/// The shared LIBERO server's default prompt.
const DEFAULT_PROMPT: &str = "pick up the bowl";

/// A folder under cargo's target/tmp (one per name, emptied here: what a
/// run leaves is replaced by the next run's).
fn temp_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("serve-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Backend `name`'s shared LIBERO server's record folder.
fn record_dir(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("serve-records-{name}"))
}

/// The shared LIBERO server's API key.
const KEY: &str = "s3cret";

/// Backend `name`'s shared LIBERO server (API key [`KEY`], messages up to
/// 1 MiB), started on first use and serving until the process ends.
fn libero_server(name: &str, gpu: &GpuOptions) -> SocketAddr {
    static SERVERS: Mutex<BTreeMap<String, Server>> = Mutex::new(BTreeMap::new());
    // Stopped when the test binary exits, before the C++ libraries' static
    // destructors (LLVM's, SentencePiece's) run: a handler registered after
    // theirs runs before them. (Once, a run aborted at exit with a corrupt
    // heap; a server still at work then is the guess this rules out.)
    extern "C" fn stop_servers() {
        let taken = std::mem::take(&mut *SERVERS.lock().unwrap_or_else(|p| p.into_inner()));
        taken.into_values().for_each(Server::stop);
    }
    extern "C" {
        fn atexit(f: extern "C" fn()) -> std::os::raw::c_int;
    }
    static REGISTER: std::sync::Once = std::sync::Once::new();
    // SAFETY: atexit is libc's; the handler takes no arguments and does not
    // unwind (Server::stop sends a signal and joins the server's thread).
    REGISTER.call_once(|| unsafe {
        atexit(stop_servers);
    });
    let mut servers = SERVERS.lock().unwrap_or_else(|p| p.into_inner());
    servers
        .entry(name.to_string())
        .or_insert_with(|| {
            let mut cfg = config(gpu, PolicyPreset::Libero);
            cfg.limits.max_message_bytes = 1 << 20;
            cfg.api_key = Some(KEY.into());
            cfg.default_prompt = Some(DEFAULT_PROMPT.into());
            let _ = std::fs::remove_dir_all(record_dir(name));
            cfg.record = Some(record_dir(name));
            Server::start(cfg).expect("server starts")
        })
        .addr()
}

/// The eight concurrent clients' scripts.
fn eight_scripts() -> Vec<Vec<Vec<u8>>> {
    (0..8).map(|c| script(c, 8)).collect()
}

/// The two good clients' scripts beside the bad input.
fn good_scripts() -> Vec<Vec<Vec<u8>>> {
    (0..2).map(|c| script(10 + c, 10)).collect()
}

/// One engine per backend stepping scripts alone and replaying records.
struct Alone {
    _gpu: Gpu,
    engine: Engine,
    robot: Robot,
}

/// Backend `name`'s [`Alone`], loaded on first use.
fn alone(name: &str, gpu: &GpuOptions) -> &'static Alone {
    static MADE: Mutex<BTreeMap<String, &'static Alone>> = Mutex::new(BTreeMap::new());
    let mut made = MADE.lock().unwrap_or_else(|p| p.into_inner());
    made.entry(name.to_string()).or_insert_with(|| {
        let cfg = config(gpu, PolicyPreset::Libero);
        let robot = cfg.robot().expect("robot");
        let (gpu, engine) = cfg.load_engine().expect("engine");
        Box::leak(Box::new(Alone {
            _gpu: gpu,
            engine,
            robot,
        }))
    })
}

/// Every recorded episode of the eight clients replays (`d2vla::engine::
/// replay`, alone, with the file's noise) to the robot actions the server
/// sent, bit for bit.
fn replays_match(name: &str, a: &Alone, results: &[Ran]) {
    let dir = record_dir(name);
    let mut replayed = 0;
    for ran in results {
        for n in 0..3u64 {
            let path = record_of(name, &dir, ran.connection, n);
            let served: Vec<&Got> = ran.got.iter().filter(|g| g.episode == n).collect();
            replay_matches(name, a, &path, &served);
            replayed += 1;
        }
    }
    eprintln!("{name}: {replayed} recorded episodes replay to the served actions bit for bit");
}

/// Episode `n` of connection `connection`'s record in `dir`, waited for
/// (the writer thread writes it after the episode ends).
fn record_of(name: &str, dir: &std::path::Path, connection: u64, n: u64) -> PathBuf {
    let suffix = format!("-conn{connection}-ep{n}.safetensors");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let found = std::fs::read_dir(dir).ok().and_then(|d| {
            d.flatten()
                .map(|e| e.path())
                .find(|p| p.to_string_lossy().ends_with(&suffix))
        });
        match found {
            Some(p) => return p,
            None if std::time::Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(50))
            }
            None => panic!("{name}: no record *{suffix} in {}", dir.display()),
        }
    }
}

/// The record at `path` replays (alone, with the file's noise and RTC
/// keys) to the robot actions and steps of `served`, bit for bit.
fn replay_matches(name: &str, a: &Alone, path: &std::path::Path, served: &[&Got]) {
    let file = EpisodeFile::read(path).expect("the record reads");
    let out = d2vla::engine::replay(&a.engine, &file, false).expect("replay");
    assert_eq!(out.calls, served.len(), "{name}: {} calls", path.display());
    let per = out.horizon * out.dim;
    for (i, g) in served.iter().enumerate() {
        let input = PolicyInput {
            frames: Vec::new(),
            camera_available: Vec::new(),
            state: file.state[i * file.dim..(i + 1) * file.dim].to_vec(),
            state_unpadded_normalized: Vec::new(),
            raw_state: Vec::new(),
            prompt: String::new(),
        };
        let robot = a
            .robot
            .policy()
            .output(&input, &out.actions[i * per..(i + 1) * per], out.horizon)
            .expect("robot actions");
        let bits: Vec<u32> = robot.iter().map(|v| v.to_bits()).collect();
        assert_eq!(bits, g.actions, "{name}: {} call {i}", path.display());
        assert_eq!(
            out.t[i] as u64,
            g.t,
            "{name}: {} call {i} t",
            path.display()
        );
    }
}

/// A small deterministic generator for the observations.
struct Gen(u64);

impl Gen {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// A LIBERO observation as openpi's client sends it, with d2vla's extras.
fn libero(g: &mut Gen, prompt: &str, extra: Vec<(&str, Value)>) -> Value {
    let frame = |g: &mut Gen, h: usize, w: usize| {
        Value::Array(Array::from_u8(vec![h, w, 3], &g.bytes(h * w * 3)))
    };
    let state: Vec<f32> = (0..8).map(|_| g.unit() * 2.0 - 1.0).collect();
    let mut m = vec![
        ("observation/image", frame(g, 64, 48)),
        // One size for both cameras: an episode file holds frames of one size.
        ("observation/wrist_image", frame(g, 64, 48)),
        (
            "observation/state",
            Value::Array(Array::from_f32(vec![8], &state)),
        ),
        ("prompt", Value::str(prompt)),
    ];
    m.extend(extra);
    Value::map(m)
}

fn noise(g: &mut Gen) -> Value {
    let cfg = ModelConfig::tiny();
    let n = cfg.action_horizon * cfg.action_dim;
    let v: Vec<f32> = (0..n).map(|_| g.unit() * 2.0 - 1.0).collect();
    Value::Array(Array::from_f32(
        vec![cfg.action_horizon, cfg.action_dim],
        &v,
    ))
}

fn pack(v: &Value) -> Vec<u8> {
    protocol::encode(&protocol::to_mp(v))
}

/// Client `c`'s messages: its own frames, states and prompt; some calls
/// bring noise, one resets, one changes the prompt.
fn script(c: usize, calls: usize) -> Vec<Vec<u8>> {
    let mut g = Gen(1000 + c as u64);
    (0..calls)
        .map(|i| {
            let prompt = if i < 4 {
                format!("task {c}")
            } else {
                format!("task {c} then more")
            };
            let mut extra = Vec::new();
            if (i + c) % 3 == 1 {
                extra.push(("noise", noise(&mut g)));
            }
            if i == 6 {
                extra.push(("reset", Value::Bool(true)));
            }
            // Uneven calls (`executed`, E = 5, V = 15): t 0, 5, 8, 17 — a
            // fast call at δ = 8/15, then a slow one 17 − 0 ≥ 15 after.
            match i {
                2 => extra.push(("executed", Value::Int(3))),
                3 => extra.push(("executed", Value::Int(9))),
                _ => {}
            }
            pack(&libero(&mut g, &prompt, extra))
        })
        .collect()
}

/// What a reply says, for comparisons.
#[derive(Clone, Debug, PartialEq)]
struct Got {
    actions: Vec<u32>,
    shape: Vec<u64>,
    kind: String,
    t: u64,
    new_episode: bool,
    episode: u64,
}

fn field<'a>(m: &'a Mp, k: &str) -> &'a Mp {
    m.as_map()
        .and_then(|m| {
            m.iter()
                .find(|(key, _)| key.as_str() == Some(k) || key.as_slice() == Some(k.as_bytes()))
        })
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("reply has no `{k}`: {m}"))
}

/// A reply's [`Got`], its batch and its connection index.
fn parse_reply(bytes: &[u8]) -> (Got, u64, u64) {
    let mp = rmpv::decode::read_value(&mut &bytes[..]).expect("reply is msgpack");
    let a = field(&mp, "actions");
    assert!(field(a, "__ndarray__").as_bool() == Some(true));
    assert_eq!(field(a, "dtype").as_str(), Some("<f4"));
    let data = field(a, "data").as_slice().expect("array data is bin");
    let info = field(&mp, "d2vla");
    let batch = field(info, "batch").as_u64().unwrap();
    field(field(&mp, "policy_timing"), "infer_ms")
        .as_f64()
        .expect("policy_timing.infer_ms");
    field(field(&mp, "server_timing"), "infer_ms")
        .as_f64()
        .expect("server_timing.infer_ms");
    field(field(&mp, "server_timing"), "queue_ms")
        .as_f64()
        .expect("server_timing.queue_ms");
    let connection = field(info, "connection").as_u64().unwrap();
    (
        Got {
            actions: data
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            shape: field(a, "shape")
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap())
                .collect(),
            kind: field(info, "kind").as_str().unwrap().to_string(),
            t: field(info, "t").as_u64().unwrap(),
            new_episode: field(info, "new_episode").as_bool().unwrap(),
            episode: field(info, "episode").as_u64().unwrap(),
        },
        batch,
        connection,
    )
}

/// The library's answers to a script stepped alone as connection
/// `connection` of a server with [`SEED`].
fn expected(a: &Alone, connection: u64, script: &[Vec<u8>]) -> Vec<Got> {
    offline(&a.engine, &a.robot, (SEED, connection), None, script)
        .expect("offline")
        .into_iter()
        .map(|r| Got {
            actions: r.actions.iter().map(|a| a.to_bits()).collect(),
            shape: vec![r.horizon as u64, r.dims as u64],
            kind: r.info.kind.to_string(),
            t: r.info.t as u64,
            new_episode: r.info.new_episode,
            episode: r.info.episode,
        })
        .collect()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

async fn connect(addr: SocketAddr, key: Option<&str>) -> Result<Ws, WsError> {
    connect_with_meta(addr, key).await.map(|(ws, _)| ws)
}

/// A connection and the metadata it was sent.
async fn connect_with_meta(addr: SocketAddr, key: Option<&str>) -> Result<(Ws, Mp), WsError> {
    let mut req = format!("ws://{addr}").into_client_request()?;
    if let Some(k) = key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await?;
    match ws.next().await {
        Some(Ok(Message::Binary(b))) => {
            let meta = rmpv::decode::read_value(&mut &b[..]).expect("metadata is msgpack");
            assert!(meta.is_map(), "metadata: {meta}");
            Ok((ws, meta))
        }
        other => panic!("expected the metadata frame, got {other:?}"),
    }
}

/// `GET /healthz`: the status and the body.
async fn healthz(addr: SocketAddr) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).await.unwrap();
    let status = resp[9..12].parse().unwrap();
    let body = resp.split_once("\r\n\r\n").map(|(_, b)| b.to_string());
    (status, body.unwrap_or_default())
}

/// A DROID observation (two 48×64 frames, 7 joints and the gripper).
fn droid(g: &mut Gen) -> Vec<u8> {
    let frame = |g: &mut Gen| Value::Array(Array::from_u8(vec![48, 64, 3], &g.bytes(48 * 64 * 3)));
    let joints: Vec<f32> = (0..7).map(|_| g.unit()).collect();
    pack(&Value::map([
        ("observation/exterior_image_1_left", frame(g)),
        ("observation/wrist_image_left", frame(g)),
        (
            "observation/joint_position",
            Value::Array(Array::from_f32(vec![7], &joints)),
        ),
        (
            "observation/gripper_position",
            Value::Array(Array::from_f32(vec![1], &[0.5])),
        ),
        ("prompt", Value::str("open the drawer")),
    ]))
}

/// One call: the reply's bytes, or the text the server sent instead.
async fn infer(ws: &mut Ws, msg: Vec<u8>) -> Result<Vec<u8>, String> {
    ws.send(Message::binary(msg))
        .await
        .map_err(|e| format!("send: {e}"))?;
    loop {
        match ws.next().await {
            Some(Ok(Message::Binary(b))) => return Ok(b.to_vec()),
            Some(Ok(Message::Text(t))) => return Err(t.to_string()),
            Some(Ok(_)) => continue,
            other => return Err(format!("no reply: {other:?}")),
        }
    }
}

/// A script's calls over one connection.
/// A script's replies, their batches and the connection's index.
struct Ran {
    got: Vec<Got>,
    batches: Vec<u64>,
    connection: u64,
}

async fn run_script(addr: SocketAddr, key: Option<&str>, msgs: Vec<Vec<u8>>) -> Ran {
    let mut ws = connect(addr, key).await.expect("connect");
    let mut ran = Ran {
        got: Vec::new(),
        batches: Vec::new(),
        connection: 0,
    };
    for m in msgs {
        let reply = infer(&mut ws, m)
            .await
            .unwrap_or_else(|e| panic!("a good call failed: {e}"));
        let (g, b, c) = parse_reply(&reply);
        ran.got.push(g);
        ran.batches.push(b);
        ran.connection = c;
    }
    let _ = ws.close(None).await;
    // Read to the end, so the server has seen the close (and the episode's
    // record is on its way) when this returns.
    while let Some(Ok(_)) = ws.next().await {}
    ran
}

/// After a text frame: the close frame, code 1011.
async fn expect_close_1011(ws: &mut Ws, what: &str) {
    loop {
        match ws.next().await {
            Some(Ok(Message::Close(Some(f)))) => {
                assert_eq!(f.code, CloseCode::Error, "{what}: close code");
                // Read on, so the client answers the close and the server
                // sees the connection end.
                while let Some(Ok(_)) = ws.next().await {}
                return;
            }
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("{what}: expected close 1011, got {other:?}"),
        }
    }
}

#[test]
fn eight_clients_each_get_their_own_episode() {
    let _turn = turn();
    for (name, gpu) in backends() {
        let scripts = eight_scripts();
        let addr = libero_server(&name, &gpu);
        let rt = runtime();
        let results = rt.block_on(async {
            let tasks: Vec<_> = scripts
                .iter()
                .cloned()
                .map(|s| tokio::spawn(run_script(addr, Some(KEY), s)))
                .collect();
            let mut out = Vec::new();
            for t in tasks {
                out.push(t.await.expect("client task"));
            }
            out
        });
        let a = alone(&name, &gpu);
        let mut max_batch = 0;
        for (c, (ran, script)) in results.iter().zip(&scripts).enumerate() {
            let want = expected(a, ran.connection, script);
            assert_eq!(
                ran.got, want,
                "{name}: client {c}'s replies differ from stepping it alone"
            );
            assert_eq!(
                ran.got[0].shape,
                vec![8, 7],
                "{name}: LIBERO actions are [H, 7]"
            );
            max_batch = max_batch.max(*ran.batches.iter().max().unwrap());
            // The kinds and resets show the episode rules were exercised.
            assert!(
                want.iter().any(|g| g.kind == "fast") && want[6].new_episode && want[4].new_episode
            );
            let ts: Vec<(u64, &str)> = want[..4].iter().map(|g| (g.t, g.kind.as_str())).collect();
            assert_eq!(ts, [(0, "slow"), (5, "fast"), (8, "fast"), (17, "slow")]);
        }
        // Two episodes of one connection draw different noise: the calls
        // at the same t of its episodes 1 and 2 (same prompt text) differ.
        let ep = |g: &Vec<Got>, n: u64| g.iter().find(|x| x.episode == n).cloned().unwrap();
        assert_ne!(
            ep(&results[0].got, 1).actions,
            ep(&results[0].got, 2).actions
        );
        replays_match(&name, a, &results);
        assert!(
            max_batch > 1,
            "{name}: 8 concurrent clients never shared a submission"
        );
        eprintln!(
            "{name}: 8 clients × 8 calls equal stepping each alone (largest batch {max_batch})"
        );
    }
}

/// A reply's `d2vla.rtc`: (d, e, where d came from), `None` when the call
/// ran the plain solve.
fn rtc_of(bytes: &[u8]) -> Option<(u64, u64, String)> {
    let mp = rmpv::decode::read_value(&mut &bytes[..]).expect("reply is msgpack");
    let info = field(&mp, "d2vla");
    let rtc = info
        .as_map()?
        .iter()
        .find(|(k, _)| k.as_str() == Some("rtc"))
        .map(|(_, v)| v)?;
    Some((
        field(rtc, "d").as_u64().unwrap(),
        field(rtc, "e").as_u64().unwrap(),
        field(rtc, "delay_from").as_str().unwrap().to_string(),
    ))
}

/// An observation's d2vla extras.
type Extras = Vec<(&'static str, Value)>;
/// The `d2vla.rtc` a reply must have: (d, e, where d came from).
type RtcWant = Option<(u64, u64, &'static str)>;
/// A record's episode, its calls in the script, its `rtc_delay` and `rtc_prefix_end`.
type RecordKeys = (u64, std::ops::Range<usize>, &'static [i32], &'static [i32]);

/// `--rtc`: a server guides each robot's chunk toward its last one, aligned
/// by `executed`, `e = H − executed`, `d` from `rtc_delay`, else the
/// measured latency × `--control-hz` (capped at e); the first call of an
/// episode has no prefix; the reply says d and e; the recorded episodes
/// carry the RTC keys and replay to the served actions bit for bit. Its
/// own server (the schedule and β at their defaults, so the shared engine
/// replays its records), on the backend's one device.
#[test]
fn rtc_guides_each_chunk_toward_the_last_and_replays() {
    let _turn = turn();
    for (name, gpu) in backends() {
        let mut cfg = config(&gpu, PolicyPreset::Libero);
        let records = temp_dir(&format!("rtc-{name}"));
        cfg.record = Some(records.clone());
        // 10 kHz: any measured latency is more actions than the prefix holds.
        cfg.rtc = Some(d2vla::serve::RtcServe {
            control_hz: Some(1e4),
            ..Default::default()
        });
        let server = Server::start(cfg).expect("the RTC server starts");
        let mut g = Gen(77);
        let mut msg = |extra: Vec<(&str, Value)>| pack(&libero(&mut g, "rtc task", extra));
        // (extras, the d, e and source the reply must say); H = 8, E = 5.
        let calls: Vec<(Extras, RtcWant)> = vec![
            (vec![], None),
            (
                vec![("executed", Value::Int(3)), ("rtc_delay", Value::Int(2))],
                Some((2, 5, "rtc_delay")),
            ),
            (vec![], Some((3, 3, "latency"))),
            (vec![("executed", Value::Int(9))], Some((0, 0, "latency"))),
            (vec![("reset", Value::Bool(true))], None),
            (
                vec![("executed", Value::Int(1)), ("rtc_delay", Value::Int(8))],
                Some((8, 7, "rtc_delay")),
            ),
        ];
        let script: Vec<Vec<u8>> = calls.iter().map(|(x, _)| msg(x.clone())).collect();
        let rt = runtime();
        let (got, meta) = rt.block_on(async {
            let (mut ws, meta) = connect_with_meta(server.addr(), None)
                .await
                .expect("connect");
            let mut got = Vec::new();
            for (m, (_, want)) in script.iter().zip(&calls) {
                let reply = infer(&mut ws, m.clone()).await.expect("an RTC call");
                let rtc = rtc_of(&reply);
                let want = want.map(|(d, e, f)| (d, e, f.to_string()));
                assert_eq!(rtc, want, "{name}: call {} d, e", got.len());
                got.push(parse_reply(&reply).0);
            }
            let _ = ws.close(None).await;
            while let Some(Ok(_)) = ws.next().await {}
            (got, meta)
        });
        let d = field(&meta, "d2vla");
        assert_eq!(field(d, "rtc").as_bool(), Some(true), "{meta}");
        assert_eq!(field(d, "rtc_schedule").as_str(), Some("exp"), "{meta}");
        assert_eq!(field(d, "control_hz").as_f64(), Some(1e4), "{meta}");
        let a = alone(&name, &gpu);
        // The plain solve of the same calls: equal where nothing guided the
        // call (an episode's first), different where the prefix did.
        let plain = expected(a, 0, &script);
        assert_eq!(
            got[0], plain[0],
            "{name}: the first call is the plain solve"
        );
        assert_eq!(got[4], plain[4], "{name}: a reset episode has no prefix");
        assert_ne!(
            got[1].actions, plain[1].actions,
            "{name}: call 1 was guided"
        );
        let episodes: [RecordKeys; 2] = [
            (0, 0..4, &[-1, 2, 3, 0], &[0, 5, 3, 0]),
            (1, 4..6, &[-1, 8], &[0, 7]),
        ];
        for (n, range, delays, ends) in episodes {
            let path = record_of(&name, &records, 0, n);
            let file = EpisodeFile::read(&path).expect("the record reads");
            let rtc = file.rtc.as_ref().expect("the record has the RTC keys");
            assert_eq!(
                (&rtc.delay[..], &rtc.prefix_end[..]),
                (delays, ends),
                "{name}: episode {n}"
            );
            let served: Vec<&Got> = got[range].iter().collect();
            replay_matches(&name, a, &path, &served);
        }
        // `serve --offline --rtc` answers the same calls the same, given
        // the delays the server measured (offline has no latency).
        let mut g = Gen(77);
        let delays = [None, None, Some(3), Some(0), None, None];
        let script: Vec<Vec<u8>> = calls
            .iter()
            .zip(delays)
            .map(|((x, _), d)| {
                let mut x = x.clone();
                x.extend(d.map(|d| ("rtc_delay", Value::Int(d))));
                pack(&libero(&mut g, "rtc task", x))
            })
            .collect();
        let rtc = d2vla::serve::RtcServe::default();
        let replies =
            offline(&a.engine, &a.robot, (SEED, 0), Some(&rtc), &script).expect("offline");
        for (i, (r, (_, want))) in replies.iter().zip(&calls).enumerate() {
            let bits: Vec<u32> = r.actions.iter().map(|a| a.to_bits()).collect();
            assert_eq!(bits, got[i].actions, "{name}: offline --rtc call {i}");
            let de = r.info.rtc.map(|u| (u.delay as u64, u.end as u64));
            assert_eq!(
                de,
                want.map(|(d, e, _)| (d, e)),
                "{name}: offline --rtc call {i} d, e"
            );
        }
        server.stop();
        eprintln!("{name}: --rtc: d and e as asked, guided calls differ from the plain solve, both records replay bit for bit, offline gives the same");
    }
}

/// A connection that sends `msg` and must get a text frame containing
/// `want`, then close 1011.
async fn bad_call(addr: SocketAddr, key: Option<&str>, msg: Message, want: &str) {
    let mut ws = connect(addr, key).await.expect("connect");
    // A message larger than the socket buffers may fail to send once the
    // server has refused it; the error frames still arrive.
    let _ = ws.send(msg).await;
    let text = loop {
        match ws.next().await {
            Some(Ok(Message::Text(t))) => break t.to_string(),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("expected a text frame naming `{want}`, got {other:?}"),
        }
    };
    assert!(
        text.contains(want),
        "the error `{text}` does not say `{want}`"
    );
    assert!(
        !text.contains("panicked") && !text.contains("src/"),
        "no traces: {text}"
    );
    expect_close_1011(&mut ws, want).await;
    eprintln!("  client sees: {text}");
}

#[test]
fn bad_input_ends_only_its_connection() {
    let _turn = turn();
    for (name, gpu) in backends() {
        let key = Some(KEY);
        let scripts = good_scripts();
        let addr = libero_server(&name, &gpu);
        let a = alone(&name, &gpu);
        let rt = runtime();
        rt.block_on(async {
            let good: Vec<_> = scripts
                .iter()
                .cloned()
                .map(|s| tokio::spawn(async move { run_script(addr, key, s).await }))
                .collect();
            let mut g = Gen(7);
            let ok = libero(&mut g, "pick", vec![]);
            let with = |key: &str, v: Value| {
                let mut o = ok.clone();
                if let Value::Map(m) = &mut o {
                    m.insert(key.to_string(), v);
                }
                Message::binary(pack(&o))
            };
            let without = |key: &str| {
                let mut o = ok.clone();
                if let Value::Map(m) = &mut o {
                    m.remove(key);
                }
                Message::binary(pack(&o))
            };
            let cases: Vec<(&str, Message, &str)> = vec![
                (
                    "malformed msgpack",
                    Message::binary(vec![0x85, 0xa3, b'a']),
                    "not valid msgpack",
                ),
                (
                    "not a map",
                    Message::binary(pack(&Value::Int(3))),
                    "is a msgpack map",
                ),
                (
                    "complex dtype",
                    with(
                        "observation/state",
                        Value::Array(Array::new("<c8", vec![8], vec![0; 64])),
                    ),
                    "is complex",
                ),
                (
                    "int32 image",
                    with(
                        "observation/image",
                        Value::Array(Array::new("<i4", vec![4, 4, 3], vec![0; 192])),
                    ),
                    "neither uint8 nor float",
                ),
                (
                    "short state",
                    with(
                        "observation/state",
                        Value::Array(Array::from_f32(vec![7], &[0.0; 7])),
                    ),
                    "expected 8 values, got 7",
                ),
                (
                    "2-D image",
                    with(
                        "observation/image",
                        Value::Array(Array::from_u8(vec![8, 8], &[0; 64])),
                    ),
                    "is not HWC or CHW",
                ),
                (
                    "data short of its shape",
                    with(
                        "observation/state",
                        Value::Array(Array::new("<f4", vec![8], vec![0; 30])),
                    ),
                    "30 bytes of data",
                ),
                (
                    "NaN state",
                    with(
                        "observation/state",
                        Value::Array(Array::from_f32(vec![8], &[f32::NAN; 8])),
                    ),
                    "not finite",
                ),
                (
                    "NaN noise",
                    with(
                        "noise",
                        Value::Array(Array::from_f32(vec![8, 32], &[f32::NAN; 256])),
                    ),
                    "not finite",
                ),
                (
                    "noise of the wrong shape",
                    with(
                        "noise",
                        Value::Array(Array::from_f32(vec![8, 7], &[0.0; 56])),
                    ),
                    "must be a float array [8, 32]",
                ),
                (
                    "reset not a bool",
                    with("reset", Value::str("yes")),
                    "must be true or false",
                ),
                (
                    "missing key",
                    without("observation/wrist_image"),
                    "no key `observation/wrist_image`",
                ),
                (
                    "oversized frame",
                    Message::binary(vec![0u8; 2 << 20]),
                    "over the 1048576-byte limit",
                ),
                ("text frame", Message::text("hello"), "got a text frame"),
                (
                    "executed 0",
                    with("executed", Value::Int(0)),
                    "`executed` must be an integer of at least 1",
                ),
                (
                    "executed not an integer",
                    with("executed", Value::Float(2.5)),
                    "`executed` must be an integer of at least 1 (the actions of the previous chunk the robot executed), got 2.5",
                ),
                (
                    "rtc_delay past the horizon",
                    with("rtc_delay", Value::Int(9)),
                    "`rtc_delay` must be an integer in 0..=8 (the actions the robot executes while this call runs; H = 8), got 9",
                ),
                (
                    "rtc_delay negative",
                    with("rtc_delay", Value::Int(-1)),
                    "`rtc_delay` must be an integer in 0..=8",
                ),
                (
                    "rtc_delay not an integer",
                    with("rtc_delay", Value::Float(1.5)),
                    "`rtc_delay` must be an integer in 0..=8 (the actions the robot executes while this call runs; H = 8), got 1.5",
                ),
            ];
            for (what, msg, want) in cases {
                eprintln!("{name}: {what}");
                bad_call(addr, key, msg, want).await;
            }
            // A wrong or missing key is refused at the handshake.
            for k in [Some("wrong"), None] {
                match connect(addr, k).await {
                    Err(WsError::Http(r)) => {
                        assert_eq!(r.status(), 401);
                        let body =
                            String::from_utf8_lossy(r.body().as_deref().unwrap_or(&[])).to_string();
                        assert!(body.contains("API key"), "{body}");
                        eprintln!("{name}: API key {k:?}: HTTP 401 `{}`", body.trim());
                    }
                    other => panic!("API key {k:?} was not refused: {:?}", other.map(|_| ())),
                }
            }
            // A client killed in mid-call: its call is queued or running
            // when the socket goes.
            for _ in 0..3 {
                let mut ws = connect(addr, key).await.expect("connect");
                ws.send(Message::binary(pack(&ok))).await.unwrap();
                drop(ws);
            }
            // The server still serves: a fresh client's first call, and one
            // without a prompt (the server's --default-prompt).
            let mut ws = connect(addr, key).await.expect("connect after the faults");
            infer(&mut ws, pack(&ok))
                .await
                .expect("a call after the faults");
            let no_prompt = {
                let mut o = ok.clone();
                if let Value::Map(m) = &mut o {
                    m.remove("prompt");
                }
                pack(&o)
            };
            let reply = infer(&mut ws, no_prompt)
                .await
                .expect("a call without a prompt, with the default prompt");
            let (got, _, _) = parse_reply(&reply);
            assert!(got.new_episode, "the default prompt is another task text");
            for (c, (t, script)) in good.into_iter().zip(&scripts).enumerate() {
                let ran = t.await.expect("good client");
                let want = expected(a, ran.connection, script);
                assert_eq!(ran.got, want, "{name}: good client {c}'s results changed");
            }
        });
    }
}

/// A server's readiness, bounds and stop: the port is bound before the
/// engine loads (a second server on it fails at once), `/healthz` says
/// `loading` (503) and a client that connects meanwhile is served the
/// metadata (the `d2vla` map) when ready; the connection and idle bounds
/// refuse with their reasons; the stop closes a connection with 1001 and
/// writes its open episode's record.
#[test]
fn readiness_bounds_and_stop() {
    let _turn = turn();
    for (name, gpu) in backends() {
        let mut cfg = config(&gpu, PolicyPreset::Droid);
        cfg.limits.max_connections = 1;
        cfg.limits.idle_timeout = Some(Duration::from_millis(1500));
        let records = temp_dir(&format!("stop-{name}"));
        cfg.record = Some(records.clone());
        let bound = std::time::Instant::now();
        let server = Server::bind(cfg.clone(), false).expect("binds");
        let addr = server.addr();
        let mut twin = cfg.clone();
        twin.addr = addr;
        let e = Server::bind(twin, false)
            .err()
            .expect("a used port is an error");
        assert!(e.to_string().contains("cannot listen"), "{e}");
        let refused_s = bound.elapsed().as_secs_f64();
        assert!(refused_s < 5.0, "the used port took {refused_s} s to fail");
        let rt = runtime();
        let (health, early) = rt.block_on(async {
            let asked = bound.elapsed().as_secs_f64();
            let health = healthz(addr).await;
            let early = tokio::spawn(async move {
                let at = bound.elapsed().as_secs_f64();
                (at, connect_with_meta(addr, None).await)
            });
            ((asked, health), early)
        });
        let loaded = server.ready().expect("loads");
        let ((asked, (status, body)), load_s) = (health, loaded.load_s);
        eprintln!("{name}: used port refused in {refused_s:.2} s; /healthz at {asked:.2} s: {status} {}; loaded in {load_s:.2} s", body.trim());
        if asked + 0.2 < load_s {
            assert_eq!(status, 503, "{body}");
            assert!(body.contains(r#""status":"loading""#), "{body}");
        }
        rt.block_on(async {
            let (at, conn) = early.await.unwrap();
            let (mut first, meta) = conn.expect("the early client is served");
            eprintln!("{name}: a client that connected at {at:.2} s got the metadata");
            let d = field(&meta, "d2vla");
            for (k, want) in [
                ("action_horizon", 8),
                ("robot_action_dim", 8),
                ("execute", 8),
                ("seed", SEED),
            ] {
                assert_eq!(field(d, k).as_u64(), Some(want), "metadata {k}: {meta}");
            }
            assert_eq!(field(d, "policy").as_str(), Some("droid"));
            assert_eq!(healthz(addr).await, (200, "OK\n".to_string()));
            match connect(addr, None).await {
                Err(WsError::Http(r)) => {
                    assert_eq!(r.status(), 503);
                    let body =
                        String::from_utf8_lossy(r.body().as_deref().unwrap_or(&[])).to_string();
                    assert!(body.contains("--max-connections"), "{body}");
                    eprintln!(
                        "{name}: over the connection bound: HTTP 503 `{}`",
                        body.trim()
                    );
                }
                other => panic!(
                    "a second connection was not refused: {:?}",
                    other.map(|_| ())
                ),
            }
            // Idle: no call for the timeout closes the connection, saying so.
            match first.next().await {
                Some(Ok(Message::Text(t))) => {
                    assert!(t.contains("--idle-timeout"), "{t}");
                    eprintln!("{name}: idle: `{t}`");
                }
                other => panic!("expected the idle message, got {other:?}"),
            }
            expect_close_1011(&mut first, "idle").await;
            // Its slot is free again.
            tokio::time::sleep(Duration::from_millis(200)).await;
            let mut ws = connect(addr, None)
                .await
                .expect("a connection after the idle one closed");
            let mut g = Gen(3);
            infer(&mut ws, droid(&mut g)).await.expect("a DROID call");
            // The stop: the open connection is closed as going away.
            let stopper = std::thread::spawn(move || server.stop());
            match ws.next().await {
                Some(Ok(Message::Close(Some(f)))) => assert_eq!(f.code, CloseCode::Away),
                other => panic!("expected close 1001 at the stop, got {other:?}"),
            }
            while let Some(Ok(_)) = ws.next().await {}
            tokio::task::spawn_blocking(move || stopper.join().unwrap())
                .await
                .unwrap();
        });
        // The stop returned after writing the open episode's record.
        let files: Vec<_> = std::fs::read_dir(&records)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        assert!(
            files.len() == 1 && files[0].ends_with("-conn1-ep0.safetensors"),
            "{name}: records after the stop: {files:?}"
        );
        let file = EpisodeFile::read(records.join(&files[0])).unwrap();
        assert_eq!(file.calls, 1);
    }
}

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

/// The shared server's memory over 4 clients × 100 calls (the long form:
/// [`soak_keeps_memory_flat_long`]).
#[test]
fn soak_keeps_memory_flat() {
    let _turn = turn();
    soak(100);
}

/// The soak's long form, 4 clients × 500 calls (`D2VLA_SOAK_CALLS` sets
/// the calls); `--ignored`, run by CI.
#[test]
#[ignore = "the soak's long form (minutes): cargo test --test serve -- --ignored"]
fn soak_keeps_memory_flat_long() {
    let _turn = turn();
    let calls: usize = std::env::var("D2VLA_SOAK_CALLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(500);
    soak(calls);
}

/// 4 clients of the first backend's shared server make `calls` calls each
/// (a new observation every call, a new episode every 40); the process's
/// RSS after the warmup and at the end differ by under 16 MiB.
fn soak(calls: usize) {
    let (name, gpu) = backends().remove(0);
    let addr = libero_server(&name, &gpu);
    let rt = runtime();
    let (warm, end) = rt.block_on(async {
        let warmup = 20.min(calls / 5);
        let barrier = std::sync::Arc::new(tokio::sync::Barrier::new(5));
        let tasks: Vec<_> = (0..4)
            .map(|c| {
                let barrier = barrier.clone();
                tokio::spawn(async move {
                    let mut ws = connect(addr, Some(KEY)).await.expect("connect");
                    let mut g = Gen(50 + c);
                    for i in 0..calls {
                        if i == warmup {
                            barrier.wait().await;
                        }
                        // Every call a new observation; an episode per 40 calls.
                        let extra = if i % 40 == 39 {
                            vec![("reset", Value::Bool(true))]
                        } else {
                            vec![]
                        };
                        let msg = pack(&libero(&mut g, "soak", extra));
                        let reply = infer(&mut ws, msg)
                            .await
                            .unwrap_or_else(|e| panic!("soak call {i}: {e}"));
                        let _ = parse_reply(&reply);
                    }
                })
            })
            .collect();
        barrier.wait().await;
        let warm = rss_kib();
        for t in tasks {
            t.await.expect("soak client");
        }
        (warm, rss_kib())
    });
    let grew = end as i64 - warm as i64;
    eprintln!("{name}: soak 4 × {calls} calls: RSS {warm} KiB after the warmup, {end} KiB at the end ({grew:+} KiB)");
    assert!(
        grew < 16 * 1024,
        "the server's memory grew by {grew} KiB over the soak"
    );
}
