//! The fused gated KV residual at the pi05 size: P = 968 slots, adapter MLP
//! width 4096 → 2·kv = 512, bf16 and f32 weights, on each backend.

mod common;

use common::{bench, Cost};
use d2vla::kernels::gemm::{self, KvResidual};
use d2vla::kernels::{kv_residual, run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    let (p, m_a, kv) = (968, 4096, 256);
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let hidden = Tensor::from_f32(gpu, &[p, m_a], &vec![0.01; p * m_a]).unwrap();
        let bias = Tensor::from_f32(gpu, &[2 * kv], &vec![0.0; 2 * kv]).unwrap();
        let anchor = Tensor::from_f32(gpu, &[2 * p * kv], &vec![0.5; 2 * p * kv]).unwrap();
        let valid = Tensor::from_u32(gpu, &[p], &vec![1; p]).unwrap();
        let out = Tensor::zeros(gpu, &[2 * p * kv], DType::F32).unwrap();
        for dtype in [DType::F32, DType::BF16] {
            let w = Tensor::weight(gpu, [2 * kv, m_a], dtype, &vec![0.001; 2 * kv * m_a]).unwrap();
            let r = KvResidual {
                anchor: &anchor,
                anchor_k_offset: 0.into(),
                anchor_v_offset: (p * kv).into(),
                valid: &valid,
                gate_k: 0.1f32.atanh(),
                gate_v: 0.1f32.atanh(),
                out_k_offset: 0.into(),
                out_v_offset: (p * kv).into(),
            };
            let d = kv_residual::kv_residual(&k, &hidden, &w, Some(&bias), r, &out).unwrap();
            let refs: Vec<_> = d.iter().collect();
            let wbytes = if dtype == DType::BF16 { 2 } else { 4 };
            let cost = Cost {
                flops: gemm::flops(p, 2 * kv, m_a),
                bytes: (4 * p * m_a + wbytes * 2 * kv * m_a + 4 * 4 * p * kv) as f64,
            };
            bench(
                &mut c,
                &format!(
                    "kv_residual/{name}/{}/{dtype}/{p}x{m_a}x{}",
                    k.gemm_variant().name(),
                    2 * kv
                ),
                cost,
                || run(gpu, &refs).unwrap(),
            );
        }
    }
    c.final_summary();
}
