// Dense multi-head attention, scalar version: any head dim, offsets and
// strides. Prepended to mha.wgsl (which documents the kernel).
alias V = f32;
fn vdot(a: V, b: V) -> f32 { return a * b; }
