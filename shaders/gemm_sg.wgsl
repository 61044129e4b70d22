// GEMM, subgroup version (see gemm.wgsl for what it computes and its bindings).
// This file is appended to gemm.wgsl to form a module of its own, built only on
// adapters with the SUBGROUP feature: naga rejects subgroup builtins elsewhere.
//
// ---------------------------------------------------------------- gemm_sg
override SG: u32 = 8u;        // subgroup size the version is written for
override SG_WG: u32 = 64u;    // invocations per workgroup
const NC: u32 = 2u;           // columns per lane

@compute @workgroup_size(SG_WG)
fn gemm_sg(
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let sg_index = lid / SG;
    let m0 = wg.y * SG;
    let col0 = (wg.x * (SG_WG / SG) + sg_index) * SG * NC + lane * NC; // within the part
    // This lane's X row, and its W rows (clamped: out-of-range results are dropped).
    let xrow = min(m0 + lane, p.m - 1u);
    var wrow: array<u32, NC>;
    for (var j = 0u; j < NC; j++) {
        wrow[j] = min(col0 + j, p.n_part - 1u) * p.w_stride4;
    }
    var acc: array<array<f32, NC>, 8>;
    let kl = k_per_load();
    let steps = (p.k + kl - 1u) / kl;
    for (var s = 0u; s < steps; s++) {
        let k = s * kl;
        let xa = load_x4(xrow, k);
        var xb = vec4<f32>(0.0);
        if (W_BF16) { xb = load_x4(xrow, k + 4u); }
        var wv: array<vec4<u32>, NC>;
        for (var j = 0u; j < NC; j++) { wv[j] = w[wrow[j] + s]; }
        for (var r = 0u; r < 8u; r++) {
            let ra = subgroupShuffle(xa, r);
            var rb = vec4<f32>(0.0);
            if (W_BF16) { rb = subgroupShuffle(xb, r); }
            for (var j = 0u; j < NC; j++) {
                acc[r][j] += dot_w(wv[j], ra, rb);
            }
        }
    }
    for (var r = 0u; r < 8u; r++) {
        if (EPILOGUE == 5u) {
            if (col0 < p.n_part) { store(m0 + r, p.n0 + col0, acc[r][0], acc[r][1]); }
        } else {
            for (var j = 0u; j < NC; j++) {
                if (col0 + j < p.n_part) { store(m0 + r, p.n0 + col0 + j, acc[r][j], 0.0); }
            }
        }
    }
}

