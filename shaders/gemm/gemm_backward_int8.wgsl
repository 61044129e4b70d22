// gemm_backward, int8 weights (SPEC §11; the row layout of gemm::quant: the
// row's values, four a word from the low byte, then its f32 scales from word
// p.q_scales, one per p.q_group values): prepended to gemm_backward.wgsl.
// w[o, k] = q · scale, the value the forward's load of W gives.
@group(0) @binding(2) var<storage, read> w: array<u32>;
fn weight(o: u32, k: u32) -> f32 {
    let row = o * p.w_row_words;
    let q = bitcast<i32>(w[row + k / 4u] << (24u - 8u * (k % 4u))) >> 24u;
    return f32(q) * bitcast<f32>(w[row + p.q_scales + k / p.q_group]);
}
