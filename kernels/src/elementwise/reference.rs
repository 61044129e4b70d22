//! CPU references of the elementwise family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// [`add`] in f64.
pub fn add_reference(a: &[f32], b: &[f32]) -> Vec<f64> {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| x as f64 + y as f64)
        .collect()
}

/// [`scaled_copy`] in f64: `dst` as it is after the copy.
pub fn copy_reference(
    src: &[f32],
    src_offset: usize,
    dst: &[f32],
    dst_offset: usize,
    n: usize,
    scale: f32,
) -> Vec<f64> {
    let mut out: Vec<f64> = dst.iter().map(|&v| v as f64).collect();
    for i in 0..n {
        out[dst_offset + i] = scale as f64 * src[src_offset + i] as f64;
    }
    out
}
