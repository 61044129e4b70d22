// Masked row softmax, scalar version: any number of columns.
// Prepended to softmax.wgsl (which documents the kernel).
alias V = f32;
alias VU = u32;
alias VB = bool;
fn hsum(v: V) -> f32 { return v; }
fn hmax(v: V) -> f32 { return v; }
// Whether unit j's column is below n.
fn cols_below(j: u32, n: u32) -> VB { return j < n; }
