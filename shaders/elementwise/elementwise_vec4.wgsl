// Elementwise kernels, vec4 version: counts and offsets multiples of 4.
// Prepended to elementwise.wgsl (which documents the kernels).
alias V = vec4<f32>;
