//! The adapter head's last linear layer fused with the gated KV residual
//! (SPEC §6 step 4):
//!
//! `[ΔK | ΔV] = hidden · fc2ᵀ + b` (`[P, m_a] → [P, 2·kv]`, `kv = nkv·dh`),
//! `K_ref = K + tanh(g_K)·ΔK`, `V_ref = V + tanh(g_V)·ΔV`, the residuals zero
//! at invalid slots, written straight into a fast-memory slot. The anchor
//! `K, V` is the complete slow block; the refined block keeps its layout.
//!
//! The kernel is the GEMM of `gemm.wgsl` with its epilogue 6, whose store is
//! `shaders/kv_residual.wgsl`, joined into every GEMM module (so every GEMM
//! version — subgroup, register-blocked, tiled — serves it): ΔK and ΔV never
//! exist in memory.

use crate::dispatch::Dispatch;
use crate::error::Result;
use crate::gemm::{self, Epilogue, KvResidual};
use crate::tensor::Tensor;
use crate::Kernels;

/// Builds the fused dispatches: `hidden` `[P, m_a]` f32, `fc2` `[2·kv, m_a]`
/// (f32 or bf16 weight), `fc2_bias` `[2·kv]`; `residual` says where the anchor
/// is and where the refined K and V go in `out`.
pub fn kv_residual(
    k: &Kernels,
    hidden: &Tensor,
    fc2: &Tensor,
    fc2_bias: Option<&Tensor>,
    residual: KvResidual<'_>,
    out: &Tensor,
) -> Result<Vec<Dispatch>> {
    gemm::gemm(
        k,
        hidden,
        fc2,
        fc2_bias,
        Epilogue::KvResidual(residual),
        out,
    )
}

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;
