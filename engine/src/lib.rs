//! The d2vla engine: config, checkpoint loading, model blocks, ring-buffer
//! memories, read views, slow and fast passes and the episode API, built on
//! [`d2vla_kernels`]. The kernel layer is what exists today; the model and
//! engine come with the issues that follow it.

pub use d2vla_kernels as kernels;
