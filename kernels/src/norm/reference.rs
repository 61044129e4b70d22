//! CPU references of the norm family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

fn inv_rms(row: &[f32], eps: f32) -> f64 {
    let ms = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / row.len() as f64;
    1.0 / (ms + eps as f64).sqrt()
}

/// [`rms_norm`] in f64.
pub fn rms_norm_reference(x: &[f32], w: &[f32], width: usize, eps: f32) -> Vec<f64> {
    x.chunks(width)
        .flat_map(|row| {
            let r = inv_rms(row, eps);
            row.iter()
                .zip(w)
                .map(move |(&v, &wi)| v as f64 * r * (1.0 + wi as f64))
        })
        .collect()
}

/// [`ada_rms_norm`] in f64, with the condition laid out as [`Condition`] says.
pub fn ada_rms_norm_reference(
    x: &[f32],
    m: &[f32],
    offset: usize,
    row_stride: usize,
    rows_per_cond: usize,
    width: usize,
    eps: f32,
) -> Vec<f64> {
    x.chunks(width)
        .enumerate()
        .flat_map(|(i, row)| {
            let scale = offset + (i / rows_per_cond) * row_stride;
            let shift = scale + width;
            let r = inv_rms(row, eps);
            (0..width)
                .map(move |j| row[j] as f64 * r * (1.0 + m[scale + j] as f64) + m[shift + j] as f64)
        })
        .collect()
}

/// [`layer_norm`] in f64.
pub fn layer_norm_reference(x: &[f32], w: &[f32], b: &[f32], width: usize, eps: f32) -> Vec<f64> {
    x.chunks(width)
        .flat_map(|row| {
            let n = row.len() as f64;
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            let r = 1.0 / (var + eps as f64).sqrt();
            (0..row.len()).map(move |j| (row[j] as f64 - mean) * r * w[j] as f64 + b[j] as f64)
        })
        .collect()
}
