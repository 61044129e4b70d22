// gemm_backward, bf16 weights (two a word, the even k in the low half):
// prepended to gemm_backward.wgsl.
@group(0) @binding(2) var<storage, read> w: array<u32>;
fn weight(o: u32, k: u32) -> f32 {
    let word = w[o * p.w_row_words + k / 2u];
    return bitcast<f32>(((word >> (16u * (k & 1u))) & 0xffffu) << 16u);
}
