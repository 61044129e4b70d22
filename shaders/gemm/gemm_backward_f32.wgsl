// gemm_backward, f32 weights: prepended to gemm_backward.wgsl.
@group(0) @binding(2) var<storage, read> w: array<f32>;
fn weight4(o: u32, k0: u32) -> vec4<f32> {
    let row = o * p.w_row_words;
    let last = p.k - 1u;
    return vec4(w[row + k0], w[row + min(k0 + 1u, last)], w[row + min(k0 + 2u, last)],
                w[row + min(k0 + 3u, last)]);
}
