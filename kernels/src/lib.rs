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
//!   [`Variants`] (environment overrides listed there), and reach the
//!   shaders as `override` constants set when pipelines are built;
//! - ring slots can be data instead of constants ([`slot`]).

#[macro_use]
pub mod uniforms;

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
pub mod resize;
pub mod score;
pub mod select;
pub mod shader;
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

/// Every WGSL module of every family, for the translation and uniform tests.
/// Each family declares its own (`<family>::SHADERS`, from `shaders/<family>/`
/// and the snippets of `shaders/common/` it names).
pub fn all_shaders() -> Vec<&'static shader::Shader> {
    [
        gemm::SHADERS,
        norm::SHADERS,
        elementwise::SHADERS,
        softmax::SHADERS,
        embed::SHADERS,
        time::SHADERS,
        patch::SHADERS,
        resize::SHADERS,
        select::SHADERS,
        score::SHADERS,
        attention::SHADERS,
        mha::SHADERS,
    ]
    .concat()
}

/// Every variant choice of one adapter, made once in [`Kernels::new`] from
/// the adapter and the environment; every dispatch reads it from there.
///
/// Environment overrides (read once, when [`Kernels::new`] runs; for tests
/// and tuning — a bad value is an [`Error::Invalid`] naming the variable):
/// - `D2VLA_GEMM` = `sg` | `rb` | `tiled`: the GEMM version ([`GemmVariant`]);
/// - `D2VLA_GEMM_COLS` = `8` | `4`: W rows a lane of the subgroup GEMM for
///   every weight (`gemm_sg8` or `gemm_sg4`); by default 8 for weight parts
///   of 512 rows or more, 4 below;
/// - `D2VLA_GEMM_BLOCK` = `16` | `8`: rows and columns a lane of the
///   register-blocked GEMM for every weight (`gemm_rb16` or `gemm_rb`); by
///   default 16 for f32 weight parts of 512 rows or more, else 8;
/// - `D2VLA_ATTENTION` = `sg` | `sg-split` | `sg-free` | `sg-lane` | `portable`: the attention version
///   ([`attention::AttentionVariant`]);
/// - `D2VLA_ROW_LANES` = a power of two up to 1024: lanes per row of the
///   norms (where they run a workgroup per row) and softmax;
/// - `D2VLA_NORM` = `rows` | `lanes`: the norms one lane per row (the
///   default on CPU adapters) or a workgroup of `D2VLA_ROW_LANES` per row;
/// - `D2VLA_SELECT_LANES` = 32, 64, 128 or 256: lanes of the select kernel;
/// - `D2VLA_MHA_ROWS` (16 or 32), `D2VLA_MHA_KEYS` (a multiple of 16 up to
///   64), `D2VLA_MHA_LANES` (a multiple of 8 up to 1024): the mha tiles
///   ([`mha::MhaTiling`]); `D2VLA_MHA` = `lane` | `tiled`: the version;
/// - `D2VLA_RESIZE` = `fused` | `separable`: the camera-frame resize kernel
///   ([`resize::ResizeVariant`]).
///
/// The adapter itself is chosen by wgpu's variables (`WGPU_BACKEND`,
/// `WGPU_ADAPTER_NAME`, `WGPU_POWER_PREF`, see [`gpu`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Variants {
    pub gemm: GemmVariant,
    /// W rows a lane of the subgroup GEMM for every weight: 8 (`gemm_sg8`)
    /// or 4 (`gemm_sg4`); `None`: 8 for weight parts of 512 rows or more, 4
    /// below.
    pub gemm_cols: Option<u32>,
    /// Rows and columns a lane of the register-blocked GEMM for every
    /// weight: 16 (`gemm_rb16`) or 8 (`gemm_rb`); `None`: 16 for f32
    /// weight parts of 512 rows or more, else 8.
    pub gemm_block: Option<u32>,
    pub attention: attention::AttentionVariant,
    /// The attention stores its scores for the statistics pass where its
    /// version and size can ([`attention::score_layout`]) instead of the
    /// statistics computing them again (`D2VLA_ATTENTION_STATS=stored|recompute`;
    /// stored by default).
    pub stored_scores: bool,
    /// Lanes per row of the row kernels (norms, softmax).
    pub row_lanes: u32,
    /// Norms one lane per row (CPU adapters) instead of `row_lanes` per row.
    pub norm_rows: bool,
    /// RMSNorms whose output only one GEMM reads are fused into it
    /// ([`gemm::RowNorm`]) instead of run as a kernel of their own (by
    /// default wherever the GEMM is not the register-blocked one).
    pub fuse_norms: bool,
    /// Lanes of the select kernel's one workgroup.
    pub select_lanes: u32,
    pub mha: mha::MhaTiling,
    pub resize: resize::ResizeVariant,
}

fn env(name: &str) -> Option<String> {
    std::env::var(name).ok()
}

impl Variants {
    /// What suits the adapter, with the environment's overrides.
    pub fn for_gpu(gpu: &Gpu) -> Result<Self> {
        let gemm = match env("D2VLA_GEMM") {
            Some(name) => GemmVariant::from_name(&name).ok_or_else(|| Error::Invalid {
                op: "D2VLA_GEMM",
                detail: format!("unknown GEMM variant '{name}' (sg, rb or tiled)"),
            })?,
            None => GemmVariant::for_gpu(gpu),
        };
        Ok(Variants {
            gemm,
            gemm_cols: gemm::sg_cols(env("D2VLA_GEMM_COLS").as_deref())?,
            gemm_block: gemm::rb_block(env("D2VLA_GEMM_BLOCK").as_deref())?,
            attention: attention::AttentionVariant::choose(gpu, env("D2VLA_ATTENTION").as_deref())?,
            stored_scores: attention::stored_scores(env("D2VLA_ATTENTION_STATS").as_deref())?,
            row_lanes: norm::row_lanes(gpu, env("D2VLA_ROW_LANES").as_deref())?,
            norm_rows: norm::norm_rows(gpu, env("D2VLA_NORM").as_deref())?,
            fuse_norms: gemm::fuse_norms(env("D2VLA_FUSE_NORMS").as_deref(), gemm)?,
            select_lanes: select::workgroup_size(gpu, env("D2VLA_SELECT_LANES").as_deref())?,
            mha: mha::MhaTiling::from_env(gpu)?,
            resize: resize::ResizeVariant::choose(env("D2VLA_RESIZE").as_deref())?,
        })
    }
}

/// The kernels of one device: the variants chosen for its adapter. Pipelines
/// are compiled on first use and kept by the [`Gpu`], so every `Kernels` on
/// one device (every engine an application loads on it) shares them.
pub struct Kernels {
    gpu: Gpu,
    variants: Variants,
    /// Bound where a kernel's optional input is absent.
    dummy: Tensor,
    /// Bound where a kernel's optional output is absent (a buffer may not
    /// be read-only and writable in one dispatch).
    dummy_out: Tensor,
}

impl Kernels {
    /// Chooses every family's variant from the adapter and the environment
    /// ([`Variants`]).
    pub fn new(gpu: &Gpu) -> Result<Self> {
        let variants = Variants::for_gpu(gpu)?;
        Kernels {
            gpu: gpu.clone(),
            variants: Variants {
                gemm: GemmVariant::RegisterBlocked,
                ..variants
            },
            dummy: Tensor::zeros(gpu, &[4], DType::F32)?,
            dummy_out: Tensor::zeros(gpu, &[4], DType::F32)?,
        }
        .with_gemm_variant(variants.gemm)
    }

    /// Forces a GEMM variant (benches and tests compare them).
    pub fn with_gemm_variant(mut self, variant: GemmVariant) -> Result<Self> {
        if variant == GemmVariant::Subgroup && self.gpu.subgroup_size() != Some(8) {
            return Err(Error::Invalid {
                op: "GEMM variant",
                detail: "the subgroup GEMM needs subgroups of exactly 8 lanes".into(),
            });
        }
        self.variants.gemm = variant;
        Ok(self)
    }

    /// Forces norms fused into the GEMM after them on or off (benches and
    /// tests compare them).
    pub fn with_fused_norms(mut self, on: bool) -> Self {
        self.variants.fuse_norms = on;
        self
    }

    /// Whether the attention stores its scores for the statistics where it
    /// can (tests compare both ways).
    pub fn with_stored_scores(mut self, on: bool) -> Self {
        self.variants.stored_scores = on;
        self
    }

    /// Forces an attention variant (benches and tests compare them).
    pub fn with_attention_variant(mut self, variant: attention::AttentionVariant) -> Result<Self> {
        variant.check(&self.gpu)?;
        self.variants.attention = variant;
        Ok(self)
    }

    /// Forces the lane versions of the dense attention on or off (benches
    /// and tests compare them). Without 8-lane subgroups only head dims up
    /// to 32 have one (`mha_lane_free.wgsl`); wider heads run the tiled
    /// version.
    pub fn with_mha_lane(mut self, on: bool) -> Self {
        self.variants.mha.lane = on;
        self
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }
    pub fn variants(&self) -> &Variants {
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
