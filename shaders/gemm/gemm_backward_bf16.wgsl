// gemm_backward, bf16 weights (two a word, the even k in the low half):
// prepended to gemm_backward.wgsl.
@group(0) @binding(2) var<storage, read> w: array<u32>;
fn weight4(o: u32, k0: u32) -> vec4<f32> {
    let row = o * p.w_row_words;
    let lo = w[row + k0 / 2u];
    let hi = w[row + min(k0 / 2u + 1u, (p.k - 1u) / 2u)];
    return bitcast<vec4<f32>>(vec4(lo << 16u, lo & 0xffff0000u, hi << 16u, hi & 0xffff0000u));
}
