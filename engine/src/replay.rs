//! Episode files and replay (SPEC §9): a recorded episode is one safetensors
//! file, so any tool can write one and the engine can be checked against any
//! other implementation, on any backend.
//!
//! Input ([`EpisodeFile`]): the engine options as JSON under the header
//! metadata key [`OPTIONS_KEY`] (missing keys, or a missing key altogether,
//! take the defaults), and the tensors `prompt_tokens` i32 `[n]`, `state` f32
//! `[calls, D]`, `images` f32 `[calls, C, 3, side, side]`, `camera_available`
//! u8 `[calls, C]`, `noise` f32 `[calls, H, D]`.
//!
//! Output ([`ReplayOutput`]): `actions` f32 `[calls, H, D]` (model space),
//! `kind` u8 `[calls]` (0 slow, 1 fast), `t` i32 `[calls]`; with a trace, each
//! call's read views `view_p`, `view_s`, `view_f` i32 `[calls, max_len, 2]` of
//! (block age, slot), −1 padding, and the scores after each call `scores_p`,
//! `scores_s` f32 `[calls, N_slow, L, P]`, `scores_f` f32 `[calls, N_fast, L, P]`
//! by block age, −1 where no block.
//!
//! Every problem with a file — not safetensors, a missing tensor, a wrong
//! dtype or shape, call counts that disagree, a camera count or image size
//! the model does not have, a value that is not finite — is an error naming
//! the file and the tensor, never a panic.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::checkpoint::{shape_str, write_atomically};
use crate::config::ModelConfig;
use crate::episode::{CallKind, Engine, Observation};
use crate::error::{EngineError, Result};
use crate::options::EngineOptions;

/// The header metadata key of the engine options.
pub const OPTIONS_KEY: &str = "d2vla.options";

/// A recorded episode's inputs. Shapes: `state` `[calls, dim]`, `images`
/// `[calls, cameras, 3, side, side]`, `camera_available` `[calls, cameras]`,
/// `noise` `[calls, horizon, dim]`.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFile {
    pub options: EngineOptions,
    pub prompt: Vec<u32>,
    pub state: Vec<f32>,
    pub images: Vec<f32>,
    pub camera_available: Vec<bool>,
    pub noise: Vec<f32>,
    pub calls: usize,
    pub cameras: usize,
    pub side: usize,
    pub horizon: usize,
    pub dim: usize,
}

fn input(path: &str, detail: String) -> EngineError {
    EngineError::Input(format!("episode file {path}: {detail}"))
}

fn tensor_err(path: &str, tensor: &str, detail: String) -> EngineError {
    EngineError::Input(format!("episode file {path}: tensor {tensor}: {detail}"))
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn i32_bytes(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `bytes` to `path` through a temporary file renamed into place.
fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically(path, |w| {
        w.write_all(bytes).map_err(|source| EngineError::Io {
            path: path.display().to_string(),
            source,
        })
    })
}

/// Serializes named tensors `(name, dtype, shape, little-endian bytes)` with
/// metadata. The callers check every tensor's length against its shape
/// first, so a failure here is d2vla's bug.
fn serialize(
    tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (name.to_string(), v))
                .map_err(|e| EngineError::Internal(format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, &Some(metadata))
        .map_err(|e| EngineError::Internal(format!("serializing tensors: {e}")))
}

/// A tensor of the file, its dtype and rank checked.
struct Read<'a> {
    path: &'a str,
    st: &'a SafeTensors<'a>,
}

impl<'a> Read<'a> {
    fn get(&self, name: &str, dtypes: &[Dtype], dims: &str) -> Result<TensorView<'a>> {
        let rank = dims.split(',').count();
        let t = self.st.tensor(name).map_err(|_| {
            tensor_err(
                self.path,
                name,
                format!("missing (expected {} [{dims}])", dtype_name(dtypes[0])),
            )
        })?;
        if !dtypes.contains(&t.dtype()) {
            let want: Vec<&str> = dtypes.iter().map(|&d| dtype_name(d)).collect();
            return Err(tensor_err(
                self.path,
                name,
                format!(
                    "dtype {}, expected {}",
                    dtype_name(t.dtype()),
                    want.join(" or ")
                ),
            ));
        }
        if t.shape().len() != rank {
            return Err(tensor_err(
                self.path,
                name,
                format!(
                    "shape {} has {} dimensions, expected [{dims}]",
                    shape_str(t.shape()),
                    t.shape().len()
                ),
            ));
        }
        Ok(t)
    }
}

fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::BOOL => "BOOL",
        Dtype::U8 => "U8",
        Dtype::I8 => "I8",
        Dtype::I16 => "I16",
        Dtype::U16 => "U16",
        Dtype::F16 => "F16",
        Dtype::BF16 => "BF16",
        Dtype::I32 => "I32",
        Dtype::U32 => "U32",
        Dtype::F32 => "F32",
        Dtype::F64 => "F64",
        Dtype::I64 => "I64",
        Dtype::U64 => "U64",
        _ => "an 8-bit float",
    }
}

/// f32 values of a checked F32 tensor, each finite (the error names the
/// first that is not, by its index in `dims`).
fn finite_f32(path: &str, name: &str, t: &TensorView<'_>, dims: &str) -> Result<Vec<f32>> {
    let values: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let mut index = Vec::new();
        let mut rest = i;
        for &d in t.shape().iter().rev() {
            index.push(rest % d.max(1));
            rest /= d.max(1);
        }
        index.reverse();
        return Err(tensor_err(
            path,
            name,
            format!(
                "value at {} ([{dims}]) is {}: every value must be finite",
                shape_str(&index),
                values[i]
            ),
        ));
    }
    Ok(values)
}

impl EpisodeFile {
    /// An episode with no calls yet, shaped for `cfg`; add calls with [`EpisodeFile::push`].
    pub fn new(options: EngineOptions, prompt: &[u32], cfg: &ModelConfig) -> Self {
        EpisodeFile {
            options,
            prompt: prompt.to_vec(),
            state: Vec::new(),
            images: Vec::new(),
            camera_available: Vec::new(),
            noise: Vec::new(),
            calls: 0,
            cameras: cfg.cameras,
            side: cfg.vision.image_size,
            horizon: cfg.action_horizon,
            dim: cfg.action_dim,
        }
    }

    /// Appends one call's observation and noise `[H, D]`.
    pub fn push(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<()> {
        let want = [
            (
                "images",
                obs.images.len(),
                self.cameras * 3 * self.side * self.side,
            ),
            ("camera_available", obs.camera_available.len(), self.cameras),
            ("state", obs.state.len(), self.dim),
            ("noise", noise.len(), self.horizon * self.dim),
        ];
        for (name, got, n) in want {
            if got != n {
                return Err(EngineError::Input(format!(
                    "call {}: {name} has {got} values, expected {n}",
                    self.calls
                )));
            }
        }
        self.images.extend_from_slice(obs.images);
        self.camera_available
            .extend_from_slice(obs.camera_available);
        self.state.extend_from_slice(obs.state);
        self.noise.extend_from_slice(noise);
        self.calls += 1;
        Ok(())
    }

    /// Call `i`'s observation.
    pub fn observation(&self, i: usize) -> Observation<'_> {
        let img = self.cameras * 3 * self.side * self.side;
        Observation {
            images: &self.images[i * img..(i + 1) * img],
            camera_available: &self.camera_available[i * self.cameras..(i + 1) * self.cameras],
            state: &self.state[i * self.dim..(i + 1) * self.dim],
        }
    }

    /// Call `i`'s noise `[H, D]`.
    pub fn noise(&self, i: usize) -> &[f32] {
        let n = self.horizon * self.dim;
        &self.noise[i * n..(i + 1) * n]
    }

    /// Reads and checks an episode file (shapes agree with each other; see
    /// [`EpisodeFile::check_model`] for the checks against a model).
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| EngineError::Io {
            path: shown.clone(),
            source,
        })?;
        Self::from_bytes(&bytes, &shown)
    }

    /// [`EpisodeFile::read`] from bytes; `shown` names the file in errors.
    pub fn from_bytes(bytes: &[u8], shown: &str) -> Result<Self> {
        let path = shown;
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| input(path, format!("not a readable safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| input(path, format!("not a readable safetensors file: {e}")))?;
        let options = match meta.metadata().as_ref().and_then(|m| m.get(OPTIONS_KEY)) {
            Some(json) => EngineOptions::from_json(json).map_err(|e| input(path, e.to_string()))?,
            None => EngineOptions::default(),
        };
        let r = Read { path, st: &st };
        let prompt_t = r.get("prompt_tokens", &[Dtype::I32], "n")?;
        let state_t = r.get("state", &[Dtype::F32], "calls, D")?;
        let images_t = r.get("images", &[Dtype::F32], "calls, C, 3, side, side")?;
        let cams_t = r.get("camera_available", &[Dtype::U8, Dtype::BOOL], "calls, C")?;
        let noise_t = r.get("noise", &[Dtype::F32], "calls, H, D")?;

        let calls = state_t.shape()[0];
        if calls == 0 {
            return Err(tensor_err(
                path,
                "state",
                "the episode has no calls (shape [0, D])".into(),
            ));
        }
        for (name, t) in [
            ("images", &images_t),
            ("camera_available", &cams_t),
            ("noise", &noise_t),
        ] {
            if t.shape()[0] != calls {
                return Err(tensor_err(
                    path,
                    name,
                    format!(
                        "{} calls (shape {}), but state has {calls}",
                        t.shape()[0],
                        shape_str(t.shape())
                    ),
                ));
            }
        }
        let dim = state_t.shape()[1];
        let (cameras, channels, side, side_x) = (
            images_t.shape()[1],
            images_t.shape()[2],
            images_t.shape()[3],
            images_t.shape()[4],
        );
        if channels != 3 || side != side_x || side == 0 || cameras == 0 {
            return Err(tensor_err(
                path,
                "images",
                format!(
                    "shape {}, expected [calls, C, 3, side, side] with square images",
                    shape_str(images_t.shape())
                ),
            ));
        }
        if cams_t.shape()[1] != cameras {
            return Err(tensor_err(
                path,
                "camera_available",
                format!(
                    "{} cameras (shape {}), but images has {cameras}",
                    cams_t.shape()[1],
                    shape_str(cams_t.shape())
                ),
            ));
        }
        let horizon = noise_t.shape()[1];
        if noise_t.shape()[2] != dim || horizon == 0 || dim == 0 {
            return Err(tensor_err(
                path,
                "noise",
                format!(
                    "shape {}, expected [calls, H, {dim}] (D as in state)",
                    shape_str(noise_t.shape())
                ),
            ));
        }

        let prompt: Vec<i32> = prompt_t
            .data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if prompt.is_empty() {
            return Err(tensor_err(
                path,
                "prompt_tokens",
                "the prompt is empty".into(),
            ));
        }
        if let Some(i) = prompt.iter().position(|&v| v < 0) {
            return Err(tensor_err(
                path,
                "prompt_tokens",
                format!("token {i} is {}, a negative id", prompt[i]),
            ));
        }
        let camera_available = cams_t
            .data()
            .iter()
            .enumerate()
            .map(|(i, &b)| match b {
                0 => Ok(false),
                1 => Ok(true),
                other => Err(tensor_err(
                    path,
                    "camera_available",
                    format!(
                        "value {other} at [call {}, camera {}] is neither 0 nor 1",
                        i / cameras,
                        i % cameras
                    ),
                )),
            })
            .collect::<Result<Vec<bool>>>()?;
        if let Some(call) = (0..calls).find(|&c| {
            !camera_available[c * cameras..(c + 1) * cameras]
                .iter()
                .any(|&a| a)
        }) {
            return Err(tensor_err(
                path,
                "camera_available",
                format!("call {call} has no camera available"),
            ));
        }
        Ok(EpisodeFile {
            options,
            prompt: prompt.iter().map(|&v| v as u32).collect(),
            state: finite_f32(path, "state", &state_t, "call, d")?,
            images: finite_f32(path, "images", &images_t, "call, camera, channel, y, x")?,
            camera_available,
            noise: finite_f32(path, "noise", &noise_t, "call, h, d")?,
            calls,
            cameras,
            side,
            horizon,
            dim,
        })
    }

    /// Checks the episode against a model: cameras, image size, `D`, `H`,
    /// the prompt's length and ids, and the options. `shown` names the file.
    pub fn check_model(&self, cfg: &ModelConfig, shown: &str) -> Result<()> {
        let path = shown;
        if self.cameras != cfg.cameras {
            return Err(tensor_err(
                path,
                "images",
                format!(
                    "{} cameras, but the model has {}",
                    self.cameras, cfg.cameras
                ),
            ));
        }
        if self.side != cfg.vision.image_size {
            return Err(tensor_err(
                path,
                "images",
                format!(
                    "{0}×{0} images, but the model takes {1}×{1}",
                    self.side, cfg.vision.image_size
                ),
            ));
        }
        if self.dim != cfg.action_dim {
            return Err(tensor_err(
                path,
                "state",
                format!(
                    "{} values per call, but the model's state and actions have D = {}",
                    self.dim, cfg.action_dim
                ),
            ));
        }
        if self.horizon != cfg.action_horizon {
            return Err(tensor_err(
                path,
                "noise",
                format!(
                    "horizon {}, but the model's action horizon is H = {}",
                    self.horizon, cfg.action_horizon
                ),
            ));
        }
        if self.prompt.len() > cfg.instruction_slots {
            return Err(tensor_err(
                path,
                "prompt_tokens",
                format!(
                    "{} tokens do not fit the model's {} instruction slots",
                    self.prompt.len(),
                    cfg.instruction_slots
                ),
            ));
        }
        if let Some(i) = self
            .prompt
            .iter()
            .position(|&v| v as usize >= cfg.vlm.vocab)
        {
            return Err(tensor_err(
                path,
                "prompt_tokens",
                format!(
                    "token {i} is {}, outside the vocabulary of {}",
                    self.prompt[i], cfg.vlm.vocab
                ),
            ));
        }
        self.options
            .resolve(cfg)
            .map_err(|e| input(path, format!("{OPTIONS_KEY}: {e}")))?;
        Ok(())
    }

    /// The file's bytes (shapes as the fields say; they must hold their values).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let (c, n) = (self.calls, self.cameras);
        let lens = [
            (
                "images",
                self.images.len(),
                c * n * 3 * self.side * self.side,
            ),
            ("camera_available", self.camera_available.len(), c * n),
            ("state", self.state.len(), c * self.dim),
            ("noise", self.noise.len(), c * self.horizon * self.dim),
        ];
        for (name, got, want) in lens {
            if got != want {
                return Err(EngineError::Input(format!(
                    "episode tensor {name} holds {got} values, its shape needs {want}"
                )));
            }
        }
        if let Some(&id) = self.prompt.iter().find(|&&v| v > i32::MAX as u32) {
            return Err(EngineError::Input(format!(
                "prompt token {id} does not fit an i32"
            )));
        }
        let prompt: Vec<i32> = self.prompt.iter().map(|&v| v as i32).collect();
        let cams: Vec<u8> = self.camera_available.iter().map(|&a| a as u8).collect();
        let tensors = vec![
            (
                "prompt_tokens",
                Dtype::I32,
                vec![prompt.len()],
                i32_bytes(&prompt),
            ),
            (
                "state",
                Dtype::F32,
                vec![c, self.dim],
                f32_bytes(&self.state),
            ),
            (
                "images",
                Dtype::F32,
                vec![c, n, 3, self.side, self.side],
                f32_bytes(&self.images),
            ),
            ("camera_available", Dtype::U8, vec![c, n], cams),
            (
                "noise",
                Dtype::F32,
                vec![c, self.horizon, self.dim],
                f32_bytes(&self.noise),
            ),
        ];
        serialize(
            &tensors,
            HashMap::from([(OPTIONS_KEY.to_string(), self.options.to_json())]),
        )
    }

    /// Writes the file (through a temporary file renamed into place).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_bytes(path.as_ref(), &self.to_bytes()?)
    }
}

/// What a replay produced: per call the actions, kind and step, and
/// optionally the trace.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayOutput {
    pub calls: usize,
    pub horizon: usize,
    pub dim: usize,
    /// `[calls, H, D]`, model space.
    pub actions: Vec<f32>,
    pub kind: Vec<CallKind>,
    pub t: Vec<usize>,
    pub trace: Option<Trace>,
}

/// Each call's read views and the scores after it.
#[derive(Clone, Debug, PartialEq)]
pub struct Trace {
    /// `view_p`, `view_s`, `view_f`: `[calls, max_len, 2]` of (block age,
    /// slot), −1 padding.
    pub views: [Vec<i32>; 3],
    /// Each consumer's `max_len`: its longest view in the episode.
    pub max_len: [usize; 3],
    /// `scores_p`, `scores_s` `[calls, n_slow, L, P]`, `scores_f` `[calls, n_fast, L, P]`, −1 where no block.
    pub scores: [Vec<f32>; 3],
    pub n_slow: usize,
    pub n_fast: usize,
    pub layers: usize,
    pub block_len: usize,
}

/// The consumers' names in trace order.
pub const CONSUMERS: [&str; 3] = ["p", "s", "f"];

/// Replays `file` on `engine`, which must run the file's options (load it
/// with `Engine::load(gpu, src, &file.options, …)`): every call with the
/// file's noise, the trace read back after each call when asked.
pub fn replay(engine: &Engine, file: &EpisodeFile, trace: bool) -> Result<ReplayOutput> {
    let cfg = engine.config();
    file.check_model(cfg, "(in memory)")?;
    let resolved = file.options.resolve(cfg)?;
    if &resolved != engine.options() {
        return Err(EngineError::Input(format!(
            "the engine runs other options than the episode's {OPTIONS_KEY} ({:?} vs {:?}): load it with the file's options",
            engine.options(), resolved
        )));
    }
    let mut episode = engine.start_episode(&file.prompt)?;
    let (mut actions, mut kind, mut t) = (Vec::new(), Vec::new(), Vec::new());
    let mut views: Vec<[Vec<(usize, usize)>; 3]> = Vec::new();
    let (l, p) = (cfg.vlm.depth, cfg.block_len());
    let caps = [
        engine.options().n_slow,
        engine.options().n_slow,
        engine.options().n_fast,
    ];
    let mut scores: [Vec<f32>; 3] = Default::default();
    for i in 0..file.calls {
        // The call's index, the error's kind unchanged: a lost device is
        // still a GPU error, not the file's fault.
        let chunk = episode
            .step_with_noise(&file.observation(i), file.noise(i))
            .map_err(|e| e.context(format_args!("call {i}")))?;
        actions.extend_from_slice(&chunk.actions);
        kind.push(chunk.kind);
        t.push(chunk.t);
        if trace {
            views.push(episode.last_views()?);
            let by_age = episode.scores_by_age()?;
            for (g, blocks) in by_age.iter().enumerate() {
                let mut out = vec![-1.0f32; caps[g] * l * p];
                for (age, block) in blocks.iter().enumerate().take(caps[g]) {
                    for (li, layer) in block.iter().enumerate() {
                        out[(age * l + li) * p..(age * l + li + 1) * p].copy_from_slice(layer);
                    }
                }
                scores[g].extend(out);
            }
        }
    }
    let trace = trace.then(|| {
        let max_len: [usize; 3] =
            std::array::from_fn(|g| views.iter().map(|v| v[g].len()).max().unwrap_or(0));
        let views = std::array::from_fn(|g| {
            let mut out = vec![-1i32; file.calls * max_len[g] * 2];
            for (call, v) in views.iter().enumerate() {
                for (j, &(age, slot)) in v[g].iter().enumerate() {
                    let at = (call * max_len[g] + j) * 2;
                    out[at] = i32::try_from(age).unwrap_or(-1);
                    out[at + 1] = slot as i32;
                }
            }
            out
        });
        Trace {
            views,
            max_len,
            scores,
            n_slow: caps[0],
            n_fast: caps[2],
            layers: l,
            block_len: p,
        }
    });
    Ok(ReplayOutput {
        calls: file.calls,
        horizon: file.horizon,
        dim: file.dim,
        actions,
        kind,
        t,
        trace,
    })
}

impl ReplayOutput {
    /// The output file's bytes; `options` goes into the metadata as the input had it.
    pub fn to_bytes(&self, options: &EngineOptions) -> Result<Vec<u8>> {
        let c = self.calls;
        let kind: Vec<u8> = self
            .kind
            .iter()
            .map(|k| matches!(k, CallKind::Fast) as u8)
            .collect();
        let t: Vec<i32> = self
            .t
            .iter()
            .map(|&t| i32::try_from(t).unwrap_or(i32::MAX))
            .collect();
        let mut tensors = vec![
            (
                "actions",
                Dtype::F32,
                vec![c, self.horizon, self.dim],
                f32_bytes(&self.actions),
            ),
            ("kind", Dtype::U8, vec![c], kind),
            ("t", Dtype::I32, vec![c], i32_bytes(&t)),
        ];
        if let Some(tr) = &self.trace {
            for (g, name) in ["view_p", "view_s", "view_f"].into_iter().enumerate() {
                tensors.push((
                    name,
                    Dtype::I32,
                    vec![c, tr.max_len[g], 2],
                    i32_bytes(&tr.views[g]),
                ));
            }
            let caps = [tr.n_slow, tr.n_slow, tr.n_fast];
            for (g, name) in ["scores_p", "scores_s", "scores_f"].into_iter().enumerate() {
                tensors.push((
                    name,
                    Dtype::F32,
                    vec![c, caps[g], tr.layers, tr.block_len],
                    f32_bytes(&tr.scores[g]),
                ));
            }
        }
        serialize(
            &tensors,
            HashMap::from([(OPTIONS_KEY.to_string(), options.to_json())]),
        )
    }

    /// Writes the output file (through a temporary file renamed into place).
    pub fn write(&self, path: impl AsRef<Path>, options: &EngineOptions) -> Result<()> {
        write_bytes(path.as_ref(), &self.to_bytes(options)?)
    }

    /// FNV-1a (64-bit) over the actions' f32 bit patterns, little-endian: a
    /// checksum that changes with any bit of any action.
    pub fn checksum(&self) -> u64 {
        fnv1a(&self.actions)
    }
}

/// FNV-1a (64-bit) over f32 bit patterns, little-endian.
pub fn fnv1a(values: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in values {
        for b in v.to_bits().to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> EpisodeFile {
        let cfg = ModelConfig::tiny();
        let mut f = EpisodeFile::new(
            EngineOptions {
                mode: crate::options::Mode::FullKv,
                ..Default::default()
            },
            &[1, 2, 3],
            &cfg,
        );
        let img = vec![0.25f32; cfg.cameras * 3 * 56 * 56];
        let noise = vec![0.5f32; cfg.action_horizon * cfg.action_dim];
        for i in 0..3 {
            let state = vec![i as f32 * 0.1; cfg.action_dim];
            f.push(
                &Observation {
                    images: &img,
                    camera_available: &[true, i != 1, true],
                    state: &state,
                },
                &noise,
            )
            .unwrap();
        }
        f
    }

    #[test]
    fn round_trips_and_checks_against_the_model() {
        let f = small();
        let back = EpisodeFile::from_bytes(&f.to_bytes().unwrap(), "x").unwrap();
        assert_eq!(back, f);
        back.check_model(&ModelConfig::tiny(), "x").unwrap();
        let e = back
            .check_model(&ModelConfig::pi05(), "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("images") && e.contains("224"), "{e}");
        assert_eq!(back.observation(1).camera_available, &[true, false, true]);
    }

    #[test]
    fn missing_options_take_the_defaults() {
        let f = small();
        let bytes = f.to_bytes().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let tensors: Vec<(String, TensorView)> = st.tensors();
        let none = safetensors::serialize(tensors.clone(), &None).unwrap();
        assert_eq!(
            EpisodeFile::from_bytes(&none, "x").unwrap().options,
            EngineOptions::default()
        );
        let partial = safetensors::serialize(
            tensors,
            &Some(HashMap::from([(
                OPTIONS_KEY.to_string(),
                r#"{"mode": "single-frame", "steps": 3}"#.to_string(),
            )])),
        )
        .unwrap();
        let o = EpisodeFile::from_bytes(&partial, "x").unwrap().options;
        assert_eq!(
            (o.mode, o.steps, o.n_slow, o.rho),
            (crate::options::Mode::SingleFrame, 3, 4, 0.2)
        );
    }

    #[test]
    fn fnv1a_is_the_published_function() {
        // FNV-1a 64 of the empty input is the offset basis.
        assert_eq!(fnv1a(&[]), 0xcbf2_9ce4_8422_2325);
        assert_ne!(fnv1a(&[0.0]), fnv1a(&[-0.0]));
    }
}
