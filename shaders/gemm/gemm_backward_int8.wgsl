// gemm_backward, int8 weights (SPEC §11; the row layout of gemm::quant: the
// row's values, four a word from the low byte, then its f32 scales from word
// p.q_scales, one per p.q_group values): prepended to gemm_backward.wgsl.
// w[o, k] = q · scale, the value the forward's load of W gives. k0…k0+3 are
// one word, and one group (a group is a multiple of 16 values).
@group(0) @binding(2) var<storage, read> w: array<u32>;
fn weight4(o: u32, k0: u32) -> vec4<f32> {
    let row = o * p.w_row_words;
    let word = w[row + k0 / 4u];
    let q = bitcast<vec4<i32>>(vec4(word << 24u, word << 16u, word << 8u, word)) >> vec4(24u);
    return vec4<f32>(q) * bitcast<f32>(w[row + p.q_scales + k0 / p.q_group]);
}
