// GEMM, split output (appended to gemm.wgsl in the SPLIT modules): a joined
// Q|K|V projection's K and V columns go to y2 (binding 9), each block at the
// KV residual's kd/vd offsets (kv_residual.wgsl), Q's through Y as usual.

@group(0) @binding(9) var<storage, read_write> y2: array<f32>;

fn store_split(m: u32, n: u32, v: f32) {
    let j = n - p.split_q;
    if (j < p.kv) {
        y2[kv_at().z + m * p.kv + j] = v;
    } else {
        y2[kv_at().w + m * p.kv + (j - p.kv)] = v;
    }
}
