//! The sinusoidal time embedding against its f64 reference (openpi's
//! float64 formula) on every backend: the flow schedule's τ values, random
//! τ, several widths including the `pi05` 1024, a grid folded onto two
//! dimensions, the endpoints of the period range, and the argument errors.

use crate::common;

use common::{backends, Rng};
use d2vla::kernels::time::{
    self, frequency_table, periods, sinusoid, sinusoid_reference, MAX_PERIOD, MIN_PERIOD,
};
use d2vla::kernels::{run, DType, Error, Kernels, Tensor};

/// Runs the kernel and compares entry by entry. Tolerance: the GPU forms
/// τ·f in f32 (f rounded from f64, then the product: ≤ |τ·f|·2⁻²³ turns of
/// error, doubled here), and the reduced sine adds ≲ 1e-6; the bound scales
/// with the angle because the angle's own f32 rounding does.
fn check(k: &Kernels, name: &str, tau: &[f32], dim: usize) -> Vec<f32> {
    let gpu = k.gpu();
    let freqs = frequency_table(gpu, dim, MIN_PERIOD, MAX_PERIOD).unwrap();
    let tt = Tensor::from_f32(gpu, &[tau.len()], tau).unwrap();
    let out = Tensor::from_f32(gpu, &[tau.len(), dim], &vec![f32::NAN; tau.len() * dim]).unwrap();
    run(gpu, &[&sinusoid(k, &tt, &freqs, &out).unwrap()]).unwrap();
    let got = out.to_vec(gpu).unwrap();
    let want = sinusoid_reference(tau, dim, MIN_PERIOD, MAX_PERIOD).unwrap();
    let ps = periods(dim, MIN_PERIOD, MAX_PERIOD).unwrap();
    let half = dim / 2;
    for (idx, (&g, &w)) in got.iter().zip(&want).enumerate() {
        let (b, j) = (idx / dim, idx % dim);
        let turns = (tau[b] as f64 / ps[j % half]).abs();
        let tol = 2.0 * std::f64::consts::PI * turns * 2f64.powi(-22) + 2e-6;
        assert!(
            ((g as f64) - w).abs() <= tol,
            "{name} dim {dim}: τ = {}, entry {j} is {g}, the reference {w} (tolerance {tol:.2e})",
            tau[b]
        );
    }
    got
}

#[test]
fn time_embedding_matches_reference() {
    let mut rng = Rng::new(3);
    // The 10-step Euler schedule τ = 1 − k/10, the endpoints, random τ.
    let mut tau: Vec<f32> = (0..10).map(|k| 1.0 - k as f32 / 10.0).collect();
    tau.push(0.0);
    tau.extend((0..6).map(|_| rng.uniform() * 0.5 + 0.5));
    for b in backends() {
        for dim in [2, 6, 34, 1024] {
            let got = check(&b.kernels, &b.name, &tau, dim);
            // τ = 0 (row 10): every sine is 0 and every cosine 1, exactly.
            let half = dim / 2;
            let row = &got[10 * dim..11 * dim];
            assert!(
                row[..half].iter().all(|&v| v == 0.0) && row[half..].iter().all(|&v| v == 1.0),
                "{}: τ = 0",
                b.name
            );
        }
    }
}

#[test]
fn time_embedding_over_a_folded_grid() {
    // B·dim/2 invocations beyond 65535 workgroups of 64.
    let mut rng = Rng::new(4);
    let tau: Vec<f32> = (0..8200).map(|_| rng.uniform() * 0.5 + 0.5).collect();
    for b in backends() {
        check(&b.kernels, &b.name, &tau, 1024);
    }
}

#[test]
fn periods_span_the_range() {
    let ps = periods(1024, MIN_PERIOD, MAX_PERIOD).unwrap();
    assert_eq!(ps.len(), 512);
    assert!(
        (ps[0] - 4e-3).abs() < 1e-15 && (ps[511] - 4.0).abs() < 1e-12,
        "{} … {}",
        ps[0],
        ps[511]
    );
    // Geometric spacing: constant ratio (max/min)^(1/511).
    let r = (1000f64).powf(1.0 / 511.0);
    assert!(ps.windows(2).all(|w| (w[1] / w[0] - r).abs() < 1e-12));
    assert_eq!(
        periods(2, MIN_PERIOD, MAX_PERIOD).unwrap(),
        vec![MIN_PERIOD]
    );
}

#[test]
fn time_embedding_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    assert!(matches!(
        periods(7, MIN_PERIOD, MAX_PERIOD),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        periods(0, MIN_PERIOD, MAX_PERIOD),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        periods(8, 0.0, MAX_PERIOD),
        Err(Error::Invalid { .. })
    ));
    assert!(matches!(
        time::frequency_table(gpu, 8, MIN_PERIOD, f64::NAN),
        Err(Error::Invalid { .. })
    ));
    let freqs = frequency_table(gpu, 8, MIN_PERIOD, MAX_PERIOD).unwrap();
    let tau = Tensor::from_f32(gpu, &[3], &[0.5; 3]).unwrap();
    let tau_u32 = Tensor::from_u32(gpu, &[3], &[0; 3]).unwrap();
    let out = Tensor::zeros(gpu, &[3, 8], DType::F32).unwrap();
    let out_bad = Tensor::zeros(gpu, &[3, 6], DType::F32).unwrap();
    assert!(matches!(
        sinusoid(k, &tau, &freqs, &out_bad),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        sinusoid(k, &tau_u32, &freqs, &out),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        sinusoid(k, &out, &freqs, &out),
        Err(Error::Shape { .. })
    ));
    assert!(sinusoid(k, &tau, &freqs, &out).is_ok());
}
