//! Where the demo's and the bench's calls get their inputs, and the flags
//! that choose it (`--tokenizer`, `--prompt`, `--prompt-format`,
//! `--policy`, `--norm-stats`; `replay` takes them too):
//!
//! - no flags: the synthetic scene in model space, fixed made-up ids;
//! - `--tokenizer` (and `--prompt`): the prompt tokenized as openpi does,
//!   every call (the `pi05-state` format puts that call's state in it);
//! - `--policy` with `--norm-stats` and `--tokenizer`: what a robot of that
//!   preset sends — the scene's frames as uint8 at the preset's camera size
//!   under its observation keys, a state in robot units — through the
//!   policy's transforms, the GPU resize and the tokenizer, with robot-unit
//!   actions back ([`d2vla::engine::robot`]).

use std::path::PathBuf;

use d2vla::engine::prompt::{encode_prompt, PromptFormat};
use d2vla::engine::robot::{Robot, RobotCall};
use d2vla::engine::{
    ActionChunk, Array, EpisodeFile, ModelConfig, NormStats, Observation, Policy, PolicyInput,
    PolicyPreset, Prompts, ReplayOutput, StatsKey, Tokenizer, Value,
};

use super::failure::{fail, Res};
use super::scene::{state, Scene};

/// The task text when `--tokenizer` is given without `--prompt`.
pub const DEFAULT_PROMPT: &str = "pick up the red disc";

/// The made-up ids of the demo's prompt without a tokenizer.
pub const FIXED_IDS: [u32; 5] = [2, 17, 101, 45, 9];

#[derive(clap::Args, Clone, Debug, Default)]
pub struct InputArgs {
    /// The checkpoint's SentencePiece model (openpi: paligemma_tokenizer.model): the prompt is tokenized every call.
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// The task text [default: "pick up the red disc"]; needs --tokenizer.
    #[arg(long)]
    pub prompt: Option<String>,
    /// How the prompt is laid out [default: the policy's, else text; text for D²-VLA checkpoints].
    #[arg(long, value_parser = ["text", "pi05-state"])]
    pub prompt_format: Option<String>,
    /// openpi policy preset whose observations the calls send (droid, libero, aloha); needs --norm-stats and --tokenizer.
    #[arg(long, value_parser = ["droid", "libero", "aloha"])]
    pub policy: Option<String>,
    /// openpi's norm_stats.json of the checkpoint, for --policy.
    #[arg(long)]
    pub norm_stats: Option<PathBuf>,
}

/// The calls' source of inputs.
pub enum Source {
    /// The scene in model space, the same ids every call.
    Fixed(Vec<u32>),
    /// The scene in model space, the prompt tokenized every call.
    Tokenized {
        tokenizer: Tokenizer,
        format: PromptFormat,
        prompt: String,
    },
    /// A robot of a preset: observation maps through the policy.
    Robot(Box<Robot>),
}

/// One call's inputs, owned.
pub struct CallInputs {
    images: Vec<f32>,
    cams: Vec<bool>,
    state: Vec<f32>,
    ids: Option<Vec<u32>>,
    robot: Option<RobotCall>,
    /// A cut prompt's warning.
    pub warning: Option<String>,
}

impl CallInputs {
    pub fn observation(&self) -> Observation<'_> {
        if let Some(call) = &self.robot {
            return call.observation();
        }
        let o = Observation::new(&self.images, &self.cams, &self.state);
        match &self.ids {
            Some(ids) => o.with_prompt(ids),
            None => o,
        }
    }

    /// The cameras the call sees.
    pub fn cameras(&self) -> &[bool] {
        match &self.robot {
            Some(call) => &call.input.camera_available,
            None => &self.cams,
        }
    }
}

impl InputArgs {
    /// The source the flags name, for a checkpoint of `cfg`.
    pub fn source(&self, cfg: &ModelConfig) -> Res<Source> {
        let format: Option<PromptFormat> =
            self.prompt_format.as_deref().map(str::parse).transpose()?;
        let tokenizer = self.tokenizer.as_deref().map(Tokenizer::load).transpose()?;
        match (&self.policy, &self.norm_stats) {
            (Some(_), None) => {
                return fail("--policy needs --norm-stats (openpi's norm_stats.json)")
            }
            (None, Some(_)) => return fail("--norm-stats is for --policy"),
            _ => {}
        }
        if self.prompt.is_some() && tokenizer.is_none() {
            return fail("--prompt needs --tokenizer (the checkpoint's SentencePiece model)");
        }
        if let (Some(preset), Some(stats)) = (&self.policy, &self.norm_stats) {
            let Some(tokenizer) = tokenizer else {
                return fail(
                    "--policy needs --tokenizer: the robot's prompt is tokenized every call",
                );
            };
            let preset: PolicyPreset = preset.parse()?;
            let policy = Policy::new(preset, NormStats::load(stats)?)?.with_default_prompt(Some(
                self.prompt.clone().unwrap_or_else(|| DEFAULT_PROMPT.into()),
            ));
            return Ok(Source::Robot(Box::new(Robot::new(
                policy, tokenizer, format, cfg,
            )?)));
        }
        match tokenizer {
            None => Ok(Source::Fixed(FIXED_IDS.to_vec())),
            Some(tokenizer) => {
                tokenizer.check_vocab(cfg.vlm.vocab)?;
                let format = format.unwrap_or(PromptFormat::Text);
                if format == PromptFormat::Pi05State && cfg.state_token {
                    return fail("a D²-VLA checkpoint (with state_proj) takes the task text only: use --prompt-format text");
                }
                Ok(Source::Tokenized {
                    tokenizer,
                    format,
                    prompt: self.prompt.clone().unwrap_or_else(|| DEFAULT_PROMPT.into()),
                })
            }
        }
    }
}

/// The robot's camera size (height, width) and layout per preset: what
/// its clients send (DROID's and LIBERO's examples send HWC; ALOHA CHW).
fn camera(preset: PolicyPreset) -> (usize, usize, bool) {
    match preset {
        PolicyPreset::Droid => (180, 320, false),
        PolicyPreset::Libero => (256, 256, false),
        PolicyPreset::Aloha => (480, 640, true),
    }
}

/// Call `call`'s observation map as a robot of `preset` sends it: the
/// scene's cameras under the preset's keys (a dropped-out camera missing),
/// a state swinging between the stats' quantiles, the prompt.
pub fn robot_observation(
    preset: PolicyPreset,
    stats: &NormStats,
    scene: &Scene,
    call: usize,
    prompt: &str,
) -> Value {
    let (h, w, chw) = camera(preset);
    let image = |c: usize| {
        let hwc = scene.frame_u8(c, call, h, w);
        let (shape, data) = match chw {
            false => (vec![h, w, 3], hwc),
            true => {
                let mut out = vec![0u8; hwc.len()];
                for (i, px) in hwc.chunks_exact(3).enumerate() {
                    for ch in 0..3 {
                        out[ch * h * w + i] = px[ch];
                    }
                }
                (vec![3, h, w], out)
            }
        };
        Value::Array(Array::from_u8(shape, &data))
    };
    // A slow swing in normalized units, unnormalized with the stats.
    let n = preset.state_dims();
    let mut raw: Vec<f64> = (0..n)
        .map(|j| 0.6 * (0.35 * call as f64 + j as f64 * 0.8).sin())
        .collect();
    stats.unnormalize_quantile(StatsKey::State, &mut raw);
    let raw32: Vec<f32> = raw.iter().map(|&v| v as f32).collect();
    let array = |v: &[f32]| Value::Array(Array::from_f32(vec![v.len()], v));
    let available = scene.available(call);
    let mut entries: Vec<(String, Value)> = vec![("prompt".into(), Value::str(prompt))];
    match preset {
        PolicyPreset::Droid => {
            entries.push(("observation/exterior_image_1_left".into(), image(0)));
            entries.push(("observation/wrist_image_left".into(), image(1)));
            entries.push(("observation/joint_position".into(), array(&raw32[..7])));
            entries.push(("observation/gripper_position".into(), array(&raw32[7..8])));
        }
        PolicyPreset::Libero => {
            entries.push(("observation/image".into(), image(0)));
            entries.push(("observation/wrist_image".into(), image(1)));
            entries.push(("observation/state".into(), array(&raw32)));
        }
        PolicyPreset::Aloha => {
            let mut images = vec![
                ("cam_high".to_string(), image(0)),
                ("cam_left_wrist".into(), image(1)),
            ];
            if available.get(2).copied().unwrap_or(true) {
                images.push(("cam_right_wrist".into(), image(2)));
            }
            entries.push(("images".into(), Value::map(images)));
            entries.push(("state".into(), array(&raw32)));
        }
    }
    Value::map(entries)
}

impl Source {
    /// The ids the episode starts with.
    pub fn first_ids(&self, cfg: &ModelConfig) -> Res<Vec<u32>> {
        match self {
            Source::Fixed(ids) => Ok(ids.clone()),
            _ => Ok(self.call(cfg, &Scene::new(cfg), 0)?.ids_or_empty()),
        }
    }

    /// Call `call`'s inputs.
    pub fn call(&self, cfg: &ModelConfig, scene: &Scene, call: usize) -> Res<CallInputs> {
        let model_space = |ids: Option<Vec<u32>>, warning| {
            let (images, cams) = scene.frame(call);
            CallInputs {
                images,
                cams,
                state: state(cfg, call),
                ids,
                robot: None,
                warning,
            }
        };
        match self {
            Source::Fixed(_) => Ok(model_space(None, None)),
            Source::Tokenized {
                tokenizer,
                format,
                prompt,
            } => {
                // The demo's state is normalized already; its joints are the first 8 values.
                let st = state(cfg, call);
                let joints = &st[..cfg.action_dim.min(8)];
                let p = encode_prompt(
                    tokenizer,
                    *format,
                    prompt,
                    Some(joints),
                    cfg.instruction_slots,
                )?;
                Ok(model_space(Some(p.ids.clone()), p.warning()))
            }
            Source::Robot(robot) => {
                let policy = robot.policy();
                let obs = robot_observation(
                    policy.preset(),
                    policy.norm_stats(),
                    scene,
                    call,
                    policy_prompt(policy),
                );
                let prepared = robot.prepare(&obs)?;
                Ok(CallInputs {
                    images: Vec::new(),
                    cams: Vec::new(),
                    state: Vec::new(),
                    ids: None,
                    warning: prepared.warning.clone(),
                    robot: Some(prepared),
                })
            }
        }
    }

    /// A call's actions in robot units (`[H, D_robot]`) with a robot source.
    pub fn robot_actions(&self, inputs: &CallInputs, chunk: &ActionChunk) -> Res<Option<Vec<f32>>> {
        match (self, &inputs.robot) {
            (Source::Robot(robot), Some(call)) => Ok(Some(robot.finish(call, chunk)?)),
            _ => Ok(None),
        }
    }

    /// One line on what the calls send.
    pub fn describe(&self) -> String {
        match self {
            Source::Fixed(ids) => format!("prompt: fixed made-up ids {ids:?}"),
            Source::Tokenized { format, prompt, .. } => {
                format!("prompt \"{prompt}\" tokenized every call ({format} format)")
            }
            Source::Robot(robot) => {
                let p = robot.policy().preset();
                let (h, w, chw) = camera(p);
                format!(
                    "{p} robot: {}×{} uint8 {} frames resized on the GPU, prompt \"{}\" ({} format), {} robot action dims",
                    h,
                    w,
                    if chw { "CHW" } else { "HWC" },
                    policy_prompt(robot.policy()),
                    robot.format(),
                    robot.action_dims()
                )
            }
        }
    }
}

impl CallInputs {
    fn ids_or_empty(&self) -> Vec<u32> {
        match (&self.robot, &self.ids) {
            (Some(call), _) => call.ids.clone(),
            (None, Some(ids)) => ids.clone(),
            (None, None) => FIXED_IDS.to_vec(),
        }
    }
}

/// The task text the robot source sends.
fn policy_prompt(policy: &Policy) -> &str {
    policy.default_prompt().unwrap_or(DEFAULT_PROMPT)
}

/// `replay`'s flags: with `--tokenizer` and `--prompt`, every call's
/// `prompt_tokens` become the text tokenized (the `pi05-state` format with
/// that call's state, cut to the robot's state length, which `--policy`
/// names); with `--policy` and `--norm-stats`, the policy that turns the
/// actions into robot units (returned).
pub fn replay_inputs(
    args: &InputArgs,
    file: &mut EpisodeFile,
    cfg: &ModelConfig,
) -> Res<Option<Policy>> {
    let policy = match (&args.policy, &args.norm_stats) {
        (Some(p), Some(stats)) => Some(Policy::new(p.parse()?, NormStats::load(stats)?)?),
        (None, None) => None,
        (Some(_), None) => return fail("--policy needs --norm-stats (openpi's norm_stats.json)"),
        (None, Some(_)) => return fail("--norm-stats is for --policy"),
    };
    let tokenizer = args.tokenizer.as_deref().map(Tokenizer::load).transpose()?;
    match (&tokenizer, &args.prompt) {
        (None, Some(_)) => {
            return fail("--prompt needs --tokenizer (the checkpoint's SentencePiece model)")
        }
        (Some(_), None) => return fail(
            "replay --tokenizer needs --prompt: the text that replaces the file's prompt_tokens",
        ),
        _ => {}
    }
    if let (Some(tok), Some(text)) = (&tokenizer, &args.prompt) {
        tok.check_vocab(cfg.vlm.vocab)?;
        let format: PromptFormat = match (&args.prompt_format, &policy) {
            (Some(f), _) => f.parse()?,
            (None, Some(p)) if !cfg.state_token => p.preset().prompt_format().parse()?,
            _ => PromptFormat::Text,
        };
        if format == PromptFormat::Pi05State && cfg.state_token {
            return fail("a D²-VLA checkpoint (with state_proj) takes the task text only: use --prompt-format text");
        }
        let n = match (format, &policy) {
            (PromptFormat::Pi05State, Some(p)) => p.preset().state_dims(),
            (PromptFormat::Pi05State, None) => {
                return fail("replay --prompt-format pi05-state needs --policy: the prompt digitizes the robot's state, whose length the preset names")
            }
            (PromptFormat::Text, _) => 0,
        };
        let mut ids = Vec::with_capacity(file.calls);
        for call in 0..file.calls {
            let state = &file.state[call * file.dim..][..n.min(file.dim)];
            let p = encode_prompt(tok, format, text, Some(state), cfg.instruction_slots)?;
            if let Some(w) = p.warning() {
                eprintln!("warning: call {call}: {w}");
            }
            ids.push(p.ids);
        }
        file.prompts = Prompts::PerCall {
            ids,
            width: cfg.instruction_slots,
        };
    }
    Ok(policy)
}

/// `actions_robot`: each call's model actions through the policy's output
/// transform (unnormalized, relative dims plus that call's state, the
/// robot's dims), `[calls, H, D_robot]`.
pub fn robot_actions(
    policy: &Policy,
    file: &EpisodeFile,
    out: &ReplayOutput,
) -> Res<(usize, Vec<f32>)> {
    let per = out.horizon * out.dim;
    let mut values = Vec::with_capacity(out.calls * out.horizon * policy.preset().action_dims());
    for call in 0..out.calls {
        let input = PolicyInput {
            frames: Vec::new(),
            camera_available: Vec::new(),
            state: file.state[call * file.dim..(call + 1) * file.dim].to_vec(),
            state_unpadded_normalized: Vec::new(),
            raw_state: Vec::new(),
            prompt: String::new(),
        };
        let actions = &out.actions[call * per..(call + 1) * per];
        values.extend(policy.output(&input, actions, out.horizon)?);
    }
    Ok((policy.preset().action_dims(), values))
}
