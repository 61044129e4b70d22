//! CPU references of the time family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

use super::*;

/// The embedding in f64, as openpi computes it (float64 throughout).
pub fn sinusoid_reference(
    tau: &[f32],
    dim: usize,
    min_period: f64,
    max_period: f64,
) -> Result<Vec<f64>> {
    let periods = periods(dim, min_period, max_period)?;
    let mut out = Vec::with_capacity(tau.len() * dim);
    for &t in tau {
        let angles: Vec<f64> = periods
            .iter()
            .map(|p| 2.0 * std::f64::consts::PI / p * t as f64)
            .collect();
        out.extend(angles.iter().map(|a| a.sin()));
        out.extend(angles.iter().map(|a| a.cos()));
    }
    Ok(out)
}
