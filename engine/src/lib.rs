//! The d2vla engine: config, checkpoint loading, model blocks, ring-buffer
//! memories, read views, slow and fast passes and the episode API, built on
//! [`d2vla_kernels`].

mod call;
pub mod checkpoint;
pub mod config;
mod engine;
pub mod episode;
pub mod error;
mod fast_pass;
pub mod layout;
mod memory;
pub mod model;
pub mod norm_stats;
pub mod options;
pub mod policy;
pub mod progress;
pub mod prompt;
mod readout;
#[cfg(any(test, feature = "reference"))]
pub mod reference;
pub mod replay;
pub mod robot;
pub mod rtc;
mod rtc_pass;
mod slow_pass;
pub mod tokenizer;
pub mod value;

pub use call::{ActionChunk, CallKind, Frame, Images, Observation, RobotChunk, MAX_FRAME_SIDE};
pub use checkpoint::{
    checkpoint_header, init_checkpoint, write_checkpoint, Checkpoint, StoreDType,
};
pub use config::ModelConfig;
pub use d2vla_kernels as kernels;
pub use engine::{DispatchTime, Engine, LoadTimes, Profile, WARM_UP_ENV};
pub use episode::{Episode, MemoryReport};
pub use error::{EngineError, Result};
pub use norm_stats::{NormStats, StatsKey};
pub use options::{EngineOptions, Mode, PerConsumer};
pub use policy::{OwnedFrame, Policy, PolicyInput, PolicyPreset};
pub use progress::Progress;
pub use prompt::{encode_prompt, Prompt, PromptFormat};
pub use replay::{replay, EpisodeFile, EpisodeImages, Prompts, ReplayOutput, Trace};
pub use robot::{Robot, RobotCall};
pub use tokenizer::Tokenizer;
pub use value::{Array, Value};
