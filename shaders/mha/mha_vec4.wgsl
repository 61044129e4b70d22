// Dense multi-head attention, vec4 version: head dim, offsets and strides
// all multiples of 4, four elements per load (CPU adapters are bound by the
// number of loads). Prepended to mha.wgsl (which documents the kernel).
alias V = vec4<f32>;
fn vdot(a: V, b: V) -> f32 { return dot(a, b); }
