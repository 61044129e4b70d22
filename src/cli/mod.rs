//! What the tool's commands share: the error they report, the adapter and
//! checkpoint they open, the figures they print, and the demo's scene and
//! input flags.

pub mod adapter;
pub mod checkpoints;
pub mod failure;
pub mod flags;
pub mod inputs;
pub mod report;
pub mod scene;
