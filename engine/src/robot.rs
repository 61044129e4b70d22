//! A robot's call end to end, as openpi's policy pipeline runs it
//! (OPENPI.md §1): an observation map in a preset's keys → the policy's
//! input transform (cameras, masks, state, quantile normalization) → this
//! call's instruction ids (the checkpoint's SentencePiece model in the
//! prompt format the checkpoint wants; π0.5's discrete state changes them
//! every call) → an engine step on the camera frames as they came →
//! the policy's output transform (robot units, `[H, D_robot]`).
//!
//! The engine call itself is the caller's ([`RobotCall::observation`] into
//! [`crate::Episode::step`] or a batch), so a server can step many robots
//! in one submission.

use crate::call::{ActionChunk, Frame, Observation};
use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::policy::{Policy, PolicyInput};
use crate::prompt::{encode_prompt, PromptFormat};
use crate::tokenizer::Tokenizer;
use crate::value::Value;

/// A policy preset, the checkpoint's tokenizer and prompt format, for one
/// checkpoint's sizes.
pub struct Robot {
    policy: Policy,
    tokenizer: Tokenizer,
    format: PromptFormat,
    config: ModelConfig,
}

/// One call's inputs, prepared: the policy's input and the call's ids.
#[derive(Clone, Debug)]
pub struct RobotCall {
    pub input: PolicyInput,
    /// The instruction ids (BOS first, at most S).
    pub ids: Vec<u32>,
    /// Set when the prompt was cut to the instruction slots (openpi's
    /// warning), for the caller to show.
    pub warning: Option<String>,
}

impl Robot {
    /// `format`: the prompt format (`None`: the preset's — `pi05-state` for
    /// DROID and ALOHA, `text` for LIBERO — or `text` for a D²-VLA
    /// checkpoint, whose state goes to its state token and whose prompt is
    /// the task only). The tokenizer's ids must fit the checkpoint's
    /// vocabulary.
    pub fn new(
        policy: Policy,
        tokenizer: Tokenizer,
        format: Option<PromptFormat>,
        config: &ModelConfig,
    ) -> Result<Robot> {
        tokenizer.check_vocab(config.vlm.vocab)?;
        let format = match (format, config.state_token) {
            (Some(PromptFormat::Pi05State), true) => {
                return Err(EngineError::Config(
                    "a D²-VLA checkpoint (with state_proj) takes the task text only: its state goes to the state token (use the text prompt format)"
                        .into(),
                ))
            }
            (Some(f), _) => f,
            (None, true) => PromptFormat::Text,
            (None, false) => policy.preset().prompt_format().parse()?,
        };
        Ok(Robot {
            policy,
            tokenizer,
            format,
            config: config.clone(),
        })
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    pub fn format(&self) -> PromptFormat {
        self.format
    }

    /// The policy's input transform and the call's ids. Bad input is an
    /// error naming the key; nothing is stepped.
    pub fn prepare(&self, obs: &Value) -> Result<RobotCall> {
        let input = self.policy.input(obs, self.config.action_dim)?;
        let prompt = encode_prompt(
            &self.tokenizer,
            self.format,
            &input.prompt,
            Some(&input.state_unpadded_normalized),
            self.config.instruction_slots,
        )?;
        Ok(RobotCall {
            warning: prompt.warning(),
            ids: prompt.ids,
            input,
        })
    }

    /// The call's actions in robot units, `[H, D_robot]` (all `H`; a client
    /// executes the first `E`).
    pub fn finish(&self, call: &RobotCall, chunk: &ActionChunk) -> Result<Vec<f32>> {
        self.policy
            .output(&call.input, &chunk.actions, self.config.action_horizon)
    }

    /// Robot-unit actions per row.
    pub fn action_dims(&self) -> usize {
        self.policy.preset().action_dims()
    }
}

impl RobotCall {
    /// The engine's observation: the frames as they came, the masks, the
    /// normalized state, the call's ids.
    pub fn observation(&self) -> Observation<'_> {
        let frames = self
            .input
            .frames
            .iter()
            .map(|f| Frame::new(&f.data, f.height, f.width))
            .collect();
        Observation::frames(frames, &self.input.camera_available, &self.input.state)
            .with_prompt(&self.ids)
    }
}
