//! Flag values more than one command takes.

use d2vla::kernels::DType as GpuDType;

/// The engine modes, as `--mode` names them.
pub const MODES: [&str; 3] = ["d2vla", "full-kv", "single-frame"];

/// `--weights`: how the GPU holds matmul weights. int8 and int4 (SPEC §11)
/// quantize an unquantized checkpoint at load (in the scheme's default
/// group, as `d2vla quantize` does); a quantized checkpoint loads as it is
/// under bf16 (the default) or its own scheme, and refuses the others.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Weights {
    Bf16,
    F32,
    Int8,
    Int4,
}

impl Weights {
    /// The GPU dtype of the matmul weights (group 0: the file's, or the default).
    pub fn matmul_dtype(self) -> GpuDType {
        match self {
            Weights::Bf16 => GpuDType::BF16,
            Weights::F32 => GpuDType::F32,
            Weights::Int8 => GpuDType::Int8 { group: 0 },
            Weights::Int4 => GpuDType::Int4 { group: 0 },
        }
    }
}
