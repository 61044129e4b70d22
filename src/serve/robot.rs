//! TEMPORARY shim of the lead's `engine::robot` (common.md, "Update"), with
//! its agreed signatures, until main has the tokenizer, the GPU resize and
//! `Robot`: the prompt is encoded byte by byte into the vocabulary (not
//! SentencePiece) and frames are resized on the CPU by nearest neighbour
//! into model-space images (not openpi's resize). The server and its tests
//! only rely on the interface; replace this file with the real `Robot`
//! after the merge.

use std::path::Path;

use crate::engine::config::ModelConfig;
use crate::engine::{ActionChunk, EngineError, Observation, Policy, PolicyInput, Result, Value};

/// A policy preset with the checkpoint's tokenizer.
#[derive(Clone, Debug)]
pub struct Robot {
    policy: Policy,
}

/// One call, prepared: the policy's inputs, this call's prompt ids.
#[derive(Clone, Debug)]
pub struct RobotCall {
    pub input: PolicyInput,
    pub ids: Vec<u32>,
    /// Set when the prompt was cut to the instruction slots.
    pub warning: Option<String>,
    images: Vec<f32>,
}

impl Robot {
    pub fn new(policy: Policy, _tokenizer: Option<&Path>) -> Result<Robot> {
        Ok(Robot { policy })
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    pub fn prepare(&self, cfg: &ModelConfig, obs: &Value) -> Result<RobotCall> {
        let input = self.policy.input(obs, cfg.action_dim)?;
        let vocab = cfg.vlm.vocab as u32;
        let mut ids = vec![1u32];
        ids.extend(
            input
                .prompt
                .trim()
                .bytes()
                .map(|b| 3 + b as u32 % (vocab - 3)),
        );
        let warning = (ids.len() > cfg.instruction_slots).then(|| {
            format!(
                "the prompt's {} tokens were cut to {}",
                ids.len(),
                cfg.instruction_slots
            )
        });
        ids.truncate(cfg.instruction_slots);
        let side = cfg.vision.image_size;
        let mut images = Vec::with_capacity(cfg.cameras * 3 * side * side);
        for f in &input.frames {
            for c in 0..3 {
                for y in 0..side {
                    for x in 0..side {
                        if f.height == 0 {
                            images.push(-1.0);
                            continue;
                        }
                        let (sy, sx) = (y * f.height / side, x * f.width / side);
                        let b = f.data[(sy * f.width + sx) * 3 + c];
                        images.push(b as f32 / 255.0 * 2.0 - 1.0);
                    }
                }
            }
        }
        if input.frames.len() != cfg.cameras {
            return Err(EngineError::Input(format!(
                "{} frames for {} cameras",
                input.frames.len(),
                cfg.cameras
            )));
        }
        Ok(RobotCall {
            input,
            ids,
            warning,
            images,
        })
    }

    pub fn finish(&self, call: &RobotCall, chunk: &ActionChunk) -> Result<Vec<f32>> {
        let horizon = chunk.actions.len() / call.input.state.len();
        self.policy.output(&call.input, &chunk.actions, horizon)
    }
}

impl RobotCall {
    pub fn observation(&self) -> Observation<'_> {
        Observation::new(
            &self.images,
            &self.input.camera_available,
            &self.input.state,
        )
        .with_prompt(&self.ids)
    }
}
