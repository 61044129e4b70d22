//! The model's blocks on the GPU, built from the kernels and recorded once
//! as fixed dispatch lists over buffers that never move (SPEC §1, §2, §6):
//!
//! - [`siglip::Siglip`]: images `[C, 3, side, side]` → visual tokens `[C·T, W_vlm]`;
//! - [`prefill::Prefill`]: the VLM over one observation block against a read
//!   view, writing every layer's raw K/V into a ring slot and summing the
//!   attention statistics `ā`;
//! - [`expert::ExpertSolve`]: the action expert's velocity and the whole
//!   Euler solve against a read view, with `ā` summed over the steps;
//! - [`adapter::Adapter`]: the dynamic feature adapter refining the complete
//!   slow anchor into a fast-memory slot.
//!
//! The blocks are made of named parts ([`parts`]: a Gemma layer, a Gemma
//! attention, a pre-LN encoder layer, a GeGLU MLP, …) built by checkpoint
//! names. Each block owns its named scratch tensors and exposes its inputs
//! and outputs as tensors; a call writes inputs, replays the recorded
//! dispatches and reads back only what it needs.

pub mod adapter;
pub mod expert;
pub mod expert_rtc;
pub mod gemma;
pub mod kv;
pub mod parts;
pub mod plan;
pub mod prefill;
pub mod siglip;
pub mod weights;

use d2vla_kernels::{run, DType, Dispatch, Gpu, Kernels, Tensor};

use crate::config::ModelConfig;
use crate::error::Result;
pub use kv::KvRing;
pub use weights::{GpuWeights, WeightSource};

/// How the model is held on the device.
#[derive(Clone, Copy, Debug)]
pub struct ModelOptions {
    /// Matmul weights and the token table: `BF16` (default, half the
    /// memory and bandwidth) or `F32`.
    pub matmul_dtype: DType,
    /// RMSNorms fused into the GEMM after them (`Some(true)`), or run as
    /// kernels of their own (`Some(false)`); `None`: the kernels' choice
    /// (`D2VLA_KERNELS=norm_fusion=gemm|apart`; fused by default except on llvmpipe through GL).
    pub fuse_norms: Option<bool>,
}

impl Default for ModelOptions {
    fn default() -> Self {
        ModelOptions {
            matmul_dtype: DType::BF16,
            fuse_norms: None,
        }
    }
}

/// The model on one device: its config, kernels and weights.
pub struct Model {
    pub config: ModelConfig,
    pub kernels: Kernels,
    pub weights: GpuWeights,
}

impl Model {
    /// Uploads the weights of `src` (a checkpoint or host weights), with a
    /// progress bar on stderr while a large one uploads (only when stderr is
    /// a terminal).
    pub fn load(gpu: &Gpu, src: &dyn WeightSource, opts: ModelOptions) -> Result<Self> {
        // Counted as the f32 values the upload reads, whatever the file's dtype.
        let total = crate::layout::tensor_specs(src.config())
            .iter()
            .map(|t| t.numel() as u64 * 4)
            .sum();
        let bar = crate::progress::Progress::new("uploading weights", total);
        let model = Self::load_with_progress(gpu, src, opts, |b| bar.advance(b))?;
        bar.finish();
        Ok(model)
    }

    /// [`Model::load`], telling `progress` the bytes read after each tensor.
    pub fn load_with_progress(
        gpu: &Gpu,
        src: &dyn WeightSource,
        opts: ModelOptions,
        progress: impl FnMut(u64),
    ) -> Result<Self> {
        let config = src.config().clone();
        config.validate()?;
        let mut kernels = Kernels::new(gpu)?;
        if let Some(on) = opts.fuse_norms {
            kernels = kernels.with_fused_norms(on);
        }
        let weights = GpuWeights::upload(gpu, src, opts.matmul_dtype, progress)?;
        Ok(Model {
            config,
            kernels,
            weights,
        })
    }

    pub fn gpu(&self) -> &Gpu {
        self.kernels.gpu()
    }

    pub(crate) fn eps(&self) -> f32 {
        self.config.norm_eps as f32
    }

    pub(crate) fn w(&self, name: &str) -> Result<&Tensor> {
        self.weights.get(name)
    }

    pub(crate) fn f32(&self, shape: &[usize]) -> Result<Tensor> {
        Ok(Tensor::zeros(self.gpu(), shape, DType::F32)?)
    }

    pub(crate) fn u32(&self, shape: &[usize]) -> Result<Tensor> {
        Ok(Tensor::zeros(self.gpu(), shape, DType::U32)?)
    }
}

/// A recorded list of dispatches, replayed as one submission.
#[derive(Default)]
pub struct Pass {
    pub dispatches: Vec<Dispatch>,
}

impl Pass {
    pub fn push(&mut self, d: Dispatch) {
        self.dispatches.push(d);
    }
    pub fn extend(&mut self, ds: Vec<Dispatch>) {
        self.dispatches.extend(ds);
    }
    pub fn append(&mut self, other: Pass) {
        self.dispatches.extend(other.dispatches);
    }
    pub fn refs(&self) -> Vec<&Dispatch> {
        self.dispatches.iter().collect()
    }
    /// Submits the dispatches and waits.
    pub fn run(&self, gpu: &Gpu) -> Result<()> {
        Ok(run(gpu, &self.refs())?)
    }
    pub fn len(&self) -> usize {
        self.dispatches.len()
    }
    pub fn is_empty(&self) -> bool {
        self.dispatches.is_empty()
    }
}
