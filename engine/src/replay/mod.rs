//! Episode files and replay (SPEC §9): a recorded episode is one safetensors
//! file, so any tool can write one and the engine can be checked against any
//! other implementation, on any backend.
//!
//! Input ([`EpisodeFile`]): the engine options as JSON under the header
//! metadata key [`OPTIONS_KEY`] (missing keys, or a missing key altogether,
//! take the defaults), and the tensors `prompt_tokens` i32 `[n]` (the same
//! ids at every call) or `[calls, S]` (each call's, −1 after the last),
//! `state` f32 `[calls, D]`, `images` f32 `[calls, C, 3, side, side]` — or
//! `images_u8` u8 `[calls, C, h, w, 3]`, camera frames the engine resizes —,
//! `camera_available` u8 `[calls, C]`, `noise` f32 `[calls, H, D]`, and
//! optionally `executed` i32 `[calls]` (environment steps since the previous
//! call, at least 1; default `E`; ignored on the first call).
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

mod read;
mod rtc;
mod run;

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use crate::call::{Frame, Images, Observation};
use crate::checkpoint::write_atomically;
use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::options::EngineOptions;

/// A tensor to write: its name, dtype, shape and little-endian bytes.
pub(super) type FileTensor = (&'static str, Dtype, Vec<usize>, Vec<u8>);

pub use rtc::{EpisodeRtc, RTC_KEYS};
pub use run::{fnv1a, replay, ReplayOutput, Trace, CONSUMERS};

/// The header metadata key of the engine options.
pub const OPTIONS_KEY: &str = "d2vla.options";

/// A recorded episode's inputs. Shapes: `state` `[calls, dim]`,
/// `camera_available` `[calls, cameras]`, `noise` `[calls, horizon, dim]`;
/// the images and prompts as their types say.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFile {
    pub options: EngineOptions,
    pub prompts: Prompts,
    pub state: Vec<f32>,
    pub images: EpisodeImages,
    pub camera_available: Vec<bool>,
    pub noise: Vec<f32>,
    /// `executed` `[calls]` (SPEC §5): each call's steps since the
    /// previous; `None` (no tensor): `E` at every call.
    pub executed: Option<Vec<usize>>,
    pub calls: usize,
    pub cameras: usize,
    pub horizon: usize,
    pub dim: usize,
    /// The width of a per-call `prompt_tokens` when written: the model's S
    /// from [`EpisodeFile::new`]; as read, the file's width (a file with one
    /// prompt for every call: that prompt's length).
    pub slots: usize,
    /// Real-time chunking's per-call keys (SPEC §9), when the file has them.
    pub rtc: Option<EpisodeRtc>,
}

/// The instruction ids of an episode's calls.
#[derive(Clone, Debug, PartialEq)]
pub enum Prompts {
    /// `prompt_tokens` i32 `[n]`: the same ids at every call.
    Same(Vec<u32>),
    /// `prompt_tokens` i32 `[calls, width]`: each call's ids, −1 after the
    /// last (`width` is the model's S when d2vla writes the file).
    PerCall { ids: Vec<Vec<u32>>, width: usize },
}

impl Prompts {
    /// The ids the episode starts with.
    pub fn first(&self) -> &[u32] {
        match self {
            Prompts::Same(ids) => ids,
            Prompts::PerCall { ids, .. } => ids.first().map_or(&[], |v| v.as_slice()),
        }
    }

    /// Call `i`'s own ids (`None`: the same ids at every call).
    pub fn of_call(&self, i: usize) -> Option<&[u32]> {
        match self {
            Prompts::Same(_) => None,
            Prompts::PerCall { ids, .. } => ids.get(i).map(Vec::as_slice),
        }
    }

    fn all(&self) -> Vec<&[u32]> {
        match self {
            Prompts::Same(ids) => vec![ids],
            Prompts::PerCall { ids, .. } => ids.iter().map(Vec::as_slice).collect(),
        }
    }
}

/// An episode's images.
#[derive(Clone, Debug, PartialEq)]
pub enum EpisodeImages {
    /// `images` f32 `[calls, C, 3, side, side]` in [-1, 1], resized already.
    Model { side: usize, data: Vec<f32> },
    /// `images_u8` u8 `[calls, C, height, width, 3]`: camera frames, resized
    /// by the engine as openpi's server does (SPEC §7).
    Frames {
        height: usize,
        width: usize,
        data: Vec<u8>,
    },
}

impl EpisodeImages {
    /// Values per call.
    fn per_call(&self, cameras: usize) -> usize {
        match self {
            EpisodeImages::Model { side, .. } => cameras * 3 * side * side,
            EpisodeImages::Frames { height, width, .. } => cameras * height * width * 3,
        }
    }

    fn len(&self) -> usize {
        match self {
            EpisodeImages::Model { data, .. } => data.len(),
            EpisodeImages::Frames { data, .. } => data.len(),
        }
    }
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

impl EpisodeFile {
    /// An episode with no calls yet, shaped for `cfg`, starting with the
    /// instruction `prompt`; add calls with [`EpisodeFile::push`].
    pub fn new(options: EngineOptions, prompt: &[u32], cfg: &ModelConfig) -> Self {
        EpisodeFile {
            options,
            prompts: Prompts::Same(prompt.to_vec()),
            state: Vec::new(),
            images: EpisodeImages::Model {
                side: cfg.vision.image_size,
                data: Vec::new(),
            },
            camera_available: Vec::new(),
            noise: Vec::new(),
            executed: None,
            calls: 0,
            cameras: cfg.cameras,
            horizon: cfg.action_horizon,
            dim: cfg.action_dim,
            slots: cfg.instruction_slots,
            rtc: None,
        }
    }

    /// The ids the episode starts with.
    pub fn prompt(&self) -> &[u32] {
        self.prompts.first()
    }

    /// Appends one call's observation and noise `[H, D]`. The first call
    /// decides the images' form: model-space images, or frames — then every
    /// frame of the file has one size (an absent frame is stored as zeros,
    /// what openpi gives a missing camera). A call that brings its own
    /// prompt makes the prompts per call; one that brings an RTC prefix
    /// (`obs.rtc`) gives the file the RTC keys.
    pub fn push(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<()> {
        let call = self.calls;
        let bad = |m: String| Err(EngineError::Input(format!("call {call}: {m}")));
        self.check_prefix(call, obs.rtc.as_ref())?;
        let want = [
            ("camera_available", obs.camera_available.len(), self.cameras),
            ("state", obs.state.len(), self.dim),
            ("noise", noise.len(), self.horizon * self.dim),
        ];
        for (name, got, n) in want {
            if got != n {
                return bad(format!("{name} has {got} values, expected {n}"));
            }
        }
        if let (Images::Frames(frames), 0) = (&obs.images, call) {
            if let Some(f) = frames.iter().find(|f| !f.is_absent()) {
                self.images = EpisodeImages::Frames {
                    height: f.height,
                    width: f.width,
                    data: Vec::new(),
                };
            }
        }
        let per_call = self.images.per_call(self.cameras);
        match (&mut self.images, &obs.images) {
            (EpisodeImages::Model { data, .. }, Images::Model(images)) => {
                if images.len() != per_call {
                    return bad(format!(
                        "images has {} values, expected {per_call}",
                        images.len()
                    ));
                }
                data.extend_from_slice(images);
            }
            (
                EpisodeImages::Frames {
                    height,
                    width,
                    data,
                },
                Images::Frames(frames),
            ) => {
                if frames.len() != self.cameras {
                    return bad(format!(
                        "{} frames for {} cameras",
                        frames.len(),
                        self.cameras
                    ));
                }
                let n = *height * *width * 3;
                for (c, f) in frames.iter().enumerate() {
                    if f.is_absent() {
                        continue;
                    }
                    if (f.height, f.width) != (*height, *width) || f.data.len() != n {
                        return bad(format!(
                            "camera {c}: a {}×{} frame of {} bytes; an episode file holds frames of one size ({}×{}, {n} bytes)",
                            f.height, f.width, f.data.len(), height, width
                        ));
                    }
                }
                for f in frames {
                    match f.is_absent() {
                        true => data.resize(data.len() + n, 0),
                        false => data.extend_from_slice(f.data),
                    }
                }
            }
            _ => return bad(
                "an episode file holds one form of images: model-space images or frames, not both"
                    .into(),
            ),
        }
        if let Some(ids) = obs.prompt {
            if let Prompts::Same(same) = &self.prompts {
                self.prompts = Prompts::PerCall {
                    ids: vec![same.clone(); call],
                    width: self.slots.max(ids.len()),
                };
            }
            if let Prompts::PerCall { ids: all, .. } = &mut self.prompts {
                all.push(ids.to_vec());
            }
        } else if let Prompts::PerCall { ids, .. } = &mut self.prompts {
            // The episode keeps the last ids it was given.
            let last = ids.last().cloned().unwrap_or_default();
            ids.push(last);
        }
        self.push_executed(obs.executed);
        self.camera_available
            .extend_from_slice(obs.camera_available);
        self.state.extend_from_slice(obs.state);
        self.noise.extend_from_slice(noise);
        self.push_rtc(obs.rtc.as_ref());
        self.calls += 1;
        Ok(())
    }

    /// The call's `executed`: the file keeps one per call once a call
    /// brings one (the calls before ran at `E`).
    fn push_executed(&mut self, executed: Option<usize>) {
        let e = self.options.e.unwrap_or(self.horizon);
        if let (None, Some(_)) = (&self.executed, executed) {
            self.executed = Some(vec![e; self.calls]);
        }
        if let Some(all) = &mut self.executed {
            all.push(executed.unwrap_or(e));
        }
    }

    /// Call `i`'s observation.
    pub fn observation(&self, i: usize) -> Observation<'_> {
        let n = self.images.per_call(self.cameras);
        let images = match &self.images {
            EpisodeImages::Model { data, .. } => Images::Model(&data[i * n..(i + 1) * n]),
            EpisodeImages::Frames {
                height,
                width,
                data,
            } => {
                let f = height * width * 3;
                Images::Frames(
                    data[i * n..(i + 1) * n]
                        .chunks_exact(f)
                        .map(|bytes| Frame::new(bytes, *height, *width))
                        .collect(),
                )
            }
        };
        Observation {
            images,
            camera_available: &self.camera_available[i * self.cameras..(i + 1) * self.cameras],
            state: &self.state[i * self.dim..(i + 1) * self.dim],
            prompt: self.prompts.of_call(i),
            executed: self.executed.as_ref().map(|e| e[i]),
            rtc: self.rtc_prefix(i),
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
        if let EpisodeImages::Model { side, .. } = self.images {
            if side != cfg.vision.image_size {
                return Err(tensor_err(
                    path,
                    "images",
                    format!(
                        "{side}×{side} images, but the model takes {0}×{0} (images_u8 frames of any size are resized)",
                        cfg.vision.image_size
                    ),
                ));
            }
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
        let per_call = matches!(self.prompts, Prompts::PerCall { .. });
        for (call, ids) in self.prompts.all().into_iter().enumerate() {
            let at = match per_call {
                true => format!("call {call}: "),
                false => String::new(),
            };
            if ids.len() > cfg.instruction_slots {
                return Err(tensor_err(
                    path,
                    "prompt_tokens",
                    format!(
                        "{at}{} tokens do not fit the model's {} instruction slots",
                        ids.len(),
                        cfg.instruction_slots
                    ),
                ));
            }
            if let Some(i) = ids.iter().position(|&v| v as usize >= cfg.vlm.vocab) {
                return Err(tensor_err(
                    path,
                    "prompt_tokens",
                    format!(
                        "{at}token {i} is {}, outside the vocabulary of {}",
                        ids[i], cfg.vlm.vocab
                    ),
                ));
            }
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
            ("images", self.images.len(), c * self.images.per_call(n)),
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
        let all = self.prompts.all();
        if let Some(&id) = all
            .iter()
            .flat_map(|ids| ids.iter())
            .find(|&&v| v > i32::MAX as u32)
        {
            return Err(EngineError::Input(format!(
                "prompt token {id} does not fit an i32"
            )));
        }
        let (prompt_shape, prompt) = match &self.prompts {
            Prompts::Same(ids) => (vec![ids.len()], ids.iter().map(|&v| v as i32).collect()),
            Prompts::PerCall { ids, width } => {
                if ids.len() != c {
                    return Err(EngineError::Input(format!(
                        "{} per-call prompts for {c} calls",
                        ids.len()
                    )));
                }
                let width = ids.iter().map(Vec::len).max().unwrap_or(0).max(*width);
                let mut out = vec![-1i32; c * width];
                for (row, call) in out.chunks_exact_mut(width.max(1)).zip(ids) {
                    for (o, &v) in row.iter_mut().zip(call) {
                        *o = v as i32;
                    }
                }
                (vec![c, width], out)
            }
        };
        let cams: Vec<u8> = self.camera_available.iter().map(|&a| a as u8).collect();
        let images = match &self.images {
            EpisodeImages::Model { side, data } => (
                "images",
                Dtype::F32,
                vec![c, n, 3, *side, *side],
                f32_bytes(data),
            ),
            EpisodeImages::Frames {
                height,
                width,
                data,
            } => (
                "images_u8",
                Dtype::U8,
                vec![c, n, *height, *width, 3],
                data.clone(),
            ),
        };
        let mut tensors = vec![
            (
                "prompt_tokens",
                Dtype::I32,
                prompt_shape,
                i32_bytes(&prompt),
            ),
            (
                "state",
                Dtype::F32,
                vec![c, self.dim],
                f32_bytes(&self.state),
            ),
            images,
            ("camera_available", Dtype::U8, vec![c, n], cams),
            (
                "noise",
                Dtype::F32,
                vec![c, self.horizon, self.dim],
                f32_bytes(&self.noise),
            ),
        ];
        tensors.extend(self.executed_tensor()?);
        tensors.extend(self.rtc_tensors());
        serialize(
            &tensors,
            HashMap::from([(OPTIONS_KEY.to_string(), self.options.to_json())]),
        )
    }

    /// The optional `executed` key (SPEC §9): i32 `[calls]`, each ≥ 1.
    fn executed_tensor(&self) -> Result<Option<FileTensor>> {
        let Some(executed) = &self.executed else {
            return Ok(None);
        };
        let c = self.calls;
        if executed.len() != c || executed.iter().any(|&k| k == 0 || k > i32::MAX as usize) {
            return Err(EngineError::Input(format!(
                "executed holds {} values for {c} calls; each must be at least 1",
                executed.len()
            )));
        }
        let values: Vec<i32> = executed.iter().map(|&k| k as i32).collect();
        Ok(Some(("executed", Dtype::I32, vec![c], i32_bytes(&values))))
    }

    /// Writes the file (through a temporary file renamed into place).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_bytes(path.as_ref(), &self.to_bytes()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::SafeTensors;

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
                &Observation::new(&img, &[true, i != 1, true], &state),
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
        // One prompt for every call is stored as [n]: the writer's S is not kept.
        assert_eq!(back.slots, f.prompt().len());
        let back = EpisodeFile {
            slots: f.slots,
            ..back
        };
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
    fn executed_round_trips_and_is_at_least_one() {
        let cfg = ModelConfig::tiny();
        let mut f = small();
        assert!(!f.to_bytes().unwrap().windows(8).any(|w| w == b"executed"));
        let img = vec![0.25f32; cfg.cameras * 3 * 56 * 56];
        let state = vec![0.0; cfg.action_dim];
        let noise = vec![0.5f32; cfg.action_horizon * cfg.action_dim];
        let obs = Observation::new(&img, &[true, true, true], &state).with_executed(Some(3));
        f.push(&obs, &noise).unwrap();
        // The calls before ran at E (the tiny model's H = 8 by default).
        assert_eq!(f.executed, Some(vec![8, 8, 8, 3]));
        let back = EpisodeFile::from_bytes(&f.to_bytes().unwrap(), "x").unwrap();
        assert_eq!(back.executed, f.executed);
        assert_eq!(back.observation(3).executed, Some(3));
        f.executed = Some(vec![8, 0, 8, 3]);
        assert!(f.to_bytes().is_err());
        let mut bytes = EpisodeFile {
            executed: Some(vec![8, 8, 8, 3]),
            ..f
        }
        .to_bytes()
        .unwrap();
        // The last value, 3, as 0 in the file: refused, naming the tensor.
        let data: Vec<u8> = [8i32, 8, 8, 3]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let at = bytes.windows(16).position(|w| w == data).unwrap() + 12;
        bytes[at..at + 4].copy_from_slice(&0i32.to_le_bytes());
        let e = EpisodeFile::from_bytes(&bytes, "x")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tensor executed") && e.contains("at least 1"),
            "{e}"
        );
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
