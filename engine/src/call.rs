//! One call's inputs and outputs, checked before anything is written: the
//! first of the three files a call goes through (`call.rs` inputs →
//! [`crate::engine`] the step over the batch → [`crate::episode`] the
//! schedule and the memories).
//!
//! An [`Observation`] (images or camera frames, camera flags, the state,
//! optionally new instruction ids) and the call's noise `X₀` come in; an
//! [`ActionChunk`] (the actions, the call's kind and step, its latency)
//! comes out. [`check`] is every rule an input must meet, so that bad input
//! is an error before the GPU or the episode changes.

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::rtc::RtcPrefix;

/// Which branch served a call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CallKind {
    Slow,
    Fast,
}

/// A camera frame as cameras and openpi clients give it: uint8 RGB, HWC,
/// any size (1 ..= [`MAX_FRAME_SIDE`] per side). The engine resizes it on
/// the GPU exactly as openpi's server does (SPEC §7).
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// `[height, width, 3]` bytes.
    pub data: &'a [u8],
    pub height: usize,
    pub width: usize,
}

/// The largest frame side the engine takes.
pub const MAX_FRAME_SIDE: usize = 8192;

impl<'a> Frame<'a> {
    pub fn new(data: &'a [u8], height: usize, width: usize) -> Self {
        Frame {
            data,
            height,
            width,
        }
    }

    /// No frame: allowed for an unavailable camera, which then sees black
    /// (openpi's zero image, −1 in model space).
    pub fn absent() -> Self {
        Frame::new(&[], 0, 0)
    }

    pub fn is_absent(&self) -> bool {
        self.data.is_empty() && self.height == 0 && self.width == 0
    }
}

/// One call's images.
#[derive(Clone, Debug)]
pub enum Images<'a> {
    /// `[C, 3, side, side]` f32 in [-1, 1], resized already.
    Model(&'a [f32]),
    /// One frame per camera, in model order, resized on the GPU.
    Frames(Vec<Frame<'a>>),
}

/// One call's inputs: the images, a flag per camera, the normalized state
/// padded to `D`, and optionally this call's instruction ids.
#[derive(Clone, Debug)]
pub struct Observation<'a> {
    pub images: Images<'a>,
    pub camera_available: &'a [bool],
    pub state: &'a [f32],
    /// This call's instruction ids (≤ S, with BOS where the checkpoint
    /// wants one); `None` keeps the episode's current ids. A fast call
    /// encodes no instruction (its block keeps the anchor's): ids it brings
    /// take effect at the next slow call. π0.5 checkpoints trained with
    /// the discrete state input need new ids every call (SPEC §7).
    pub prompt: Option<&'a [u32]>,
    /// Environment steps since the previous call (the actions of the
    /// previous chunk the robot executed, at least 1); `None`: the engine's
    /// `E`. The episode's `t` advances by it (SPEC §5: a call is slow when
    /// `t − t_s ≥ V`); ignored on an episode's first call.
    pub executed: Option<usize>,
    /// Real-time chunking's prefix (SPEC §10): the call's solve is guided
    /// toward it. `None`: the plain solve.
    pub rtc: Option<RtcPrefix<'a>>,
}

impl<'a> Observation<'a> {
    /// Model-space images `[C, 3, side, side]`, the episode's prompt.
    pub fn new(images: &'a [f32], camera_available: &'a [bool], state: &'a [f32]) -> Self {
        Observation {
            images: Images::Model(images),
            camera_available,
            state,
            prompt: None,
            executed: None,
            rtc: None,
        }
    }

    /// Camera frames as they come, the episode's prompt.
    pub fn frames(frames: Vec<Frame<'a>>, camera_available: &'a [bool], state: &'a [f32]) -> Self {
        Observation {
            images: Images::Frames(frames),
            camera_available,
            state,
            prompt: None,
            executed: None,
            rtc: None,
        }
    }

    /// This call's instruction ids.
    pub fn with_prompt(mut self, ids: &'a [u32]) -> Self {
        self.prompt = Some(ids);
        self
    }

    /// Environment steps since the previous call (`None`: `E`).
    pub fn with_executed(mut self, executed: Option<usize>) -> Self {
        self.executed = executed;
        self
    }

    /// This call's real-time chunking prefix (`None`: the plain solve).
    pub fn with_rtc(mut self, rtc: Option<RtcPrefix<'a>>) -> Self {
        self.rtc = rtc;
        self
    }
}

/// One call's output.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// `[H, D]`, model space (normalized, padded).
    pub actions: Vec<f32>,
    pub kind: CallKind,
    /// Environment step of the call.
    pub t: usize,
    /// Host wall time of the call: input writes, the submission, the GPU
    /// work and the actions' readback.
    pub latency: std::time::Duration,
}

/// A call's actions in robot units.
#[derive(Clone, Debug)]
pub struct RobotChunk {
    /// `[H, dims]`, unnormalized.
    pub actions: Vec<f32>,
    pub dims: usize,
    /// `E`: how many of the `H` actions to execute before the next call.
    pub execute: usize,
    /// The model-space chunk (kind, t, latency).
    pub chunk: ActionChunk,
}

impl RobotChunk {
    /// The first `E` actions, `[E, dims]`.
    pub fn execute(&self) -> &[f32] {
        &self.actions[..(self.execute * self.dims).min(self.actions.len())]
    }
}

/// A call's inputs meet the model: the observation ([`check_observation`]),
/// then the noise (`[H, D]` finite values).
pub(crate) fn check(cfg: &ModelConfig, obs: &Observation<'_>, noise: &[f32]) -> Result<()> {
    check_observation(cfg, obs)?;
    if noise.len() != cfg.action_horizon * cfg.action_dim || noise.iter().any(|v| !v.is_finite()) {
        return Err(EngineError::Input(format!(
            "noise must be [{}, {}] finite values",
            cfg.action_horizon, cfg.action_dim
        )));
    }
    Ok(())
}

/// Camera flags, images or frames, instruction ids and state fit the model.
pub(crate) fn check_observation(cfg: &ModelConfig, obs: &Observation<'_>) -> Result<()> {
    if obs.camera_available.len() != cfg.cameras {
        return Err(EngineError::Input(format!(
            "{} camera flags, the model has {} cameras",
            obs.camera_available.len(),
            cfg.cameras
        )));
    }
    match &obs.images {
        Images::Model(images) => check_images(cfg, images)?,
        Images::Frames(frames) => check_frames(frames, obs.camera_available)?,
    }
    if let Some(ids) = obs.prompt {
        check_prompt(cfg, ids)?;
    }
    if obs.state.len() != cfg.action_dim {
        return Err(EngineError::Input(format!(
            "state must have {} values, got {}",
            cfg.action_dim,
            obs.state.len()
        )));
    }
    if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
        return Err(EngineError::Input(format!(
            "state value {i} is not finite ({})",
            obs.state[i]
        )));
    }
    if !obs.camera_available.iter().any(|&c| c) {
        return Err(EngineError::Input("all cameras are unavailable".into()));
    }
    if obs.executed == Some(0) {
        return Err(EngineError::Input(
            "executed must be at least 1 (environment steps since the previous call)".into(),
        ));
    }
    Ok(())
}

/// Model-space images: `[C, 3, side, side]` finite values.
fn check_images(cfg: &ModelConfig, images: &[f32]) -> Result<()> {
    let side = cfg.vision.image_size;
    let n = cfg.cameras * 3 * side * side;
    if images.len() != n {
        return Err(EngineError::Input(format!(
            "images must be [{}, 3, {side}, {side}] ({n} values), got {}",
            cfg.cameras,
            images.len()
        )));
    }
    if let Some(i) = images.iter().position(|v| !v.is_finite()) {
        return Err(EngineError::Input(format!(
            "image value {i} is not finite ({})",
            images[i]
        )));
    }
    Ok(())
}

/// Instruction ids fit the slots and the vocabulary.
pub(crate) fn check_prompt(cfg: &ModelConfig, ids: &[u32]) -> Result<()> {
    if ids.is_empty() {
        return Err(EngineError::Input("the prompt is empty".into()));
    }
    if ids.len() > cfg.instruction_slots {
        return Err(EngineError::Input(format!(
            "{} prompt tokens do not fit {} instruction slots",
            ids.len(),
            cfg.instruction_slots
        )));
    }
    Ok(d2vla_kernels::embed::check_ids(ids, cfg.vlm.vocab)?)
}

/// One frame per camera; an absent frame only for an unavailable camera;
/// every other frame uint8 HWC RGB of 1 ..= [`MAX_FRAME_SIDE`] per side.
fn check_frames(frames: &[Frame<'_>], camera_available: &[bool]) -> Result<()> {
    if frames.len() != camera_available.len() {
        return Err(EngineError::Input(format!(
            "{} frames for {} cameras",
            frames.len(),
            camera_available.len()
        )));
    }
    for (c, (f, &available)) in frames.iter().zip(camera_available).enumerate() {
        if f.is_absent() {
            if available {
                return Err(EngineError::Input(format!(
                    "camera {c} is available but has no frame"
                )));
            }
            continue;
        }
        if f.height == 0 || f.width == 0 || f.height > MAX_FRAME_SIDE || f.width > MAX_FRAME_SIDE {
            return Err(EngineError::Input(format!(
                "camera {c}: a {}×{} frame (each side must be 1 ..= {MAX_FRAME_SIDE})",
                f.height, f.width
            )));
        }
        let want = f.height * f.width * 3;
        if f.data.len() != want {
            return Err(EngineError::Input(format!(
                "camera {c}: {} bytes for a {}×{} RGB frame (HWC uint8: {want} bytes)",
                f.data.len(),
                f.height,
                f.width
            )));
        }
    }
    Ok(())
}
