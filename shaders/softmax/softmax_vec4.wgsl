// Masked row softmax, vec4 version: the number of columns is a multiple of 4,
// four columns per load (CPU adapters are bound by the number of loads).
// Prepended to softmax.wgsl (which documents the kernel).
alias V = vec4<f32>;
alias VU = vec4<u32>;
alias VB = vec4<bool>;
fn hsum(v: V) -> f32 { return v.x + v.y + v.z + v.w; }
fn hmax(v: V) -> f32 { return max(max(v.x, v.y), max(v.z, v.w)); }
// Whether each of unit j's four columns is below n.
fn cols_below(j: u32, n: u32) -> VB {
    return vec4<u32>(4u * j) + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(n);
}
