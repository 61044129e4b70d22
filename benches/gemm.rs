//! GEMM at the `pi05` shapes on each backend, f32, bf16, int8 and int4
//! weights (SPEC §11: groups of 128 and 32; GB/s counts the scales), beside
//! the same shapes through `matrixmultiply` on the CPU cores (the native
//! yardstick). `D2VLA_GEMM_SHAPES=MxKxN,…` benches those shapes instead
//! (the `pi05` ones, or any other: `10x128x64` is openpi tiny's solve);
//! `D2VLA_GEMM_VARIANTS=sg,rb,tiled` benches other variants too;
//! `…/normed/…` is the bf16 GEMM with an RMSNorm of X fused in;
//! `…/input-grad-<version>/…` the input gradient `dY·W` through the same
//! weight (real-time chunking's backward), in its versions on the adapter.
//!
//! Before timing, each backend's chosen kernels are checked against the
//! reference at the `pi05` shapes (moved here from `tests/kernels/gemm.rs`, whose
//! odd sizes reach the same tile edges and lane blocks in a fraction of
//! the time); a mismatch stops the bench.

mod common;

use common::{bench, Cost};
use d2vla::kernels::gemm::quant::{quant_weight, QuantRows, Scheme};
use d2vla::kernels::gemm::RefEpilogue;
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

/// xorshift64*, uniform in [-scale, scale): the tests' generator.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E3779B97F4A7C15) | 1)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| (((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0) * scale)
            .collect()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// The `pi05` shapes against the reference: the expert's small-M projection
/// (26×1024 → 4096, f32 weights, bias, every entry) and the VLM's large-M
/// MLP (968×2048 → 16384, bf16 weights, GELU, on its tiling's corners and
/// 3000 sampled entries: the f64 reference of the whole product would take
/// minutes). |err| ≤ 1e-5·√K (+1e-6 where every entry is checked) +
/// 1e-5·|ref|, as `tests/kernels/gemm.rs` had it.
fn check_at_pi05(name: &str, k: &Kernels) {
    let gpu = k.gpu();
    let shapes = [
        (26, 4096, 1024, DType::F32, true, 300),
        (968, 16384, 2048, DType::BF16, false, 301),
    ];
    for (m, n, kd, dtype, bias, seed) in shapes {
        let mut rng = Rng::new(seed);
        let x = rng.vec(m * kd, 1.0);
        let mut w = rng.vec(n * kd, 1.0 / (kd as f32).sqrt());
        if dtype == DType::BF16 {
            w.iter_mut()
                .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
        }
        let bias = bias.then(|| rng.vec(n, 0.5));
        let (epi, repi) = match dtype {
            DType::BF16 => (Epilogue::GeluTanh, RefEpilogue::GeluTanh),
            _ => (Epilogue::None, RefEpilogue::None),
        };
        let xt = Tensor::from_f32(gpu, &[m, kd], &x).unwrap();
        let wt = Tensor::weight(gpu, [n, kd], dtype, &w).unwrap();
        let bt = bias
            .as_ref()
            .map(|b| Tensor::from_f32(gpu, &[n], b).unwrap());
        let yt = Tensor::zeros(gpu, &[m, n], DType::F32).unwrap();
        let d = gemm::gemm(k, &xt, &wt, bt.as_ref(), epi, &yt).unwrap();
        run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
        let got = yt.to_vec(gpu).unwrap();
        let sampled = m * n > 1 << 17;
        let picks: Vec<(usize, usize)> = if !sampled {
            (0..m).flat_map(|i| (0..n).map(move |j| (i, j))).collect()
        } else {
            // Every corner and edge of the tiling, then random entries.
            let mut p = vec![
                (0, 0),
                (m - 1, n - 1),
                (0, n - 1),
                (m - 1, 0),
                (m / 2, 127),
                (31, 128),
            ];
            p.extend((0..3000).map(|_| (rng.below(m), rng.below(n))));
            p
        };
        let atol = 1e-5 * (kd as f64).sqrt() + if sampled { 0.0 } else { 1e-6 };
        for (i, j) in picks {
            let want = gemm::reference_entry(&x, &w, bias.as_deref(), kd, repi, i, j, 0.0);
            let got = got[i * n + j] as f64;
            assert!(
                (got - want).abs() <= atol + 1e-5 * want.abs(),
                "{name} {:?} pi05 {m}x{kd}x{n} {dtype}: entry ({i}, {j}) is {got} but the reference is {want}",
                k.gemm_variant()
            );
        }
        eprintln!(
            "{name} {:?} pi05 {m}x{kd}x{n} {dtype}: matches the reference",
            k.gemm_variant()
        );
    }
}

/// A weight `[n, k]` of `w` in `dtype`: f32, bf16, or quantized (SPEC §11).
fn weight(gpu: &d2vla::kernels::Gpu, shape: [usize; 2], dtype: DType, w: &[f32]) -> Tensor {
    match Scheme::of(dtype) {
        Some((scheme, group)) => {
            let q = QuantRows::quantize(w, shape[0], shape[1], scheme, group).unwrap();
            quant_weight(gpu, &q).unwrap()
        }
        None => Tensor::weight(gpu, shape, dtype, w).unwrap(),
    }
}

/// The input gradient through the same weight (real-time chunking's
/// backward, `gemm::backward`), `dX [M, K] = dY [M, N]·W`, in its versions
/// on this adapter (its own, and the portable one where that is `sg`),
/// beside the forward GEMM of the same run: the same FLOPs and bytes.
fn input_grad(
    c: &mut criterion::Criterion,
    (name, k): (&str, &Kernels),
    (m, kd, n): (usize, usize, usize),
    wt: &Tensor,
    cost: Cost,
) {
    let gpu = k.gpu();
    let dy: Vec<f32> = (0..m * n)
        .map(|i| ((i * 3 % 7) as f32 - 3.0) / 7.0)
        .collect();
    let dyt = Tensor::from_f32(gpu, &[m, n], &dy).unwrap();
    let dxt = Tensor::zeros(gpu, &[m, kd], DType::F32).unwrap();
    let mut versions = vec![(
        if k.choice().gemm_backward_sg {
            "sg"
        } else {
            "portable"
        },
        k.on_gpu(gpu).unwrap(),
    )];
    if k.choice().gemm_backward_sg {
        let portable = k
            .on_gpu(gpu)
            .unwrap()
            .with_choice("gemm_backward=portable")
            .unwrap();
        versions.push(("portable", portable));
    }
    for (version, kv) in &versions {
        let d = gemm::backward::gemm_input_grad(kv, &dyt, wt, &dxt, false).unwrap();
        let refs: Vec<_> = d.iter().collect();
        let id = format!(
            "gemm/{name}/input-grad-{version}/{}/{m}x{kd}x{n}",
            wt.dtype()
        );
        bench(c, &id, cost, || run(gpu, &refs).unwrap());
    }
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
        check_at_pi05(&name, &chosen);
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
                let quantized = [DType::Int8 { group: 128 }, DType::Int4 { group: 32 }];
                for dtype in [DType::F32, DType::BF16].into_iter().chain(quantized) {
                    let wt = weight(gpu, [n, kd], dtype, &w);
                    let d = gemm::gemm(&k, &xt, &wt, None, Epilogue::None, &yt).unwrap();
                    let refs: Vec<_> = d.iter().collect();
                    // Bytes a weight takes with its scales (SPEC §11).
                    let wbytes = match dtype {
                        DType::BF16 => 2.0,
                        DType::Int8 { group } => 1.0 + 4.0 / group as f64,
                        DType::Int4 { group } => 0.5 + 4.0 / group as f64,
                        _ => 4.0,
                    };
                    let cost = Cost {
                        flops: gemm::flops(m, n, kd),
                        bytes: 4.0 * (m * kd + m * n) as f64 + wbytes * (n * kd) as f64,
                    };
                    let id = format!("gemm/{name}/{}/{dtype}/{m}x{kd}x{n}", variant.name());
                    bench(&mut c, &id, cost, || run(gpu, &refs).unwrap());
                    if variant == chosen.gemm_variant() {
                        input_grad(&mut c, (&name, &k), (m, kd, n), &wt, cost);
                    }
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
