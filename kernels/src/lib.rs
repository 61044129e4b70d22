//! d2vla's GPU kernels: the context ([`Gpu`]), typed device tensors
//! ([`Tensor`]), and one module per kernel family, each with its pipelines,
//! its typed dispatch and its CPU reference.

pub mod attention;
pub mod dispatch;
pub mod elementwise;
pub mod embed;
pub mod error;
pub mod gemm;
pub mod gpu;
pub mod kv_residual;
pub mod mha;
pub mod norm;
pub mod patch;
pub mod score;
pub mod select;
pub mod shaders;
pub mod slot;
pub mod softmax;
pub mod tensor;
pub mod time;

pub use dispatch::{run, Dispatch, StageTimer};
pub use error::{Error, Result};
pub use gemm::{Epilogue, GemmVariant};
pub use gpu::{enumerate_adapters, AdapterSummary, Gpu, GpuOptions};
pub use slot::{Offset, SlotOffset};
pub use tensor::{DType, Readback, RowPadding, Tensor};

use dispatch::PipelineCache;

/// The kernels of one device: the variants chosen for its adapter and the
/// pipelines built so far. Build it once; pipelines are compiled on first use
/// and kept.
pub struct Kernels {
    gpu: Gpu,
    cache: PipelineCache,
    gemm_variant: GemmVariant,
    /// Bound where a kernel's optional input is absent.
    dummy: Tensor,
}

impl Kernels {
    /// Chooses each family's variant from the adapter. `D2VLA_GEMM`
    /// (`sg`, `rb`, `tiled`) overrides the GEMM choice.
    pub fn new(gpu: &Gpu) -> Result<Self> {
        let mut variant = GemmVariant::for_gpu(gpu);
        if let Ok(name) = std::env::var("D2VLA_GEMM") {
            variant = GemmVariant::from_name(&name).ok_or_else(|| Error::Invalid {
                op: "D2VLA_GEMM",
                detail: format!("unknown GEMM variant '{name}' (sg, rb or tiled)"),
            })?;
        }
        Kernels {
            gpu: gpu.clone(),
            cache: PipelineCache::default(),
            gemm_variant: GemmVariant::RegisterBlocked,
            dummy: Tensor::zeros(gpu, &[4], DType::F32)?,
        }
        .with_gemm_variant(variant)
    }

    /// Forces a GEMM variant (benches and tests compare them).
    pub fn with_gemm_variant(mut self, variant: GemmVariant) -> Result<Self> {
        if variant == GemmVariant::Subgroup && self.gpu.subgroup_size() != Some(8) {
            return Err(Error::Invalid {
                op: "GEMM variant",
                detail: "the subgroup GEMM needs subgroups of exactly 8 lanes".into(),
            });
        }
        self.gemm_variant = variant;
        Ok(self)
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }
    pub fn gemm_variant(&self) -> GemmVariant {
        self.gemm_variant
    }

    pub(crate) fn pipeline(
        &self,
        shader: &shaders::Shader,
        entry: &str,
        constants: &[(&str, f64)],
    ) -> Result<wgpu::ComputePipeline> {
        self.cache.get(&self.gpu, shader, entry, constants)
    }

    pub(crate) fn pipeline_with_layout(
        &self,
        shader: &shaders::Shader,
        entry: &str,
        constants: &[(&str, f64)],
        layout: &[dispatch::Binding],
    ) -> Result<wgpu::ComputePipeline> {
        self.cache
            .get_with_layout(&self.gpu, shader, entry, constants, Some(layout))
    }
}
