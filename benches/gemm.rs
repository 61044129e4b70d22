//! GEMM at the `pi05` shapes on each backend, f32 and bf16 weights, beside
//! the same shapes through `matrixmultiply` on the CPU cores (the native
//! yardstick). `D2VLA_GEMM_SHAPES=MxKxN,…` benches those shapes instead
//! (the `pi05` ones, or any other: `10x128x64` is openpi tiny's solve);
//! `D2VLA_GEMM_VARIANTS=sg,rb,tiled` benches other variants too;
//! `…/normed/…` is the bf16 GEMM with an RMSNorm of X fused in.

mod common;

use common::{bench, Cost};
use d2vla::kernels::{gemm, run, DType, Epilogue, GemmVariant, Kernels, Tensor};

const SHAPES: [(usize, usize, usize); 3] =
    [(968, 2048, 16384), (26, 1024, 4096), (256, 1152, 4304)];

/// `MxKxN` shapes, comma-separated; a malformed one stops the bench with
/// its name (exit status 2).
fn parse_shapes(list: &str) -> Vec<(usize, usize, usize)> {
    list.split(',')
        .map(|s| {
            let dims: Vec<usize> = s
                .split('x')
                .map(|d| d.trim().parse().ok().filter(|&v| v > 0))
                .collect::<Option<_>>()
                .unwrap_or_default();
            match dims[..] {
                [m, k, n] => (m, k, n),
                _ => {
                    eprintln!("D2VLA_GEMM_SHAPES: '{s}' is not MxKxN (three positive sizes)");
                    std::process::exit(2);
                }
            }
        })
        .collect()
}

fn main() {
    let mut c = common::criterion();
    let shapes = match std::env::var("D2VLA_GEMM_SHAPES") {
        Ok(list) => parse_shapes(&list),
        Err(_) => SHAPES.to_vec(),
    };
    for &(m, k, n) in &shapes {
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0)
            .collect();
        let b: Vec<f32> = (0..n * k)
            .map(|i| ((i * 5 % 11) as f32 - 5.0) / 11.0)
            .collect();
        let mut y = vec![0f32; m * n];
        let cost = Cost {
            flops: gemm::flops(m, n, k),
            bytes: 4.0 * (m * k + n * k + m * n) as f64,
        };
        bench(
            &mut c,
            &format!("gemm/matrixmultiply/{m}x{k}x{n}"),
            cost,
            || unsafe {
                // Y[m,n] = A[m,k] · B[n,k]ᵀ: B read with strides (1, k).
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    k as isize,
                    1,
                    b.as_ptr(),
                    1,
                    k as isize,
                    0.0,
                    y.as_mut_ptr(),
                    n as isize,
                    1,
                );
            },
        );
    }
    let extra: Vec<GemmVariant> = std::env::var("D2VLA_GEMM_VARIANTS")
        .map(|s| s.split(',').filter_map(GemmVariant::from_name).collect())
        .unwrap_or_default();
    for (name, chosen) in common::backends() {
        let mut variants = vec![chosen.gemm_variant()];
        variants.extend(
            extra
                .iter()
                .copied()
                .filter(|v| *v != chosen.gemm_variant()),
        );
        for variant in variants {
            let Ok(k) = Kernels::new(chosen.gpu()).and_then(|k| k.with_gemm_variant(variant))
            else {
                continue;
            };
            let gpu = k.gpu();
            for &(m, kd, n) in &shapes {
                let x: Vec<f32> = (0..m * kd)
                    .map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0)
                    .collect();
                let w: Vec<f32> = (0..n * kd)
                    .map(|i| ((i * 5 % 11) as f32 - 5.0) / 11.0)
                    .collect();
                let xt = Tensor::from_f32(gpu, &[m, kd], &x).unwrap();
                let yt = Tensor::zeros(gpu, &[m, n], DType::F32).unwrap();
                for dtype in [DType::F32, DType::BF16] {
                    let wt = Tensor::weight(gpu, [n, kd], dtype, &w).unwrap();
                    let d = gemm::gemm(&k, &xt, &wt, None, Epilogue::None, &yt).unwrap();
                    let refs: Vec<_> = d.iter().collect();
                    let wbytes = if dtype == DType::BF16 { 2.0 } else { 4.0 };
                    let cost = Cost {
                        flops: gemm::flops(m, n, kd),
                        bytes: 4.0 * (m * kd + m * n) as f64 + wbytes * (n * kd) as f64,
                    };
                    let id = format!("gemm/{name}/{}/{dtype}/{m}x{kd}x{n}", variant.name());
                    bench(&mut c, &id, cost, || run(gpu, &refs).unwrap());
                    if dtype == DType::BF16 {
                        // The same GEMM with an RMSNorm of X fused in (the engine's
                        // Q/K/V and gate_up): what the norm costs inside it.
                        let gain = Tensor::from_f32(gpu, &[kd], &vec![0.25; kd]).unwrap();
                        let norm = gemm::RowNorm {
                            gain: &gain,
                            gain_offset: 0,
                            eps: 1e-6,
                            bias: None,
                        };
                        let out = gemm::OutSlice {
                            tensor: &yt,
                            offset: 0.into(),
                            stride: n,
                        };
                        let d = gemm::gemm_normed(&k, &xt, norm, &wt, Epilogue::None, out).unwrap();
                        let refs: Vec<_> = d.iter().collect();
                        let id =
                            format!("gemm/{name}/{}/{dtype}/normed/{m}x{kd}x{n}", variant.name());
                        bench(&mut c, &id, cost, || run(gpu, &refs).unwrap());
                    }
                }
            }
        }
    }
    c.final_summary();
}
