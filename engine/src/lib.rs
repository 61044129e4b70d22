//! The d2vla engine: config, checkpoint loading, model blocks, ring-buffer
//! memories, read views, slow and fast passes and the episode API, built on
//! [`d2vla_kernels`].

pub mod checkpoint;
pub mod config;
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
pub mod reference;
pub mod replay;
pub mod robot;
mod slow_pass;
pub mod tokenizer;
pub mod value;

pub use checkpoint::{
    checkpoint_header, init_checkpoint, write_checkpoint, Checkpoint, StoreDType,
};
pub use config::ModelConfig;
pub use d2vla_kernels as kernels;
pub use episode::{
    ActionChunk, CallKind, DispatchTime, Engine, Episode, Frame, Images, LoadTimes, MemoryReport,
    Observation, Profile, RobotChunk, MAX_FRAME_SIDE, WARM_UP_ENV,
};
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
