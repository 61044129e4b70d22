//! Masked softmax against its f64 reference on every backend: random rows
//! with and without a column mask and row lengths, odd and vec4 widths,
//! fully masked rows, a single valid column, ties, large magnitudes,
//! garbage in masked entries, in place, more rows than one grid dimension
//! holds, and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::softmax::{softmax, softmax_reference};
use d2vla::kernels::{run, DType, Error, Kernels, Tensor};

// Tolerances. Each probability is exp(v − M)/S with one f32 rounding in
// v = scale·x (≤ 3e-7 absolute here), exp (Vulkan allows 3 + 2|x| ulp, so
// ≲ 25 ulp ≈ 1.5e-6 relative for the exponents that matter), S summed over
// ≤ 3872 terms (≲ 12 roundings) and a division: ≲ 3e-6 relative. We allow
// 1e-5 relative; probabilities too small for that are covered by 1e-7
// absolute (they are < 1e-7 anyway, far from any plausible bug).
const ATOL: f64 = 1e-7;
const RTOL: f64 = 1e-5;

struct Case<'a> {
    x: &'a [f32],
    rows: usize,
    cols: usize,
    scale: f32,
    mask: Option<&'a [u32]>,
    lens: Option<&'a [u32]>,
}

/// Runs one case (out of place, or in place) and returns the GPU output.
fn gpu_softmax(k: &Kernels, c: &Case, in_place: bool) -> Vec<f32> {
    let gpu = k.gpu();
    let xt = Tensor::from_f32(gpu, &[c.rows, c.cols], c.x).unwrap();
    let mt = c.mask.map(|m| Tensor::from_u32(gpu, &[c.cols], m).unwrap());
    let lt = c.lens.map(|l| Tensor::from_u32(gpu, &[c.rows], l).unwrap());
    let out = if in_place {
        run(
            gpu,
            &[&softmax(k, &xt, c.scale, mt.as_ref(), lt.as_ref(), &xt).unwrap()],
        )
        .unwrap();
        xt.to_vec(gpu).unwrap()
    } else {
        let yt =
            Tensor::from_f32(gpu, &[c.rows, c.cols], &vec![f32::NAN; c.rows * c.cols]).unwrap();
        run(
            gpu,
            &[&softmax(k, &xt, c.scale, mt.as_ref(), lt.as_ref(), &yt).unwrap()],
        )
        .unwrap();
        assert_eq!(xt.to_vec(gpu).unwrap(), c.x, "softmax wrote its input");
        yt.to_vec(gpu).unwrap()
    };
    assert!(out.iter().all(|v| v.is_finite()), "non-finite output");
    out
}

fn check(name: &str, k: &Kernels, c: &Case, in_place: bool) -> Vec<f32> {
    let got = gpu_softmax(k, c, in_place);
    let want = softmax_reference(c.x, c.cols, c.scale, c.mask, c.lens);
    let what = format!(
        "{name} softmax [{}, {}] scale {} mask {} lens {} in place {in_place}",
        c.rows,
        c.cols,
        c.scale,
        c.mask.is_some(),
        c.lens.is_some()
    );
    assert_close(&what, &got, &want, ATOL, RTOL);
    // Masked entries are exactly zero, not merely small.
    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
        if w == 0.0 {
            assert_eq!(g, 0.0, "{what}: entry {i} is masked but holds {g}");
        }
    }
    got
}

#[test]
fn softmax_matches_reference_with_and_without_masks() {
    let shapes = [
        (1, 1),
        (3, 7),
        (5, 64),
        (9, 257),
        (4, 3872),
        (2, 1001),
        (3, 4),
    ];
    for b in backends() {
        let k = &b.kernels;
        for (i, &(rows, cols)) in shapes.iter().enumerate() {
            let mut rng = Rng::new(1 + i as u64);
            let x = rng.vec(rows * cols, 4.0);
            let mask: Vec<u32> = (0..cols).map(|_| (rng.below(10) >= 3) as u32).collect();
            let lens: Vec<u32> = (0..rows).map(|_| rng.below(cols + 3) as u32).collect();
            for (scale, m, l) in [
                (0.0625, false, false),
                (0.3, true, false),
                (0.0625, false, true),
                (1.0, true, true),
            ] {
                let c = Case {
                    x: &x,
                    rows,
                    cols,
                    scale,
                    mask: m.then_some(&mask[..]),
                    lens: l.then_some(&lens[..]),
                };
                check(&b.name, k, &c, false);
            }
        }
    }
}

#[test]
fn softmax_edge_cases() {
    for b in backends() {
        let k = &b.kernels;
        for cols in [37, 40] {
            let mut rng = Rng::new(cols as u64);
            let rows = 6;
            let mut x = rng.vec(rows * cols, 2.0);
            // Row 1: ties, every value equal (each valid entry gets 1/n).
            x[cols..2 * cols].iter_mut().for_each(|v| *v = 0.5);
            // Row 2: large magnitudes, one dominant entry.
            for (j, v) in x[2 * cols..3 * cols].iter_mut().enumerate() {
                *v = if j % 2 == 0 { 1.0e4 } else { -1.0e4 } + j as f32;
            }
            // Row 3: garbage in masked columns must not leak into valid ones.
            let mask: Vec<u32> = (0..cols).map(|j| (j % 3 != 0) as u32).collect();
            for j in (0..cols).step_by(3) {
                x[3 * cols + j] = 1.0e30;
            }
            // Row 0 keeps nothing (len 0); row 4 one column (len 2, and
            // column 0 is masked); row 5 all (a length past C is C).
            let lens: Vec<u32> = vec![0, cols as u32, cols as u32, cols as u32, 2, 1000];
            let c = Case {
                x: &x,
                rows,
                cols,
                scale: 1.0,
                mask: Some(&mask),
                lens: Some(&lens),
            };
            let got = check(&b.name, k, &c, false);
            assert!(
                got[..cols].iter().all(|&v| v == 0.0),
                "{}: a fully masked row must be zeros",
                b.name
            );
            assert_eq!(
                got[4 * cols + 1],
                1.0,
                "{}: the single valid column gets exactly 1",
                b.name
            );
            let n_valid = mask.iter().filter(|&&m| m != 0).count() as f32;
            for j in 0..cols {
                if mask[j] != 0 {
                    let want = 1.0 / n_valid;
                    assert!(
                        (got[cols + j] - want).abs() <= 1e-6 * want,
                        "{}: ties must share equally",
                        b.name
                    );
                }
            }
            // In place gives the same.
            let again = gpu_softmax(k, &c, true);
            assert_close(
                &format!("{} in place", b.name),
                &again,
                &got.iter().map(|&v| v as f64).collect::<Vec<_>>(),
                0.0,
                0.0,
            );
            // A mask of all zeros: every row zeros.
            let none = vec![0u32; cols];
            let c = Case {
                x: &x,
                rows,
                cols,
                scale: 1.0,
                mask: Some(&none),
                lens: None,
            };
            assert!(
                gpu_softmax(k, &c, false).iter().all(|&v| v == 0.0),
                "{}: all masked",
                b.name
            );
        }
    }
}

#[test]
fn softmax_in_place_and_many_rows() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        let rows = gpu.limits().max_compute_workgroups_per_dimension as usize + 3;
        for cols in [5, 8] {
            let mut rng = Rng::new(70 + cols as u64);
            let x = rng.vec(rows * cols, 3.0);
            let lens: Vec<u32> = (0..rows).map(|r| (r % (cols + 1)) as u32).collect();
            let c = Case {
                x: &x,
                rows,
                cols,
                scale: 0.5,
                mask: None,
                lens: Some(&lens),
            };
            check(&b.name, k, &c, true);
        }
    }
}

#[test]
fn softmax_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let x = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let y_bad = Tensor::zeros(gpu, &[4, 7], DType::F32).unwrap();
    let mask_short = Tensor::from_u32(gpu, &[7], &[1; 7]).unwrap();
    let mask_f32 = Tensor::zeros(gpu, &[8], DType::F32).unwrap();
    let lens = Tensor::from_u32(gpu, &[4], &[8; 4]).unwrap();
    let lens_bad = Tensor::from_u32(gpu, &[8], &[8; 8]).unwrap();
    let ids = Tensor::from_u32(gpu, &[4, 8], &[0; 32]).unwrap();
    assert!(matches!(
        softmax(k, &x, 1.0, None, None, &y_bad),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        softmax(k, &x, 1.0, Some(&mask_short), None, &x),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        softmax(k, &x, 1.0, Some(&mask_f32), None, &x),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        softmax(k, &x, 1.0, None, Some(&lens_bad), &x),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        softmax(k, &ids, 1.0, None, None, &x),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        softmax(k, &x, f32::INFINITY, None, None, &x),
        Err(Error::Invalid { .. })
    ));
    assert!(softmax(k, &x, 1.0, None, Some(&lens), &x).is_ok());
}

/// The row kernels take 32 lanes per row on CPU adapters and 256 on
/// hardware: run every other test of this file again with 256 lanes, and
/// with a single lane (no reduction tree at all) — all but the test of
/// 65535+ rows, which is about the grid and slow with 256 mostly idle lanes
/// (`row_lanes=…` forced through `Kernels::with_choice`).
#[test]
fn other_lane_counts() {
    for lanes in ["256", "1"] {
        common::with_choice(
            &format!("row_lanes={lanes}"),
            |_| true,
            &[
                (
                    "softmax_matches_reference_with_and_without_masks",
                    softmax_matches_reference_with_and_without_masks,
                ),
                ("softmax_edge_cases", softmax_edge_cases),
                (
                    "softmax_rejects_bad_arguments",
                    softmax_rejects_bad_arguments,
                ),
            ],
        );
    }
}
