// GEMM without a split output (appended to gemm.wgsl in the plain modules):
// SPLIT is never set there, so nothing is stored and binding 9 does not exist.

fn store_split(m: u32, n: u32, v: f32) {}
