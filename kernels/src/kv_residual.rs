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

/// The unfused reference: the linear layer in f64, then the residual.
/// Returns `(K_ref, V_ref)`, each `[P, kv]`.
#[allow(clippy::too_many_arguments)]
pub fn reference(
    hidden: &[f32],
    fc2: &[f32],
    fc2_bias: Option<&[f32]>,
    anchor_k: &[f32],
    anchor_v: &[f32],
    valid: &[bool],
    gate_k: f32,
    gate_v: f32,
) -> (Vec<f64>, Vec<f64>) {
    let p = valid.len();
    let kv = anchor_k.len() / p.max(1);
    let m_a = hidden.len() / p.max(1);
    let (tk, tv) = ((gate_k as f64).tanh(), (gate_v as f64).tanh());
    let mut k_ref = vec![0.0; p * kv];
    let mut v_ref = vec![0.0; p * kv];
    for s in 0..p {
        let h = &hidden[s * m_a..(s + 1) * m_a];
        let delta = |n: usize| -> f64 {
            let w = &fc2[n * m_a..(n + 1) * m_a];
            h.iter()
                .zip(w)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum::<f64>()
                + fc2_bias.map_or(0.0, |b| b[n] as f64)
        };
        for n in 0..kv {
            let i = s * kv + n;
            let (dk, dv) = if valid[s] {
                (tk * delta(n), tv * delta(kv + n))
            } else {
                (0.0, 0.0)
            };
            k_ref[i] = anchor_k[i] as f64 + dk;
            v_ref[i] = anchor_v[i] as f64 + dv;
        }
    }
    (k_ref, v_ref)
}
