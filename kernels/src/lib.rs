//! d2vla's GPU kernels: the context ([`Gpu`]), typed device tensors
//! ([`Tensor`]), and one module per kernel family, each with its pipelines,
//! its typed dispatch and its CPU reference.
//!
//! One source for every GPU constant:
//! - uniform structs are defined once, in Rust ([`uniforms`]'s `uniform!`),
//!   and a unit test checks every shader module's WGSL struct against them
//!   through naga (names, offsets, sizes, types);
//! - numbers host and shader share (tile sizes, rows per workgroup,
//!   epilogue codes, sentinels, array bounds) are Rust constants whose WGSL
//!   `const`s are generated into the module source ([`shader`]);
//! - per-adapter choices (versions, lanes) are made once per device, in
//!   [`KernelChoice`] (one variable, `D2VLA_KERNELS`, overrides them; see
//!   [`choice`]), and reach the shaders as `override` constants set when
//!   pipelines are built;
//! - ring slots can be data instead of constants ([`slot`]).

#[macro_use]
pub mod uniforms;

pub mod attention;
pub mod choice;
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
pub mod resize;
pub mod score;
pub mod select;
pub mod shader;
pub mod slot;
pub mod softmax;
pub mod tensor;
pub mod time;

pub use choice::{FamilyChoice, KernelChoice, Overrides};
pub use dispatch::{run, Dispatch, StageTimer};
pub use error::{Error, Result};
pub use gemm::{Epilogue, GemmVariant};
pub use gpu::{enumerate_adapters, AdapterSummary, Gpu, GpuOptions};
pub use slot::{Offset, SlotOffset};
pub use tensor::{DType, Readback, RowPadding, Tensor};

/// Every WGSL module of every family, for the translation and uniform tests.
/// Each family declares its own (`<family>::SHADERS`, from `shaders/<family>/`
/// and the snippets of `shaders/common/` it names).
pub fn all_shaders() -> Vec<&'static shader::Shader> {
    [
        gemm::SHADERS,
        gemm::backward::BACKWARD_SHADERS,
        norm::SHADERS,
        norm::backward::BACKWARD_SHADERS,
        elementwise::SHADERS,
        elementwise::backward::BACKWARD_SHADERS,
        softmax::SHADERS,
        embed::SHADERS,
        time::SHADERS,
        patch::SHADERS,
        resize::SHADERS,
        select::SHADERS,
        score::SHADERS,
        attention::SHADERS,
        attention::backward::BACKWARD_SHADERS,
        mha::SHADERS,
    ]
    .concat()
}

/// The kernels of one device: the versions chosen for its adapter. Pipelines
/// are compiled on first use and kept by the [`Gpu`], so every `Kernels` on
/// one device (every engine an application loads on it) shares them.
pub struct Kernels {
    gpu: Gpu,
    variants: KernelChoice,
    /// Bound where a kernel's optional input is absent.
    dummy: Tensor,
    /// Bound where a kernel's optional output is absent (a buffer may not
    /// be read-only and writable in one dispatch).
    dummy_out: Tensor,
}

/// Who forced a version through a `with_*` builder (for the report).
const CALLER: &str = "the caller";

impl Kernels {
    /// Chooses every family's version from the adapter, with what
    /// `D2VLA_KERNELS` forces ([`KernelChoice`]).
    pub fn new(gpu: &Gpu) -> Result<Self> {
        Ok(Kernels {
            gpu: gpu.clone(),
            variants: KernelChoice::for_gpu(gpu, &Overrides::from_env()?)?,
            dummy: Tensor::zeros(gpu, &[4], DType::F32)?,
            dummy_out: Tensor::zeros(gpu, &[4], DType::F32)?,
        })
    }

    /// Forces versions over the current choice, in the grammar of
    /// `D2VLA_KERNELS` (`"gemm=sg8,attention=lane"`): how tests and benches
    /// pick the version they check or time.
    pub fn with_choice(mut self, spec: &str) -> Result<Self> {
        let overrides = Overrides::parse(spec)?;
        self.variants
            .apply(&self.gpu, &overrides, "Kernels::with_choice")?;
        Ok(self)
    }

    /// These kernels' choice on another device (tests build one on a
    /// device with smaller limits); nothing is chosen again.
    pub fn on_gpu(&self, gpu: &Gpu) -> Result<Self> {
        Ok(Kernels {
            gpu: gpu.clone(),
            variants: self.variants.clone(),
            dummy: Tensor::zeros(gpu, &[4], DType::F32)?,
            dummy_out: Tensor::zeros(gpu, &[4], DType::F32)?,
        })
    }

    /// Forces a GEMM variant (benches and tests compare them).
    pub fn with_gemm_variant(mut self, variant: GemmVariant) -> Result<Self> {
        self.variants.gemm = variant;
        self.variants.check_gemm()?;
        self.variants.force("gemm", CALLER);
        Ok(self)
    }

    /// Forces norms fused into the GEMM after them on or off (benches and
    /// tests compare them).
    pub fn with_fused_norms(mut self, on: bool) -> Self {
        self.variants.fuse_norms = on;
        self.variants.force("norm_fusion", CALLER);
        self
    }

    /// Whether the attention stores its scores for the statistics where it
    /// can (tests compare both ways).
    pub fn with_stored_scores(mut self, on: bool) -> Self {
        self.variants.stored_scores = on;
        self.variants.force("attention_stats", CALLER);
        self
    }

    /// Forces an attention variant (benches and tests compare them).
    pub fn with_attention_variant(mut self, variant: attention::AttentionVariant) -> Result<Self> {
        variant.check(&self.gpu)?;
        self.variants.attention = variant;
        self.variants.force("attention", CALLER);
        Ok(self)
    }

    /// Forces the lane versions of the dense attention on or off (benches
    /// and tests compare them). Without 8-lane subgroups only head dims up
    /// to 32 have one (`mha_lane_free.wgsl`); wider heads run the tiled
    /// version.
    pub fn with_mha_lane(mut self, on: bool) -> Self {
        self.variants.mha.lane = on;
        self.variants.force("mha", CALLER);
        self
    }

    /// Per family, the version chosen here and why (`d2vla info`).
    pub fn report(&self) -> Vec<FamilyChoice> {
        self.variants.report()
    }

    /// Every family's version.
    pub fn choice(&self) -> &KernelChoice {
        &self.variants
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }
    /// [`Kernels::choice`] (the name the engine knows).
    pub fn variants(&self) -> &KernelChoice {
        &self.variants
    }
    pub fn gemm_variant(&self) -> GemmVariant {
        self.variants.gemm
    }
    pub(crate) fn pipeline(
        &self,
        shader: &shader::Shader,
        entry: &str,
        constants: &[(&str, f64)],
    ) -> Result<wgpu::ComputePipeline> {
        self.gpu
            .pipelines()
            .get(&self.gpu, shader, entry, constants)
    }

    pub(crate) fn pipeline_with_layout(
        &self,
        shader: &shader::Shader,
        entry: &str,
        constants: &[(&str, f64)],
        layout: &[dispatch::Binding],
    ) -> Result<wgpu::ComputePipeline> {
        self.gpu
            .pipelines()
            .get_with_layout(&self.gpu, shader, entry, constants, Some(layout))
    }
}
