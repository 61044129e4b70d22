//! openpi's example policies, `droid`, `libero` and `aloha`, as they wrap a
//! π0.5 model (OPENPI.md §1, §4; SPEC §7): an observation map as the robot's
//! openpi client sends it becomes the model's inputs — camera frames in model
//! order with their masks, the quantile-normalized state padded to `D`, the
//! prompt text — and the model's actions `[H, D]` come back in robot units
//! `[H, D_robot]`.
//!
//! Each step is openpi's own (commit 15a9616a), in the order
//! `policy_config.create_trained_policy` chains them for the `pi05_droid`,
//! `pi05_libero` and `pi05_aloha` configs:
//!
//! - inputs: `{Droid,Libero,Aloha}Inputs` (keys → three cameras + state;
//!   ALOHA's `_decode_aloha` joint flips and gripper conversion) →
//!   `Normalize(use_quantiles)` → `InjectDefaultPrompt` → `PadStatesAndActions`.
//!   Resizing (the resize kernel) and tokenizing (the prompt helper) are left
//!   to the caller: frames come out as uint8 HWC of the size they came in.
//! - outputs: `Unnormalize(use_quantiles)` of the actions and of the padded
//!   state → `AbsoluteActions` (ALOHA: 6 joints per arm relative to the
//!   state, grippers absolute) → `{Droid,Libero,Aloha}Outputs` (the robot's
//!   dims; ALOHA's `_encode_actions`).
//!
//! Where openpi would fail with a traceback, this refuses with an
//! [`EngineError::Input`] naming the key. One leniency: a prompt may come as
//! UTF-8 bytes for every preset (openpi decodes bytes for DROID only).
//!
//! Arithmetic is f64 where numpy's is (the norm stats are f64 arrays), and
//! the padded state is f32 as the model (and openpi's jax arrays) hold it.
//! Tests: `tests/engine/policy.rs` against the outputs of openpi's transform code
//! (`tests/fixtures/policy/make_fixtures.py`).

use std::str::FromStr;

use crate::error::{EngineError, Result};
use crate::norm_stats::{NormStats, StatsKey};
use crate::value::{input, Array, DType, Elem, Value};

/// Largest image side accepted: larger is a mistake, not a camera.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// The model's cameras, in model order.
pub const MODEL_CAMERAS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// One of openpi's example policies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PolicyPreset {
    Droid,
    Libero,
    Aloha,
}

/// ALOHA's `make_bool_mask(6, -1, 6, -1)`: joints relative, grippers absolute.
const ALOHA_RELATIVE: [bool; 14] = [
    true, true, true, true, true, true, false, true, true, true, true, true, true, false,
];

/// aloha_policy.py's `_joint_flip_mask`: between Aloha's and pi's joint signs.
const ALOHA_JOINT_FLIP: [f64; 14] = [
    1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0,
];

/// ALOHA's camera names (`AlohaInputs.EXPECTED_CAMERAS`) and the model
/// camera each feeds (`cam_low` is accepted and unused).
const ALOHA_CAMERAS: [(&str, Option<usize>); 4] = [
    ("cam_high", Some(0)),
    ("cam_low", None),
    ("cam_left_wrist", Some(1)),
    ("cam_right_wrist", Some(2)),
];

impl PolicyPreset {
    pub const ALL: [PolicyPreset; 3] = [
        PolicyPreset::Droid,
        PolicyPreset::Libero,
        PolicyPreset::Aloha,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PolicyPreset::Droid => "droid",
            PolicyPreset::Libero => "libero",
            PolicyPreset::Aloha => "aloha",
        }
    }

    /// The robot's state length (DROID 7 joints + gripper; LIBERO 8; ALOHA
    /// 2 × (6 joints + gripper)).
    pub fn state_dims(self) -> usize {
        match self {
            PolicyPreset::Droid | PolicyPreset::Libero => 8,
            PolicyPreset::Aloha => 14,
        }
    }

    /// Action dims returned to the robot (`{Droid,Libero,Aloha}Outputs`).
    pub fn action_dims(self) -> usize {
        match self {
            PolicyPreset::Droid => 8,
            PolicyPreset::Libero => 7,
            PolicyPreset::Aloha => 14,
        }
    }

    /// The prompt format the preset's π0.5 config implies
    /// (`PromptFormat::from_str` takes it): `discrete_state_input` is on for
    /// `pi05_droid` and `pi05_aloha`, off for `pi05_libero`.
    pub fn prompt_format(self) -> &'static str {
        match self {
            PolicyPreset::Droid | PolicyPreset::Aloha => "pi05-state",
            PolicyPreset::Libero => "text",
        }
    }

    /// Actions openpi's example client executes per chunk: LIBERO
    /// `replan_steps` 5, DROID `open_loop_horizon` 8, ALOHA (aloha_real)
    /// `ActionChunkBroker(action_horizon=25)`.
    pub fn default_execute(self) -> usize {
        match self {
            PolicyPreset::Droid => 8,
            PolicyPreset::Libero => 5,
            PolicyPreset::Aloha => 25,
        }
    }

    /// The `action_horizon` of the preset's π0.5 config (`pi05_droid` 15,
    /// `pi05_libero` 10, `pi05_aloha` the default 50).
    pub fn action_horizon(self) -> usize {
        match self {
            PolicyPreset::Droid => 15,
            PolicyPreset::Libero => 10,
            PolicyPreset::Aloha => 50,
        }
    }

    /// The config's default prompt: none of the three has one (openpi's
    /// server takes `--default_prompt`: [`Policy::with_default_prompt`]).
    pub fn default_prompt(self) -> Option<&'static str> {
        None
    }

    /// Observation keys the preset reads (`prompt` optional when the policy
    /// has a default prompt; ALOHA's `images` is a map of camera names).
    pub fn observation_keys(self) -> &'static [&'static str] {
        match self {
            PolicyPreset::Droid => &[
                "observation/exterior_image_1_left",
                "observation/wrist_image_left",
                "observation/joint_position",
                "observation/gripper_position",
                "prompt",
            ],
            PolicyPreset::Libero => &[
                "observation/image",
                "observation/wrist_image",
                "observation/state",
                "prompt",
            ],
            PolicyPreset::Aloha => &["images", "state", "prompt"],
        }
    }

    /// Action dims kept relative to the state (`AbsoluteActions` mask), if
    /// any: ALOHA's joints (`use_delta_joint_actions`); DROID and
    /// `pi05_libero` (`extra_delta_transform=False`) none.
    pub fn relative_actions(self) -> Option<&'static [bool]> {
        match self {
            PolicyPreset::Aloha => Some(&ALOHA_RELATIVE),
            PolicyPreset::Droid | PolicyPreset::Libero => None,
        }
    }
}

impl FromStr for PolicyPreset {
    type Err = EngineError;
    fn from_str(s: &str) -> Result<Self> {
        PolicyPreset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                EngineError::Config(format!(
                    "unknown policy preset `{s}` (droid, libero or aloha)"
                ))
            })
    }
}

impl std::fmt::Display for PolicyPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A camera frame, uint8 HWC RGB. An absent camera is 0×0 (its mask 0).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OwnedFrame {
    pub data: Vec<u8>,
    pub height: usize,
    pub width: usize,
}

impl OwnedFrame {
    pub fn empty() -> OwnedFrame {
        OwnedFrame {
            data: Vec::new(),
            height: 0,
            width: 0,
        }
    }
}

/// One observation turned into model inputs.
#[derive(Clone, Debug)]
pub struct PolicyInput {
    /// One frame per model camera (`MODEL_CAMERAS` order), uint8 HWC at the
    /// size it came; absent cameras are 0×0.
    pub frames: Vec<OwnedFrame>,
    pub camera_available: Vec<bool>,
    /// Quantile-normalized, zero-padded to `D`: the model's state input.
    pub state: Vec<f32>,
    /// Normalized and unpadded: what the `pi05-state` prompt digitizes.
    pub state_unpadded_normalized: Vec<f32>,
    /// The robot's state as sent (assembled: DROID joints then gripper;
    /// ALOHA in Aloha's own convention, before `_decode_aloha`).
    pub raw_state: Vec<f32>,
    /// The task text as sent (or the default prompt), not yet cleaned: the
    /// prompt helper cleans and formats it.
    pub prompt: String,
}

/// A preset with its norm stats: observation → [`PolicyInput`], model
/// actions → robot actions.
#[derive(Clone, Debug)]
pub struct Policy {
    preset: PolicyPreset,
    stats: NormStats,
    default_prompt: Option<String>,
}

impl Policy {
    /// `norm_stats` as [`NormStats::parse`] or [`NormStats::load`] reads
    /// openpi's `norm_stats.json` (its `relative` flags are not used: the
    /// preset says which dims are relative). The state stats must cover the
    /// robot's state.
    pub fn new(preset: PolicyPreset, norm_stats: NormStats) -> Result<Policy> {
        if norm_stats.dims(StatsKey::State) < preset.state_dims() {
            return Err(EngineError::Config(format!(
                "the norm stats have {} state dims, the {preset} preset's state has {}",
                norm_stats.dims(StatsKey::State),
                preset.state_dims()
            )));
        }
        Ok(Policy {
            preset,
            stats: norm_stats,
            default_prompt: preset.default_prompt().map(str::to_string),
        })
    }

    /// The prompt used when an observation has none (openpi's
    /// `InjectDefaultPrompt`, the server's `--default_prompt`).
    pub fn with_default_prompt(mut self, prompt: Option<String>) -> Policy {
        self.default_prompt = prompt;
        self
    }

    /// The prompt used when an observation has none.
    pub fn default_prompt(&self) -> Option<&str> {
        self.default_prompt.as_deref()
    }

    pub fn preset(&self) -> PolicyPreset {
        self.preset
    }

    pub fn norm_stats(&self) -> &NormStats {
        &self.stats
    }

    /// What openpi's server sends on connect (the config's
    /// `policy_metadata`): `{}` for DROID and LIBERO, ALOHA's `reset_pose`.
    pub fn metadata(&self) -> Value {
        match self.preset {
            PolicyPreset::Aloha => Value::map([(
                "reset_pose",
                // `[0, -1.5, 1.5, 0, 0, 0]` as Python writes it: ints and floats.
                Value::List(vec![
                    Value::Int(0),
                    Value::Float(-1.5),
                    Value::Float(1.5),
                    Value::Int(0),
                    Value::Int(0),
                    Value::Int(0),
                ]),
            )]),
            PolicyPreset::Droid | PolicyPreset::Libero => Value::map::<String>([]),
        }
    }

    /// The observation map → model inputs for a model of action dim `d`.
    pub fn input(&self, obs: &Value, d: usize) -> Result<PolicyInput> {
        if obs.as_map().is_none() {
            return Err(EngineError::Input(format!(
                "an observation is a map of names to values, got {}",
                obs.kind()
            )));
        }
        self.check_model_dims(d)?;
        let (frames, camera_available, raw_state) = match self.preset {
            PolicyPreset::Droid => {
                let joints = state_vector(obs, "observation/joint_position", Some(7))?;
                // DroidInputs: a 0-d gripper position becomes a 1-vector.
                let gripper = state_vector(obs, "observation/gripper_position", Some(1))?;
                let state = [joints, gripper].concat();
                let base = parse_image(
                    obs.require("observation/exterior_image_1_left")?,
                    "observation/exterior_image_1_left",
                )?;
                let wrist = parse_image(
                    obs.require("observation/wrist_image_left")?,
                    "observation/wrist_image_left",
                )?;
                (
                    vec![base, wrist, OwnedFrame::empty()],
                    vec![true, true, false],
                    state,
                )
            }
            PolicyPreset::Libero => {
                let state = state_vector(obs, "observation/state", Some(8))?;
                let base = parse_image(obs.require("observation/image")?, "observation/image")?;
                let wrist = parse_image(
                    obs.require("observation/wrist_image")?,
                    "observation/wrist_image",
                )?;
                (
                    vec![base, wrist, OwnedFrame::empty()],
                    vec![true, true, false],
                    state,
                )
            }
            PolicyPreset::Aloha => {
                let state = state_vector(obs, "state", Some(14))?;
                let (frames, masks) = aloha_images(obs)?;
                (frames, masks, state)
            }
        };
        let model_state = match self.preset {
            PolicyPreset::Aloha => aloha_decode_state(&raw_state),
            _ => raw_state.clone(),
        };
        let normalized = self
            .stats
            .normalize_quantile(StatsKey::State, &model_state)?;
        if let Some(i) = normalized.iter().position(|v| !v.is_finite()) {
            // Only ALOHA's gripper conversion can turn a finite value into a
            // non-finite one (a linear position of 0).
            return Err(input(
                self.state_key(i),
                format!(
                    "state value {i} ({}) is not finite once converted and normalized",
                    raw_state[i]
                ),
            ));
        }
        let unpadded: Vec<f32> = normalized.iter().map(|&v| v as f32).collect();
        let mut state = unpadded.clone();
        state.resize(d, 0.0);
        let prompt = match obs.get("prompt") {
            Some(Value::Nil) => {
                return Err(input(
                    "prompt",
                    "is nil (openpi: \"Prompt is required\"); send a string or leave the key out",
                ))
            }
            Some(p) => p.text("prompt")?,
            None => self.default_prompt.clone().ok_or_else(|| {
                EngineError::Input(
                    "observation has no key `prompt` and the policy has no default prompt".into(),
                )
            })?,
        };
        Ok(PolicyInput {
            frames,
            camera_available,
            state,
            state_unpadded_normalized: unpadded,
            raw_state: raw_state.iter().map(|&v| v as f32).collect(),
            prompt,
        })
    }

    /// The model's actions `[horizon, D]` (model space, `D` the padded
    /// state's length) → robot actions `[horizon, action_dims]`.
    pub fn output(
        &self,
        input: &PolicyInput,
        model_actions: &[f32],
        horizon: usize,
    ) -> Result<Vec<f32>> {
        let d = input.state.len();
        self.check_model_dims(d)?;
        if horizon == 0 || model_actions.len() != horizon * d {
            return Err(EngineError::Input(format!(
                "{} model actions are not [{horizon}, {d}]",
                model_actions.len()
            )));
        }
        if let Some(i) = model_actions.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Numerics(format!(
                "model action {} of step {} is {}",
                i % d,
                i / d,
                model_actions[i]
            )));
        }
        // Policy.infer hands the output transforms the padded f32 state;
        // Unnormalize undoes it (and AbsoluteActions adds that, not the raw
        // state, which differs from it by float rounding).
        let mut state: Vec<f64> = input.state.iter().map(|&v| v as f64).collect();
        self.stats.unnormalize_quantile(StatsKey::State, &mut state);
        let n = self.preset.action_dims();
        let mut out = Vec::with_capacity(horizon * n);
        let mut row = vec![0.0f64; d];
        for step in model_actions.chunks_exact(d) {
            for (r, &a) in row.iter_mut().zip(step) {
                *r = a as f64;
            }
            self.stats.unnormalize_quantile(StatsKey::Actions, &mut row);
            if let Some(mask) = self.preset.relative_actions() {
                for (i, &rel) in mask.iter().enumerate() {
                    if rel {
                        row[i] += state[i];
                    }
                }
            }
            let robot = &mut row[..n];
            if self.preset == PolicyPreset::Aloha {
                aloha_encode_actions(robot);
            }
            out.extend(robot.iter().map(|&v| v as f32));
        }
        Ok(out)
    }

    /// The observation key state value `i` came from.
    fn state_key(&self, i: usize) -> &'static str {
        match self.preset {
            PolicyPreset::Droid if i < 7 => "observation/joint_position",
            PolicyPreset::Droid => "observation/gripper_position",
            PolicyPreset::Libero => "observation/state",
            PolicyPreset::Aloha => "state",
        }
    }

    /// openpi's `Unnormalize` needs the stats no wider than the model's
    /// vectors, and the robot's dims must fit in them.
    fn check_model_dims(&self, d: usize) -> Result<()> {
        let p = self.preset;
        if d < p.state_dims().max(p.action_dims()) {
            return Err(EngineError::Config(format!(
                "the model's action dim {d} is smaller than the {p} robot's (state {}, actions {})",
                p.state_dims(),
                p.action_dims()
            )));
        }
        for key in [StatsKey::State, StatsKey::Actions] {
            if self.stats.dims(key) > d {
                return Err(EngineError::Config(format!(
                    "the norm stats have {} {key:?} dims, more than the model's {d}",
                    self.stats.dims(key)
                )));
            }
        }
        Ok(())
    }
}

/// A state vector of `len` finite values (a scalar counts as one).
fn state_vector(obs: &Value, key: &str, len: Option<usize>) -> Result<Vec<f64>> {
    let (shape, v) = obs.require(key)?.numbers(key)?;
    if shape.len() > 1 {
        return Err(input(
            key,
            format!("expected a vector, got shape {shape:?}"),
        ));
    }
    if let Some(len) = len {
        if v.len() != len {
            return Err(input(
                key,
                format!("expected {len} values, got {}", v.len()),
            ));
        }
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(input(key, format!("value {i} is not finite ({})", v[i])));
    }
    Ok(v)
}

/// A camera image checked: 3-D, uint8 or float, sides in 1..=8192.
fn image_array<'a>(v: &'a Value, key: &str) -> Result<(&'a Array, DType)> {
    let Value::Array(a) = v else {
        return Err(input(
            key,
            format!("expected an image array, got {}", v.kind()),
        ));
    };
    let dtype = a.checked_dtype(key)?;
    if !(dtype.elem == Elem::U8 || dtype.is_float()) {
        return Err(input(
            key,
            format!("image dtype {} is neither uint8 nor float", a.dtype),
        ));
    }
    if a.shape.len() != 3 {
        return Err(input(
            key,
            format!("image of shape {:?} is not HWC or CHW", a.shape),
        ));
    }
    if let Some(&s) = a.shape.iter().find(|&&s| s == 0 || s > MAX_IMAGE_SIDE) {
        return Err(input(
            key,
            format!(
                "image of shape {:?}: a side of {s} is outside 1..={MAX_IMAGE_SIDE}",
                a.shape
            ),
        ));
    }
    Ok((a, dtype))
}

/// openpi's `_parse_image` (droid_policy.py, libero_policy.py): a float
/// image becomes `(255·x).astype(uint8)`; a leading dim of 3 means CHW, so
/// it is transposed to HWC (a `[3, W, 3]` HWC image reads as CHW, as in
/// openpi).
fn parse_image(v: &Value, key: &str) -> Result<OwnedFrame> {
    let (a, dtype) = image_array(v, key)?;
    let chw = a.shape[0] == 3;
    if !chw && a.shape[2] != 3 {
        return Err(input(
            key,
            format!(
                "image of shape {:?} is not HWC or CHW with 3 channels",
                a.shape
            ),
        ));
    }
    Ok(to_hwc_u8(a, dtype, chw))
}

/// openpi's `_decode_aloha` `convert_image`: always CHW.
fn aloha_image(v: &Value, key: &str) -> Result<OwnedFrame> {
    let (a, dtype) = image_array(v, key)?;
    if a.shape[0] != 3 {
        return Err(input(
            key,
            format!("ALOHA images are CHW [3, H, W], got shape {:?}", a.shape),
        ));
    }
    Ok(to_hwc_u8(a, dtype, true))
}

/// uint8 HWC from a checked 3-channel image.
fn to_hwc_u8(a: &Array, dtype: DType, chw: bool) -> OwnedFrame {
    let (h, w) = if chw {
        (a.shape[1], a.shape[2])
    } else {
        (a.shape[0], a.shape[1])
    };
    // Values first, in the array's order (a tight loop per dtype), then the layout.
    let bytes = match dtype.elem {
        Elem::U8 => std::borrow::Cow::Borrowed(a.data.as_slice()),
        _ => std::borrow::Cow::Owned(float_image_to_u8(a, dtype)),
    };
    let data = if chw {
        let plane = h * w;
        let (r, rest) = bytes.split_at(plane);
        let (g, b) = rest.split_at(plane);
        let mut out = vec![0u8; 3 * plane];
        for (((px, &r), &g), &b) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            px.copy_from_slice(&[r, g, b]);
        }
        out
    } else {
        bytes.into_owned()
    };
    OwnedFrame {
        data,
        height: h,
        width: w,
    }
}

/// `(255 * x).astype(np.uint8)` as numpy 1.26 computes it on x86: the
/// product in the array's own precision, truncated to int32 (NaN and values
/// outside int32 give int32's "indefinite" 0x80000000) and cut to its low
/// byte — so 1.004 wraps to 0 and −0.5 to 129, as openpi's server feeds them.
fn float_image_to_u8(a: &Array, dtype: DType) -> Vec<u8> {
    fn cast(product: f64) -> u8 {
        if (-2147483648.0..2147483648.0).contains(&product) {
            product as i32 as u8
        } else {
            0
        }
    }
    let be = dtype.big_endian;
    match dtype.elem {
        Elem::F16 => a
            .data
            .chunks_exact(2)
            .map(|b| {
                let b = [b[0], b[1]];
                let x = half::f16::from_bits(if be {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                });
                // numpy multiplies halves in f32 (exact here) and rounds to half.
                cast(half::f16::from_f32(x.to_f32() * 255.0).to_f64())
            })
            .collect(),
        Elem::F32 => a
            .data
            .chunks_exact(4)
            .map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                let x = if be {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                };
                cast((x * 255.0) as f64)
            })
            .collect(),
        _ => {
            let n = a.data.len() / dtype.item_size();
            (0..n).map(|i| cast(a.elem_f64(dtype, i) * 255.0)).collect()
        }
    }
}

/// ALOHA's `images` map → model frames and masks (`AlohaInputs`).
fn aloha_images(obs: &Value) -> Result<(Vec<OwnedFrame>, Vec<bool>)> {
    let images = obs.require("images")?;
    let Some(map) = images.as_map() else {
        return Err(input(
            "images",
            format!(
                "expected a map of camera names to CHW images, got {}",
                images.kind()
            ),
        ));
    };
    if let Some(name) = map
        .keys()
        .find(|k| !ALOHA_CAMERAS.iter().any(|(c, _)| c == k))
    {
        return Err(input(
            "images",
            format!("unknown camera `{name}` (cam_high, cam_low, cam_left_wrist, cam_right_wrist)"),
        ));
    }
    if !map.contains_key("cam_high") {
        return Err(EngineError::Input(
            "observation key `images` has no `cam_high` (the base camera ALOHA needs)".into(),
        ));
    }
    let mut frames = vec![
        OwnedFrame::empty(),
        OwnedFrame::empty(),
        OwnedFrame::empty(),
    ];
    let mut masks = vec![false; 3];
    for (name, slot) in ALOHA_CAMERAS {
        if let Some(img) = map.get(name) {
            // cam_low is checked as openpi converts it, then dropped.
            let frame = aloha_image(img, &format!("images/{name}"))?;
            if let Some(s) = slot {
                frames[s] = frame;
                masks[s] = true;
            }
        }
    }
    Ok((frames, masks))
}

/// `_gripper_to_angular`: Aloha's linear gripper position → pi's angular
/// space, normalized.
fn gripper_to_angular(x: f64) -> f64 {
    let linear = x * (0.05800 - 0.01844) + 0.01844;
    let (arm_length, horn_radius) = (0.036f64, 0.022f64);
    let v = (horn_radius * horn_radius + linear * linear - arm_length * arm_length)
        / (2.0 * horn_radius * linear);
    let radian = v.clamp(-1.0, 1.0).asin();
    (radian - 0.5476) / (1.6296 - 0.5476)
}

/// `_gripper_from_angular`: pi's gripper → Aloha's.
fn gripper_from_angular(x: f64) -> f64 {
    (x + 0.5476 - (-0.6213)) / (1.4910 - (-0.6213))
}

/// `_decode_state(adapt_to_pi=True)`.
fn aloha_decode_state(state: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = state
        .iter()
        .zip(ALOHA_JOINT_FLIP)
        .map(|(x, f)| f * x)
        .collect();
    for g in [6, 13] {
        s[g] = gripper_to_angular(s[g]);
    }
    s
}

/// `_encode_actions(adapt_to_pi=True)` of one action row.
fn aloha_encode_actions(row: &mut [f64]) {
    for (x, f) in row.iter_mut().zip(ALOHA_JOINT_FLIP) {
        *x *= f;
    }
    for g in [6, 13] {
        row[g] = gripper_from_angular(row[g]);
    }
}
