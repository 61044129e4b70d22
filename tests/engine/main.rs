//! The engine's tests (episodes, the model, replay, warm-up, checkpoints,
//! quantized weights and `d2vla plan`, policies, the tokenizer) in one test
//! binary: one device per backend and one set of compiled pipelines shared
//! by every engine a test loads. `cargo test --test engine replay::` runs
//! one module.

#[path = "../common/mod.rs"]
mod common;

mod checkpoint;
mod episode;
mod model;
mod plan;
mod policy;
mod quant;
mod replay;
mod rtc;
mod rtc_gpu;
mod tokenizer;
mod warm_up;
