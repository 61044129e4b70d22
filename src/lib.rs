//! d2vla: an inference engine for dual-memory, dual-frequency
//! vision-language-action policies (D²-VLA on π0.5), written as WGSL compute
//! kernels on wgpu. This crate is the facade over the workspace's crates and
//! the `d2vla` command-line tool.
//!
//! The README follows; its example is compiled as a doctest.
#![doc = include_str!("../README.md")]

pub use d2vla_engine as engine;
pub use d2vla_kernels as kernels;
