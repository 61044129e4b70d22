// Fused gated KV residual (SPEC §6 step 4): the store of GEMM epilogue 6.
// Joined after gemm.wgsl (and gemm_sg.wgsl) in every GEMM module, so the
// adapter head's fc2 writes the refined anchor straight into a fast-memory
// slot with no intermediate [P, 2·kv] tensor:
//   a = [ΔK | ΔV] for row m (a slot), N = 2·kv columns;
//   K_ref[m][n] = K[m][n] + tanh(gk)·ΔK[m][n]   (written at kd_off)
//   V_ref[m][n] = V[m][n] + tanh(gv)·ΔV[m][n]   (written at vd_off)
// the anchor K, V read from binding 4 (`gate`) at ak_off, av_off, and the
// residual zero where valid[m] == 0 — exactly the anchor there.

fn store_kv_residual(m: u32, n: u32, a: f32) {
    let keep = valid[m] != 0u;
    if (n < p.kv) {
        let i = m * p.kv + n;
        y[p.kd_off + i] = gate[p.ak_off + i] + select(0.0, tanh(p.gk) * a, keep);
    } else {
        let i = m * p.kv + (n - p.kv);
        y[p.vd_off + i] = gate[p.av_off + i] + select(0.0, tanh(p.gv) * a, keep);
    }
}
