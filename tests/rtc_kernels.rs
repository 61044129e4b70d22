//! The backward kernels of real-time chunking's vector–Jacobian product
//! (SPEC §10) against their f64 CPU references on every backend: the GEMM's
//! input gradient (f32 and bf16 weights, accumulating or not), the adaptive
//! RMSNorm's, GeGLU's and the gated residual's. Shapes are small and odd so
//! they hit every tile edge (columns past a workgroup of 64, rows past a
//! block of 4) at a handful of pipelines a backend.

mod common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::elementwise::backward as ew;
use d2vla::kernels::gemm::backward::{gemm_input_grad, gemm_input_grad_reference};
use d2vla::kernels::norm::backward::{ada_rms_norm_backward, ada_rms_norm_backward_reference};
use d2vla::kernels::norm::Condition;
use d2vla::kernels::tensor::round_bf16;
use d2vla::kernels::{run, DType, Tensor};

// f32 sums of at most a few hundred products of O(1) values: 1e-5 relative
// to the row's scale is ~50× the rounding, far below any indexing bug.
const ATOL: f64 = 2e-5;
const RTOL: f64 = 2e-5;

#[test]
fn gemm_input_grad_matches_reference() {
    // (M, N, K): one value; odd sizes; the expert's solve (H = 10, W = 32 →
    // D = 32); columns past one workgroup and rows past a block of 4.
    let shapes = [
        (1, 1, 1),
        (3, 5, 7),
        (10, 32, 64),
        (11, 130, 65),
        (5, 9, 129),
    ];
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(m, n, kk)) in shapes.iter().enumerate() {
            let mut rng = Rng::new(40 + i as u64);
            let dy = rng.vec(m * n, 1.0);
            let w = rng.vec(n * kk, 0.5);
            let prior = rng.vec(m * kk, 1.0);
            for dtype in [DType::F32, DType::BF16] {
                for accumulate in [false, true] {
                    let wt = Tensor::weight(gpu, [n, kk], dtype, &w).unwrap();
                    let dyt = Tensor::from_f32(gpu, &[m, n], &dy).unwrap();
                    let dxt = Tensor::from_f32(gpu, &[m, kk], &prior).unwrap();
                    let d = gemm_input_grad(k, &dyt, &wt, &dxt, accumulate).unwrap();
                    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                    let wr: Vec<f32> = match dtype {
                        DType::BF16 => w.iter().map(|&v| round_bf16(v)).collect(),
                        _ => w.clone(),
                    };
                    let want =
                        gemm_input_grad_reference(&dy, &wr, m, n, kk, accumulate.then_some(&prior));
                    assert_close(
                        &format!(
                            "{} dX [{m}, {n}]·[{n}, {kk}] {dtype} accumulate {accumulate}",
                            b.name
                        ),
                        &dxt.to_vec(gpu).unwrap(),
                        &want,
                        ATOL,
                        RTOL,
                    );
                }
            }
        }
        // Bad shapes are errors naming them.
        let dy = Tensor::from_f32(gpu, &[2, 3], &[0.0; 6]).unwrap();
        let w = Tensor::weight(gpu, [4, 5], DType::F32, &[0.0; 20]).unwrap();
        let dx = Tensor::from_f32(gpu, &[2, 5], &[0.0; 10]).unwrap();
        let e = gemm_input_grad(k, &dy, &w, &dx, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("[4, 5]") && e.contains("gemm_input_grad"), "{e}");
        let sq = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
        let w4 = Tensor::weight(gpu, [4, 4], DType::F32, &[0.0; 16]).unwrap();
        let e = gemm_input_grad(k, &sq, &w4, &sq, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("different"), "{e}");
    }
}

#[test]
fn ada_rms_norm_backward_matches_reference() {
    // (rows, width, rows per condition row, broadcast): a single value, odd
    // widths, 65 rows (past one workgroup), two robots' condition rows.
    let cases = [
        (1, 1, 1, true),
        (3, 7, 3, true),
        (65, 33, 65, true),
        (6, 32, 3, false),
    ];
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, width, per, broadcast)) in cases.iter().enumerate() {
            let mut rng = Rng::new(60 + i as u64);
            let mut x = rng.vec(rows * width, 2.0);
            if rows > 2 {
                x[..width].iter_mut().for_each(|v| *v = 0.0); // r = ε^−½, no NaN
            }
            let dy = rng.vec(rows * width, 1.0);
            let conds = if broadcast { 1 } else { rows / per };
            let m = rng.vec(conds * 3 * width, 0.5);
            let prior = rng.vec(rows * width, 1.0);
            let stride = if broadcast { 0 } else { 3 * width };
            for accumulate in [false, true] {
                let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
                let dyt = Tensor::from_f32(gpu, &[rows, width], &dy).unwrap();
                let mt = Tensor::from_f32(gpu, &[conds, 3 * width], &m).unwrap();
                let dxt = Tensor::from_f32(gpu, &[rows, width], &prior).unwrap();
                let cond = Condition {
                    m: &mt,
                    offset: 0,
                    row_stride: stride,
                    rows_per_cond: per,
                };
                let d = ada_rms_norm_backward(k, &xt, &dyt, cond, 1e-6, &dxt, accumulate).unwrap();
                run(gpu, &[&d]).unwrap();
                let want = ada_rms_norm_backward_reference(
                    &x,
                    &dy,
                    &m,
                    0,
                    stride,
                    per,
                    width,
                    1e-6,
                    accumulate.then_some(&prior),
                );
                // The zero row's gradient is r·g with r = 1000: scale the tolerance.
                assert_close(
                    &format!(
                        "{} adaRMS backward [{rows}, {width}] accumulate {accumulate}",
                        b.name
                    ),
                    &dxt.to_vec(gpu).unwrap(),
                    &want,
                    ATOL * 1e3,
                    RTOL,
                );
            }
        }
        let x = Tensor::from_f32(gpu, &[2, 4], &[1.0; 8]).unwrap();
        let m = Tensor::from_f32(gpu, &[1, 4], &[0.0; 4]).unwrap();
        let dx = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
        let e = ada_rms_norm_backward(k, &x, &x, Condition::rows(&m, 2), 1e-6, &x, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("other than"), "{e}");
        let short = Condition {
            m: &m,
            offset: 1,
            row_stride: 0,
            rows_per_cond: 2,
        };
        let e = ada_rms_norm_backward(k, &x, &x, short, 1e-6, &dx, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("condition of 4 values"), "{e}");
    }
}

#[test]
fn geglu_and_gate_backward_match_reference() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, f)) in [(1, 1), (3, 5), (11, 70)].iter().enumerate() {
            let mut rng = Rng::new(80 + i as u64);
            // Pre-activations up to ±12: gelu's tanh saturates, no overflow.
            let pre = rng.vec(rows * 2 * f, 4.0);
            let mut pre = pre;
            pre[0] = 12.0;
            let da = rng.vec(rows * f, 1.0);
            let pt = Tensor::from_f32(gpu, &[rows, 2 * f], &pre).unwrap();
            let dat = Tensor::from_f32(gpu, &[rows, f], &da).unwrap();
            let out = Tensor::zeros(gpu, &[rows, 2 * f], DType::F32).unwrap();
            run(gpu, &[&ew::geglu_backward(k, &pt, &dat, &out).unwrap()]).unwrap();
            assert_close(
                &format!("{} geglu backward [{rows}, {f}]", b.name),
                &out.to_vec(gpu).unwrap(),
                &ew::geglu_backward_reference(&pre, &da),
                ATOL,
                RTOL,
            );

            // The gate: the third of a [conds, 3W] modulation, per 2 rows.
            let w = 2 * f + 1;
            let dh = rng.vec(rows * w, 1.0);
            let conds = rows.div_ceil(2);
            let m = rng.vec(conds * 3 * w, 1.0);
            let dht = Tensor::from_f32(gpu, &[rows, w], &dh).unwrap();
            let mt = Tensor::from_f32(gpu, &[conds, 3 * w], &m).unwrap();
            let df = Tensor::zeros(gpu, &[rows, w], DType::F32).unwrap();
            run(
                gpu,
                &[&ew::gate_rows(k, &dht, &mt, 2 * w, 3 * w, 2, &df).unwrap()],
            )
            .unwrap();
            assert_close(
                &format!("{} gate rows [{rows}, {w}]", b.name),
                &df.to_vec(gpu).unwrap(),
                &ew::gate_rows_reference(&dh, &m, 2 * w, 3 * w, 2, w),
                0.0,
                1e-7,
            );
        }
        let a = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
        let da = Tensor::from_f32(gpu, &[2, 3], &[0.0; 6]).unwrap();
        let e = ew::geglu_backward(k, &a, &da, &a).unwrap_err().to_string();
        assert!(e.contains("[R, 2F]"), "{e}");
        let m = Tensor::from_f32(gpu, &[1, 8], &[0.0; 8]).unwrap();
        let e = ew::gate_rows(k, &a, &m, 6, 0, 1, &a)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot give a gate"), "{e}");
    }
}
