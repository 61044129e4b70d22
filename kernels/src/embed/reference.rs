//! CPU references of the embed family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// [`embed`] in f64 over a table of `width`-wide rows (the values the GPU
/// holds: round bf16 tables first); ids ≥ V give zero rows.
pub fn embed_reference(ids: &[u32], table: &[f32], width: usize, scale: f32) -> Vec<f64> {
    let vocab = table.len() / width.max(1);
    ids.iter()
        .flat_map(|&id| {
            let id = id as usize;
            (0..width).map(move |e| {
                if id < vocab {
                    scale as f64 * table[id * width + e] as f64
                } else {
                    0.0
                }
            })
        })
        .collect()
}
