// The GEMM input gradient's portable entry: appended to a dtype file and
// gemm_backward.wgsl (what it computes, the bindings). Every lane loads the
// ROWS values of dY of each weight row itself.

@compute @workgroup_size(WG)
fn gemm_input_grad(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c0 = 4u * (wid.x * WG + lid);
    let m0 = wid.y * ROWS;
    if (c0 >= p.k || m0 >= p.m) {
        return;
    }
    // The loops over ROWS (a pipeline constant) unroll: acc and at are registers.
    var acc: array<vec4<f32>, MAX_ROWS>;
    var at: array<u32, MAX_ROWS>;
    for (var r = 0u; r < ROWS; r++) {
        acc[r] = vec4<f32>(0.0);
        at[r] = row_at(m0, r, p.n) + p.n_first;
    }
    for (var o = 0u; o < p.n_rows; o++) {
        var wv = weight4(p.w_first + o, c0);
        if (p.scaled != 0u) {
            wv *= scale[p.scale_off + p.n_first + o];
        }
        for (var r = 0u; r < ROWS; r++) { acc[r] += dy[at[r] + o] * wv; }
    }
    if (p.n2 > 0u) {
        for (var r = 0u; r < ROWS; r++) { at[r] = row_at(m0, r, p.n2); }
        for (var o = 0u; o < p.n2; o++) {
            let wv = weight4(p.w_first + p.n_rows + o, c0);
            for (var r = 0u; r < ROWS; r++) { acc[r] += dy2[at[r] + o] * wv; }
        }
    }
    if (p.n3 > 0u) {
        for (var r = 0u; r < ROWS; r++) { at[r] = row_at(m0, r, p.n3); }
        for (var o = 0u; o < p.n3; o++) {
            let wv = weight4(p.w_first + p.n_rows + p.n2 + o, c0);
            for (var r = 0u; r < ROWS; r++) { acc[r] += dy3[at[r] + o] * wv; }
        }
    }
    for (var r = 0u; r < ROWS; r++) {
        let m = m0 + r;
        if (m >= p.m) { break; }
        for (var c = 0u; c < 4u; c++) {
            if (c0 + c < p.k) { put(m, c0 + c, acc[r][c]); }
        }
    }
}
