// Elementwise kernels, scalar version: any count and offsets.
// Prepended to elementwise.wgsl (which documents the kernels).
alias V = f32;
