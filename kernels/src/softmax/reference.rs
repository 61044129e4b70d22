//! CPU references of the softmax family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// [`softmax`] in f64 over `x` `[rows, cols]`.
pub fn softmax_reference(
    x: &[f32],
    cols: usize,
    scale: f32,
    column_mask: Option<&[u32]>,
    row_lens: Option<&[u32]>,
) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    for (r, row) in x.chunks(cols).enumerate() {
        let valid = |j: usize| {
            column_mask.is_none_or(|m| m[j] != 0) && row_lens.is_none_or(|l| j < l[r] as usize)
        };
        let v: Vec<f64> = row.iter().map(|&e| scale as f64 * e as f64).collect();
        let max = (0..cols)
            .filter(|&j| valid(j))
            .map(|j| v[j])
            .fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = (0..cols)
            .filter(|&j| valid(j))
            .map(|j| (v[j] - max).exp())
            .sum();
        out.extend((0..cols).map(|j| {
            if valid(j) {
                (v[j] - max).exp() / sum
            } else {
                0.0
            }
        }));
    }
    out
}
