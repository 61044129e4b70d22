//! The kernel families' tests, one module a family (and the GPU plumbing's),
//! in one test binary: one device per backend and one set of compiled
//! pipelines shared by every test (with Mesa's shader cache off, compiling
//! pipelines is most of the suite's time). `cargo test --test kernels gemm::`
//! runs one family.

#[path = "../common/mod.rs"]
mod common;

mod attention;
mod backward;
mod elementwise;
mod embed;
mod gemm;
mod gpu;
mod kv_residual;
mod mha;
mod norm;
mod patch;
mod resize;
mod score;
mod select;
mod shaders;
mod slots;
mod softmax;
mod time;
