//! RMSNorm, adaptive RMSNorm and LayerNorm against their f64 references on
//! every backend: odd widths (not multiples of the workgroup), rows of zeros,
//! rows far from zero, constant rows, more rows than one grid dimension
//! holds, and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::norm::{self, Condition};
use d2vla::kernels::{run, DType, Error, Kernels, Tensor};

// Tolerances. The GPU sums W squares (or deviations) in f32, first per lane
// then in a tree, so the relative error of the mean is ≲ log2(W)·2⁻²⁴ plus a
// few ulp from inverseSqrt (Vulkan allows 2 ulp); outputs are O(1)–O(10).
// 2e-5 relative and 1e-5 absolute is ~20× that bound, and far below the
// smallest bug (a wrong width, a missing `1 +`, a wrong row) would give.
const ATOL: f64 = 1e-5;
const RTOL: f64 = 2e-5;

// Widths that are multiples of 4 run the vec4 version, the others the scalar one.
const WIDTHS: [(usize, usize); 8] = [
    (1, 1),
    (3, 7),
    (5, 63),
    (17, 65),
    (4, 1000),
    (3, 2048),
    (2, 2051),
    (1, 5003),
];

fn run_one(k: &Kernels, d: d2vla::kernels::Dispatch) {
    run(k.gpu(), &[&d]).unwrap();
}

#[test]
fn rms_norm_matches_reference() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, width)) in WIDTHS.iter().enumerate() {
            let mut rng = Rng::new(10 + i as u64);
            let mut x = rng.vec(rows * width, 3.0);
            if rows > 2 {
                // A row of zeros (rsqrt(ε), no NaN) and one of large values.
                x[..width].iter_mut().for_each(|v| *v = 0.0);
                x[width..2 * width].iter_mut().for_each(|v| *v *= 1e4);
            }
            let w = rng.vec(width, 0.5);
            let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
            let wt = Tensor::from_f32(gpu, &[width], &w).unwrap();
            let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
            run_one(
                k,
                norm::rms_norm(k, &xt, &wt, norm::DEFAULT_EPS, &yt).unwrap(),
            );
            let want = norm::rms_norm_reference(&x, &w, width, norm::DEFAULT_EPS);
            assert_close(
                &format!("{} rms_norm [{rows}, {width}]", b.name),
                &yt.to_vec(gpu).unwrap(),
                &want,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn rms_norm_eps_matters_and_rows_fold_onto_a_second_grid_dimension() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        // More rows than one grid dimension holds: the kernel folds them onto
        // y. Widths 3 and 4 run the scalar and the vec4 version.
        let rows = gpu.limits().max_compute_workgroups_per_dimension as usize + 5;
        for width in [3, 4] {
            let mut rng = Rng::new(7);
            // Small values so that a large ε visibly changes the result.
            let x = rng.vec(rows * width, 0.01);
            let w = rng.vec(width, 1.0);
            let eps = 1e-4;
            let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
            let wt = Tensor::from_f32(gpu, &[width], &w).unwrap();
            let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
            run_one(k, norm::rms_norm(k, &xt, &wt, eps, &yt).unwrap());
            let want = norm::rms_norm_reference(&x, &w, width, eps);
            assert_close(
                &format!("{} rms_norm [{rows}, {width}] eps {eps}", b.name),
                &yt.to_vec(gpu).unwrap(),
                &want,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn ada_rms_norm_matches_reference() {
    // (rows, width, condition rows, rows per condition row)
    let cases = [
        (1, 1, 1, 1),
        (26, 65, 2, 13),
        (52, 33, 2, 26),
        (7, 1000, 3, 3),
        (9, 129, 1, 4),
    ];
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, width, conds, per)) in cases.iter().enumerate() {
            let mut rng = Rng::new(30 + i as u64);
            let x = rng.vec(rows * width, 2.0);
            let m = rng.vec(conds * 3 * width, 1.0);
            let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
            let mt = Tensor::from_f32(gpu, &[conds, 3 * width], &m).unwrap();
            let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
            let cond = Condition::rows(&mt, per);
            run_one(
                k,
                norm::ada_rms_norm(k, &xt, cond, norm::DEFAULT_EPS, &yt).unwrap(),
            );
            let want = norm::ada_rms_norm_reference(
                &x,
                &m,
                cond.offset,
                cond.row_stride,
                per,
                width,
                norm::DEFAULT_EPS,
            );
            assert_close(
                &format!(
                    "{} ada_rms_norm [{rows}, {width}] B={conds} per={per}",
                    b.name
                ),
                &yt.to_vec(gpu).unwrap(),
                &want,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn ada_rms_norm_reads_one_layer_of_a_stacked_condition_and_broadcasts() {
    // All layers' conditions in one [B, L·3W] tensor: layer l sits at offset
    // l·3W, rows L·3W apart. Then a single row broadcast with stride 0, and an
    // offset that is not a multiple of 4 (the vec4 version cannot take it).
    // Width 36 runs the vec4 version where offsets allow, 37 the scalar one.
    let (rows, layers, conds, per) = (10, 3, 2, 5);
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for width in [36, 37] {
            let mut rng = Rng::new(40 + width as u64);
            let x = rng.vec(rows * width, 1.0);
            let m = rng.vec(conds * layers * 3 * width, 1.0);
            let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
            let mt = Tensor::from_f32(gpu, &[conds, layers * 3 * width], &m).unwrap();
            let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
            for (offset, row_stride) in [
                (3 * width, layers * 3 * width),
                (2 * 3 * width, 0),
                (2, layers * 3 * width),
            ] {
                let cond = Condition {
                    m: &mt,
                    offset,
                    row_stride,
                    rows_per_cond: per,
                };
                run_one(k, norm::ada_rms_norm(k, &xt, cond, 1e-6, &yt).unwrap());
                let want =
                    norm::ada_rms_norm_reference(&x, &m, offset, row_stride, per, width, 1e-6);
                assert_close(
                    &format!(
                        "{} ada_rms_norm width {width} offset {offset} stride {row_stride}",
                        b.name
                    ),
                    &yt.to_vec(gpu).unwrap(),
                    &want,
                    ATOL,
                    RTOL,
                );
            }
        }
    }
}

#[test]
fn layer_norm_matches_reference() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, width)) in WIDTHS.iter().enumerate() {
            let mut rng = Rng::new(50 + i as u64);
            let mut x = rng.vec(rows * width, 2.0);
            if rows > 2 {
                // A constant row: variance 0, output = bias.
                x[..width].iter_mut().for_each(|v| *v = 0.75);
            }
            let w = rng.vec(width, 1.0);
            let bias = rng.vec(width, 1.0);
            let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
            let wt = Tensor::from_f32(gpu, &[width], &w).unwrap();
            let bt = Tensor::from_f32(gpu, &[width], &bias).unwrap();
            let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
            run_one(
                k,
                norm::layer_norm(k, &xt, &wt, &bt, norm::DEFAULT_EPS, &yt).unwrap(),
            );
            let want = norm::layer_norm_reference(&x, &w, &bias, width, norm::DEFAULT_EPS);
            assert_close(
                &format!("{} layer_norm [{rows}, {width}]", b.name),
                &yt.to_vec(gpu).unwrap(),
                &want,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn layer_norm_of_rows_far_from_zero() {
    // Rows of 1000 + U(-1, 1): a one-pass E[x²] − E[x]² would lose every
    // digit here. The f32 sum of 1152 values near 1000 (~1.2e6, ulp 0.125) is
    // off by ≲ log2(W)·ulp/2 ≈ 0.6, so the mean by ≲ 5e-4, which the
    // normalisation multiplies by |w|/std ≤ 1/0.58: ≲ 1e-3; we allow 2e-3.
    let (rows, width) = (6, 1152);
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        let mut rng = Rng::new(60);
        let x: Vec<f32> = rng
            .vec(rows * width, 1.0)
            .iter()
            .map(|v| v + 1000.0)
            .collect();
        let w = rng.vec(width, 1.0);
        let bias = rng.vec(width, 1.0);
        let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
        let wt = Tensor::from_f32(gpu, &[width], &w).unwrap();
        let bt = Tensor::from_f32(gpu, &[width], &bias).unwrap();
        let yt = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
        run_one(k, norm::layer_norm(k, &xt, &wt, &bt, 1e-6, &yt).unwrap());
        let want = norm::layer_norm_reference(&x, &w, &bias, width, 1e-6);
        assert_close(
            &format!("{} layer_norm offset rows", b.name),
            &yt.to_vec(gpu).unwrap(),
            &want,
            2e-3,
            1e-4,
        );
    }
}

#[test]
fn norms_reject_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let x = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let y = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let y_short = Tensor::zeros(gpu, &[3, 8], DType::F32).unwrap();
    let w = Tensor::zeros(gpu, &[8], DType::F32).unwrap();
    let w_short = Tensor::zeros(gpu, &[7], DType::F32).unwrap();
    let w_u32 = Tensor::from_u32(gpu, &[8], &[0; 8]).unwrap();
    let m = Tensor::zeros(gpu, &[2, 24], DType::F32).unwrap();
    let shape = |r: Result<_, Error>| matches!(r, Err(Error::Shape { .. }));
    assert!(shape(norm::rms_norm(k, &x, &w, 1e-6, &y_short)));
    assert!(shape(norm::rms_norm(k, &x, &w_short, 1e-6, &y)));
    assert!(matches!(
        norm::rms_norm(k, &x, &w_u32, 1e-6, &y),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        norm::rms_norm(k, &x, &w, 1e-6, &x),
        Err(Error::Invalid { .. })
    ));
    assert!(matches!(
        norm::rms_norm(k, &x, &w, f32::NAN, &y),
        Err(Error::Invalid { .. })
    ));
    assert!(shape(norm::layer_norm(k, &x, &w, &w_short, 1e-6, &y)));
    // 4 rows at 1 per condition row need 4 condition rows; m has 2.
    assert!(shape(norm::ada_rms_norm(
        k,
        &x,
        Condition::rows(&m, 1),
        1e-6,
        &y
    )));
    assert!(shape(norm::ada_rms_norm(
        k,
        &x,
        Condition::rows(&m, 0),
        1e-6,
        &y
    )));
    assert!(norm::ada_rms_norm(k, &x, Condition::rows(&m, 2), 1e-6, &y).is_ok());
    // Offset past the end of m.
    let off = Condition {
        m: &m,
        offset: 40,
        row_stride: 0,
        rows_per_cond: 4,
    };
    assert!(shape(norm::ada_rms_norm(k, &x, off, 1e-6, &y)));
}

/// The norms run one lane per row on CPU adapters (`norm=rows`, what
/// the other tests here run there) and a workgroup of 256 lanes per row on
/// hardware: run every other test of this file again with a workgroup per
/// row (`D2VLA_KERNELS=norm=lanes,row_lanes=…`) of 32, 256 and a single lane (no reduction tree
/// at all) — with 256 and 1 all but the test of 65535+ rows, which is about
/// the grid and slow with 256 mostly idle lanes (forced through
/// `Kernels::with_choice`).
#[test]
fn other_lane_counts() {
    let all: &[(&str, fn())] = &[
        ("rms_norm_matches_reference", rms_norm_matches_reference),
        (
            "rms_norm_eps_matters_and_rows_fold_onto_a_second_grid_dimension",
            rms_norm_eps_matters_and_rows_fold_onto_a_second_grid_dimension,
        ),
        (
            "ada_rms_norm_matches_reference",
            ada_rms_norm_matches_reference,
        ),
        (
            "ada_rms_norm_reads_one_layer_of_a_stacked_condition_and_broadcasts",
            ada_rms_norm_reads_one_layer_of_a_stacked_condition_and_broadcasts,
        ),
        ("layer_norm_matches_reference", layer_norm_matches_reference),
        (
            "layer_norm_of_rows_far_from_zero",
            layer_norm_of_rows_far_from_zero,
        ),
        ("norms_reject_bad_arguments", norms_reject_bad_arguments),
    ];
    for lanes in ["32", "256", "1"] {
        let tests: Vec<_> = all
            .iter()
            .copied()
            .filter(|t| {
                lanes == "32"
                    || t.0 != "rms_norm_eps_matters_and_rows_fold_onto_a_second_grid_dimension"
            })
            .collect();
        common::with_choice(&format!("norm=lanes,row_lanes={lanes}"), |_| true, &tests);
    }
}
