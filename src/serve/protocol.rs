//! openpi's wire format (OPENPI.md §4): msgpack maps whose numpy arrays
//! and scalars are msgpack-numpy maps (`openpi_client/msgpack_numpy.py`).
//!
//! Decoding is lenient where Python's msgpack is (a marker key may come as
//! `bin`, as openpi's packer writes it, or as `str`, as other packers do) and
//! strict where a robot would be hurt by guessing: object, void, complex and
//! datetime dtypes, a data length that does not match the shape, a key that
//! is not a string, trailing bytes and extension types are refused with a
//! message naming the key. Encoding is byte-for-byte what openpi's packer
//! writes: every key of an array map as `bin`, the dtype as `str`.

use std::collections::BTreeMap;

use rmpv::Value as Mp;

use crate::engine::value::DType;
use crate::engine::{Array, Value};

use super::ServeError;

/// Nesting deeper than this is not an observation (and would cost stack).
const MAX_DEPTH: usize = 32;

/// Reads of the decoder's input at most (every msgpack value takes one or
/// a few): an observation has tens of values (its arrays' bytes are one
/// `bin` each), while a message of a million one-byte values would decode
/// into tens of bytes of tree per byte. Bounding the values bounds the
/// memory a message can take to its bytes and a few MiB.
pub const MAX_VALUE_READS: usize = 1 << 16;

/// The message as a reader that refuses to be read more than
/// [`MAX_VALUE_READS`] times.
struct Bounded<'a> {
    rest: &'a [u8],
    reads: usize,
}

impl std::io::Read for Bounded<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.reads += 1;
        if self.reads > MAX_VALUE_READS {
            return Err(std::io::Error::other(TOO_MANY));
        }
        self.rest.read(buf)
    }
}

const TOO_MANY: &str = "too many msgpack values";

fn bad(m: impl Into<String>) -> ServeError {
    ServeError::Protocol(m.into())
}

/// One client message: the observation for the policy and d2vla's
/// extensions, taken out of it.
#[derive(Clone, Debug)]
pub struct Request {
    /// The observation map without `reset`, `noise`, `executed` and
    /// `rtc_delay`.
    pub obs: Value,
    /// `"reset": true`: this call starts a new episode.
    pub reset: bool,
    /// `"noise"` `[H, D]`: the flow's `X₀` for this call instead of the
    /// episode's generator.
    pub noise: Option<Vec<f32>>,
    /// `"executed"`: environment steps since the previous call (the
    /// previous chunk's actions the robot executed; default `E`).
    pub executed: Option<usize>,
    /// `"rtc_delay"` (`0..=H`): the actions the robot executes while this
    /// call runs, for real-time chunking (`--rtc`; ignored without it).
    pub rtc_delay: Option<usize>,
}

/// A message → [`Request`]; `horizon` × `dim` is the noise's shape.
pub fn decode_request(bytes: &[u8], horizon: usize, dim: usize) -> Result<Request, ServeError> {
    let mut obs = decode(bytes)?;
    let Value::Map(map) = &mut obs else {
        return Err(bad(format!(
            "an observation is a msgpack map of names to values, got {}",
            obs.kind()
        )));
    };
    let reset = match map.remove("reset") {
        None => false,
        Some(Value::Bool(b)) => b,
        Some(other) => {
            return Err(bad(format!(
                "observation key `reset` must be true or false, got {}",
                other.kind()
            )))
        }
    };
    let noise = match map.remove("noise") {
        None => None,
        Some(v) => Some(noise(&v, horizon, dim)?),
    };
    let executed = match map.remove("executed") {
        None => None,
        Some(Value::Int(k)) if k >= 1 => Some(k as usize),
        Some(other) => {
            return Err(ServeError::Input(format!(
                "observation key `executed` must be an integer of at least 1 (the actions of the previous chunk the robot executed), got {}",
                shown(&other)
            )));
        }
    };
    let rtc_delay = match map.remove("rtc_delay") {
        None => None,
        Some(Value::Int(d)) if (0..=horizon as i64).contains(&d) => Some(d as usize),
        Some(other) => {
            return Err(ServeError::Input(format!(
                "observation key `rtc_delay` must be an integer in 0..={horizon} (the actions the robot executes while this call runs; H = {horizon}), got {}",
                shown(&other)
            )));
        }
    };
    Ok(Request {
        obs,
        reset,
        noise,
        executed,
        rtc_delay,
    })
}

/// A value for an error message: a number as it is, else its kind.
fn shown(v: &Value) -> String {
    match v {
        Value::Int(k) => k.to_string(),
        Value::Float(f) => f.to_string(),
        v => v.kind().to_string(),
    }
}

/// `"noise"`: a float array `[H, D]` of finite values, as f32.
fn noise(v: &Value, horizon: usize, dim: usize) -> Result<Vec<f32>, ServeError> {
    let want = || format!("observation key `noise` must be a float array [{horizon}, {dim}]");
    let Value::Array(a) = v else {
        return Err(bad(format!("{}, got {}", want(), v.kind())));
    };
    let dtype = a.checked_dtype("noise").map_err(|e| bad(e.to_string()))?;
    if !dtype.is_float() {
        return Err(bad(format!("{}, got dtype {}", want(), a.dtype)));
    }
    if a.shape != [horizon, dim] {
        return Err(bad(format!("{}, got shape {:?}", want(), a.shape)));
    }
    let (_, values) = v.numbers("noise").map_err(|e| bad(e.to_string()))?;
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        return Err(bad(format!(
            "observation key `noise`: value {i} is not finite ({})",
            values[i]
        )));
    }
    Ok(values.into_iter().map(|x| x as f32).collect())
}

/// msgpack-numpy bytes → [`Value`].
pub fn decode(bytes: &[u8]) -> Result<Value, ServeError> {
    let mut rd = Bounded {
        rest: bytes,
        reads: 0,
    };
    let mp = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH).map_err(|e| {
        if rd.reads > MAX_VALUE_READS {
            bad(format!(
                "the message holds {TOO_MANY} (a limit of about {MAX_VALUE_READS}): send numbers as numpy arrays, not lists"
            ))
        } else {
            bad(format!("the message is not valid msgpack ({e})"))
        }
    })?;
    if !rd.rest.is_empty() {
        return Err(bad(format!(
            "the message is not valid msgpack ({} bytes after its first value)",
            rd.rest.len()
        )));
    }
    from_mp(mp, "")
}

/// The path of a key for messages: `observation/state`, `images/cam_high`.
fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}/{key}")
    }
}

/// A name for messages: the whole message or a key.
fn what(path: &str) -> String {
    if path.is_empty() {
        "the message".into()
    } else {
        format!("observation key `{path}`")
    }
}

/// A map key (or a dtype string): msgpack `str`, or `bin` holding UTF-8.
fn text(v: Mp, path: &str) -> Result<String, ServeError> {
    match v {
        Mp::String(s) => s
            .into_str()
            .ok_or_else(|| bad(format!("{}: a key is not UTF-8", what(path)))),
        Mp::Binary(b) => {
            String::from_utf8(b).map_err(|_| bad(format!("{}: a key is not UTF-8", what(path))))
        }
        other => Err(bad(format!(
            "{}: keys must be strings, got {}",
            what(path),
            mp_kind(&other)
        ))),
    }
}

fn mp_kind(v: &Mp) -> &'static str {
    match v {
        Mp::Nil => "nil",
        Mp::Boolean(_) => "a bool",
        Mp::Integer(_) => "an integer",
        Mp::F32(_) | Mp::F64(_) => "a float",
        Mp::String(_) => "a string",
        Mp::Binary(_) => "bytes",
        Mp::Array(_) => "a list",
        Mp::Map(_) => "a map",
        Mp::Ext(..) => "an extension type",
    }
}

fn from_mp(v: Mp, path: &str) -> Result<Value, ServeError> {
    Ok(match v {
        Mp::Nil => Value::Nil,
        Mp::Boolean(b) => Value::Bool(b),
        Mp::Integer(i) => Value::Int(
            i.as_i64()
                .ok_or_else(|| bad(format!("{}: integer {i} is out of range", what(path))))?,
        ),
        Mp::F32(f) => Value::Float(f as f64),
        Mp::F64(f) => Value::Float(f),
        Mp::String(s) => Value::Str(
            s.into_str()
                .ok_or_else(|| bad(format!("{}: a string is not UTF-8", what(path))))?,
        ),
        Mp::Binary(b) => Value::Bytes(b),
        Mp::Array(items) => Value::List(
            items
                .into_iter()
                .map(|x| from_mp(x, path))
                .collect::<Result<_, _>>()?,
        ),
        Mp::Map(entries) => {
            let mut map = BTreeMap::new();
            for (k, v) in entries {
                let k = text(k, path)?;
                map.insert(k, v);
            }
            if map.contains_key("__ndarray__") {
                return ndarray(map, path).map(Value::Array);
            }
            if map.contains_key("__npgeneric__") {
                return npgeneric(map, path);
            }
            let mut out = BTreeMap::new();
            for (k, v) in map {
                let value = from_mp(v, &join(path, &k))?;
                out.insert(k, value);
            }
            Value::Map(out)
        }
        Mp::Ext(ty, _) => {
            return Err(bad(format!(
                "{}: msgpack extension type {ty} is not part of the protocol",
                what(path)
            )))
        }
    })
}

/// The dtype entry: a numpy dtype string d2vla reads (refused kinds named).
fn dtype(map: &mut BTreeMap<String, Mp>, path: &str) -> Result<(String, DType), ServeError> {
    let s = text(
        map.remove("dtype")
            .ok_or_else(|| bad(format!("{}: a numpy value without `dtype`", what(path))))?,
        path,
    )?;
    let parsed = DType::parse(&s).map_err(|m| bad(format!("{}: {m}", what(path))))?;
    Ok((s, parsed))
}

/// `{"__ndarray__": true, "data", "dtype", "shape"}` → [`Array`], its byte
/// count checked against the shape.
fn ndarray(mut map: BTreeMap<String, Mp>, path: &str) -> Result<Array, ServeError> {
    let (dtype_str, dtype) = dtype(&mut map, path)?;
    let data = match map.remove("data") {
        Some(Mp::Binary(b)) => b,
        Some(other) => {
            return Err(bad(format!(
                "{}: array data must be bytes, got {}",
                what(path),
                mp_kind(&other)
            )))
        }
        None => return Err(bad(format!("{}: an array without `data`", what(path)))),
    };
    let shape = match map.remove("shape") {
        Some(Mp::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| {
                bad(format!(
                    "{}: shape must be non-negative integers",
                    what(path)
                ))
            })?,
        Some(other) => {
            return Err(bad(format!(
                "{}: shape must be a list of integers, got {}",
                what(path),
                mp_kind(&other)
            )))
        }
        None => return Err(bad(format!("{}: an array without `shape`", what(path)))),
    };
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if count.and_then(|n| n.checked_mul(dtype.item_size())) != Some(data.len()) {
        return Err(bad(format!(
            "{}: {} bytes of data for shape {shape:?} of dtype {dtype_str}",
            what(path),
            data.len()
        )));
    }
    Ok(Array::new(&dtype_str, shape, data))
}

/// `{"__npgeneric__": true, "data", "dtype"}` → the plain value (a numpy
/// scalar reads as its Python value, as [`Value`] documents).
fn npgeneric(mut map: BTreeMap<String, Mp>, path: &str) -> Result<Value, ServeError> {
    dtype(&mut map, path)?;
    match map.remove("data") {
        Some(v @ (Mp::Boolean(_) | Mp::Integer(_) | Mp::F32(_) | Mp::F64(_))) => from_mp(v, path),
        Some(v @ (Mp::String(_) | Mp::Binary(_))) => from_mp(v, path),
        Some(other) => Err(bad(format!(
            "{}: a numpy scalar holding {}",
            what(path),
            mp_kind(&other)
        ))),
        None => Err(bad(format!(
            "{}: a numpy scalar without `data`",
            what(path)
        ))),
    }
}

/// A [`Value`] as msgpack-numpy, as openpi's packer writes it.
pub fn to_mp(v: &Value) -> Mp {
    match v {
        Value::Nil => Mp::Nil,
        Value::Bool(b) => Mp::Boolean(*b),
        Value::Int(i) => Mp::from(*i),
        Value::Float(f) => Mp::F64(*f),
        Value::Str(s) => Mp::from(s.as_str()),
        Value::Bytes(b) => Mp::Binary(b.clone()),
        Value::Array(a) => ndarray_mp(&a.dtype, &a.shape, a.data.clone()),
        Value::List(items) => Mp::Array(items.iter().map(to_mp).collect()),
        Value::Map(m) => Mp::Map(
            m.iter()
                .map(|(k, v)| (Mp::from(k.as_str()), to_mp(v)))
                .collect(),
        ),
    }
}

/// `pack_array` of an ndarray: every key `bin`, the dtype `str`.
fn ndarray_mp(dtype: &str, shape: &[usize], data: Vec<u8>) -> Mp {
    Mp::Map(vec![
        (Mp::Binary(b"__ndarray__".to_vec()), Mp::Boolean(true)),
        (Mp::Binary(b"data".to_vec()), Mp::Binary(data)),
        (Mp::Binary(b"dtype".to_vec()), Mp::from(dtype)),
        (
            Mp::Binary(b"shape".to_vec()),
            Mp::Array(shape.iter().map(|&d| Mp::from(d as u64)).collect()),
        ),
    ])
}

/// Encodes a msgpack value.
pub fn encode(v: &Mp) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// What one call answers, before encoding.
#[derive(Clone, Debug, PartialEq)]
pub struct Reply {
    /// `[horizon, dims]`, robot units.
    pub actions: Vec<f32>,
    /// `[H, D]`, model space (normalized, padded): what an episode file's
    /// replay gives (not sent).
    pub model_actions: Vec<f32>,
    pub horizon: usize,
    pub dims: usize,
    /// The engine's time for the call (its batch's submission, readback
    /// included): openpi's `policy_timing.infer_ms` (the model's time).
    pub policy_ms: f64,
    /// Time the call waited for the GPU (`server_timing.queue_ms`).
    pub queue_ms: f64,
    /// The d2vla map.
    pub info: CallInfo,
}

/// The reply's `d2vla` map.
#[derive(Clone, Debug, PartialEq)]
pub struct CallInfo {
    /// "slow" or "fast".
    pub kind: &'static str,
    /// The environment step of the call.
    pub t: usize,
    /// History tokens each consumer that ran read (`p`, `s` in a slow call,
    /// `f` in a fast one).
    pub history_tokens: Vec<(&'static str, usize)>,
    /// This call started a new episode (connect, `reset`, a new prompt).
    pub new_episode: bool,
    /// Calls stepped in the same submission (this one included).
    pub batch: usize,
    /// The prompt was cut to the checkpoint's instruction slots.
    pub warning: Option<String>,
    /// The connection's index in the server's run (0 for the first), as
    /// the logs name it.
    pub connection: u64,
    /// The episode's index on its connection (0 for the first).
    pub episode: u64,
    /// The prefix a guided call ran with (`--rtc`; `None`: the plain solve).
    pub rtc: Option<RtcUsed>,
}

/// What a guided call's reply says (`d2vla.rtc`): its delay `d`, prefix
/// end `e`, and where `d` came from (`rtc_delay`, `latency`, `default`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RtcUsed {
    pub delay: usize,
    pub end: usize,
    pub delay_from: &'static str,
}

/// The reply map: `actions`, `policy_timing`, `server_timing` (with
/// `prev_total_ms` from the second reply on, as openpi's server, and
/// `queue_ms`) and `d2vla`.
pub fn encode_reply(r: &Reply, server_ms: f64, prev_total_ms: Option<f64>) -> Vec<u8> {
    let data: Vec<u8> = r.actions.iter().flat_map(|a| a.to_le_bytes()).collect();
    let mut server = vec![
        (Mp::from("infer_ms"), Mp::F64(server_ms)),
        (Mp::from("queue_ms"), Mp::F64(r.queue_ms)),
    ];
    if let Some(p) = prev_total_ms {
        server.push((Mp::from("prev_total_ms"), Mp::F64(p)));
    }
    let mut info = vec![
        (Mp::from("kind"), Mp::from(r.info.kind)),
        (Mp::from("t"), Mp::from(r.info.t as u64)),
        (
            Mp::from("history_tokens"),
            Mp::Map(
                r.info
                    .history_tokens
                    .iter()
                    .map(|&(c, n)| (Mp::from(c), Mp::from(n as u64)))
                    .collect(),
            ),
        ),
        (Mp::from("new_episode"), Mp::Boolean(r.info.new_episode)),
        (Mp::from("batch"), Mp::from(r.info.batch as u64)),
        (Mp::from("connection"), Mp::from(r.info.connection)),
        (Mp::from("episode"), Mp::from(r.info.episode)),
    ];
    if let Some(w) = &r.info.warning {
        info.push((Mp::from("warning"), Mp::from(w.as_str())));
    }
    if let Some(u) = &r.info.rtc {
        let rtc = vec![
            (Mp::from("d"), Mp::from(u.delay as u64)),
            (Mp::from("e"), Mp::from(u.end as u64)),
            (Mp::from("delay_from"), Mp::from(u.delay_from)),
        ];
        info.push((Mp::from("rtc"), Mp::Map(rtc)));
    }
    encode(&Mp::Map(vec![
        (
            Mp::from("actions"),
            ndarray_mp("<f4", &[r.horizon, r.dims], data),
        ),
        (
            Mp::from("policy_timing"),
            Mp::Map(vec![(Mp::from("infer_ms"), Mp::F64(r.policy_ms))]),
        ),
        (Mp::from("server_timing"), Mp::Map(server)),
        (Mp::from("d2vla"), Mp::Map(info)),
    ]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr(keys_bin: bool, dtype: &str, shape: &[u64], data: Vec<u8>) -> Mp {
        let k = |s: &str| {
            if keys_bin {
                Mp::Binary(s.as_bytes().to_vec())
            } else {
                Mp::from(s)
            }
        };
        Mp::Map(vec![
            (k("__ndarray__"), Mp::Boolean(true)),
            (k("data"), Mp::Binary(data)),
            (k("dtype"), Mp::from(dtype)),
            (
                k("shape"),
                Mp::Array(shape.iter().map(|&d| Mp::from(d)).collect()),
            ),
        ])
    }

    fn msg(entries: Vec<(&str, Mp)>) -> Vec<u8> {
        encode(&Mp::Map(
            entries.into_iter().map(|(k, v)| (Mp::from(k), v)).collect(),
        ))
    }

    #[test]
    fn arrays_decode_with_bin_or_str_keys() {
        for keys_bin in [true, false] {
            let bytes = msg(vec![(
                "observation/state",
                arr(
                    keys_bin,
                    "<f4",
                    &[2],
                    [1.5f32.to_le_bytes(), 2f32.to_le_bytes()].concat(),
                ),
            )]);
            let v = decode(&bytes).unwrap();
            let (shape, vals) = v.get("observation/state").unwrap().numbers("s").unwrap();
            assert_eq!((shape, vals), (vec![2], vec![1.5, 2.0]));
        }
    }

    #[test]
    fn refused_dtypes_and_bad_data_name_the_key() {
        for (dtype, data, want) in [
            ("<c8", vec![0u8; 8], "complex"),
            ("|O", vec![0u8; 8], "object"),
            ("|V8", vec![0u8; 8], "void"),
            ("<f4", vec![0u8; 7], "7 bytes of data"),
        ] {
            let bytes = msg(vec![("observation/state", arr(true, dtype, &[1], data))]);
            let e = decode(&bytes).unwrap_err().to_string();
            assert!(e.contains("`observation/state`") && e.contains(want), "{e}");
        }
        let e = decode(&[0x81, 0xa1]).unwrap_err().to_string();
        assert!(e.contains("not valid msgpack"), "{e}");
        let mut two = msg(vec![]);
        two.push(0xc0);
        assert!(decode(&two)
            .unwrap_err()
            .to_string()
            .contains("after its first value"));
    }

    /// The process's peak resident memory in KiB after resetting it to the
    /// current (Linux; `None` elsewhere).
    fn reset_peak() -> Option<()> {
        std::fs::write("/proc/self/clear_refs", "5").ok()
    }

    fn kib(field: &str) -> u64 {
        let s = std::fs::read_to_string("/proc/self/status").unwrap();
        s.lines()
            .find_map(|l| l.strip_prefix(field))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap()
    }

    #[test]
    fn a_message_of_tiny_values_is_refused_in_bounded_memory() {
        // 32 MiB less the header: one array of one-byte msgpack values.
        let n = (32 << 20) - 5;
        let mut bytes = Vec::with_capacity(n + 5);
        bytes.push(0xdd);
        bytes.extend_from_slice(&(n as u32).to_be_bytes());
        bytes.resize(n + 5, 0x01);
        let measured = reset_peak().is_some();
        let before = kib("VmRSS:");
        let e = decode(&bytes).unwrap_err().to_string();
        assert!(e.contains("too many msgpack values"), "{e}");
        if measured {
            let grew_mib = (kib("VmHWM:").saturating_sub(before)) / 1024;
            // Unbounded, rmpv's tree of 32 M values takes over 1 GiB.
            assert!(
                grew_mib < 64,
                "decoding took {grew_mib} MiB more at its peak"
            );
        }
        // A real observation's few values still decode.
        let ok = msg(vec![(
            "observation/state",
            arr(true, "<f4", &[2], vec![0; 8]),
        )]);
        decode(&ok).unwrap();
    }

    #[test]
    fn reply_arrays_are_written_as_openpi_packs_them() {
        let r = Reply {
            actions: vec![1.0, 2.0],
            model_actions: vec![0.0, 1.0],
            horizon: 1,
            dims: 2,
            policy_ms: 1.0,
            queue_ms: 0.5,
            info: CallInfo {
                kind: "slow",
                t: 0,
                history_tokens: vec![("p", 0), ("s", 0)],
                new_episode: true,
                batch: 1,
                warning: None,
                connection: 0,
                episode: 0,
                rtc: None,
            },
        };
        let bytes = encode_reply(&r, 2.0, None);
        let mp = rmpv::decode::read_value(&mut &bytes[..]).unwrap();
        let actions = &mp.as_map().unwrap()[0].1;
        let keys: Vec<&Mp> = actions.as_map().unwrap().iter().map(|(k, _)| k).collect();
        assert!(keys.iter().all(|k| k.is_bin()), "{keys:?}");
        let server = &mp.as_map().unwrap()[2].1;
        let keys: Vec<&str> = server
            .as_map()
            .unwrap()
            .iter()
            .filter_map(|(k, _)| k.as_str())
            .collect();
        assert_eq!(
            keys,
            ["infer_ms", "queue_ms"],
            "no prev_total_ms on the first reply"
        );
    }
}
