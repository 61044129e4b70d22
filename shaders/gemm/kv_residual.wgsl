// Fused gated KV residual (SPEC §6 step 4): the store of GEMM epilogue 6.
// Joined after gemm.wgsl (and gemm_sg.wgsl) in every GEMM module, so the
// adapter head's fc2 writes the refined anchor straight into a fast-memory
// slot with no intermediate [P, 2·kv] tensor:
//   a = [ΔK | ΔV] for row m (a slot), N = 2·kv columns;
//   K_ref[m][n] = K[m][n] + tanh(gk)·ΔK[m][n]   (written at kd_off)
//   V_ref[m][n] = V[m][n] + tanh(gv)·ΔV[m][n]   (written at vd_off)
// the anchor K, V read from binding 4 (`gate`) at ak_off, av_off, and the
// residual zero where valid[m] == 0 — exactly the anchor there. The four
// offsets are SlotRefs (slot.wgsl): fixed, or the anchor's and the refined
// block's ring slots read per call.

// (ak, av, kd, vd): the four block offsets.
fn kv_at() -> vec4<u32> {
    if (SLOTTED) { return kv_base; }
    return vec4<u32>(p.ak_off.base, p.av_off.base, p.kd_off.base, p.vd_off.base);
}

fn store_kv_residual(m: u32, n: u32, a: f32) {
    let keep = valid[m] != 0u;
    if (n < p.kv) {
        let i = m * p.kv + n;
        y[kv_at().z + i] = gate[kv_at().x + i] + select(0.0, tanh(p.gk) * a, keep);
    } else {
        let i = m * p.kv + (n - p.kv);
        y[kv_at().w + i] = gate[kv_at().y + i] + select(0.0, tanh(p.gv) * a, keep);
    }
}
