//! Flag values more than one command takes.

use d2vla::kernels::DType as GpuDType;

/// The engine modes, as `--mode` names them.
pub const MODES: [&str; 3] = ["d2vla", "full-kv", "single-frame"];

/// `--weights`: how the GPU holds matmul weights.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Weights {
    Bf16,
    F32,
}

impl Weights {
    /// The GPU dtype of the matmul weights.
    pub fn matmul_dtype(self) -> GpuDType {
        match self {
            Weights::Bf16 => GpuDType::BF16,
            Weights::F32 => GpuDType::F32,
        }
    }
}
