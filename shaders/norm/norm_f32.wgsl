// Row normalizations, scalar version: one f32 per load, any width.
// Prepended to norm.wgsl (which documents the kernels).
alias V = f32;
fn hsum(v: V) -> f32 { return v; }
