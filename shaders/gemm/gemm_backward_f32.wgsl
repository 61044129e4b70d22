// gemm_backward, f32 weights: prepended to gemm_backward.wgsl.
@group(0) @binding(2) var<storage, read> w: array<f32>;
fn weight(o: u32, k: u32) -> f32 {
    return w[o * p.w_row_words + k];
}
