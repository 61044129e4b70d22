// The GEMM input gradient's subgroup entry, for 8-lane subgroups (lavapipe):
// appended to a dtype file, gemm_backward.wgsl (what it computes, the
// bindings) and lane.wgsl (b4, the broadcast). A workgroup is one subgroup;
// ROWS is a multiple of 4 (QR = ROWS / 4 vec4s of rows).
//
// The weight rows go 8 at a time: lane i loads the ROWS values of dY of row
// o0 + i (QR vec4 loads' worth: 4 rows a vec4), and for each of the 8 rows
// every lane receives them by broadcast, then loads its 4 weights and does
// 4·ROWS multiply-adds. A lane loads 2 dY values a weight row where the
// portable entry loads 16 (a CPU adapter loads per lane, and loads set its
// speed). Lanes whose columns are past K still load and broadcast; they
// store nothing.

// Rows as vec4s.
override QR: u32 = 4u;

// The dY values of rows 4q…4q+3 of the block at column o of a dense
// [M, stride] source (src 0: dy, 1: dy2, 2: dy3), for q < QR.
fn dy_rows(src: u32, m0: u32, stride: u32, off: u32, o: u32) -> array<vec4<f32>, 4> {
    var v: array<vec4<f32>, 4>;
    for (var q = 0u; q < QR; q++) {
        let a = vec4(row_at(m0, 4u * q, stride), row_at(m0, 4u * q + 1u, stride),
                     row_at(m0, 4u * q + 2u, stride), row_at(m0, 4u * q + 3u, stride)) + off + o;
        if (src == 0u) {
            v[q] = vec4(dy[a.x], dy[a.y], dy[a.z], dy[a.w]);
        } else if (src == 1u) {
            v[q] = vec4(dy2[a.x], dy2[a.y], dy2[a.z], dy2[a.w]);
        } else {
            v[q] = vec4(dy3[a.x], dy3[a.y], dy3[a.z], dy3[a.w]);
        }
    }
    return v;
}

// acc += lane j's dY rows ⊗ w[row, c0…c0+3].
fn fold1(acc: array<vec4<f32>, MAX_ROWS>, d: array<vec4<f32>, 4>, j: u32, row: u32, c0: u32)
    -> array<vec4<f32>, MAX_ROWS> {
    var a = acc;
    let wv = weight4(row, c0);
    for (var q = 0u; q < QR; q++) {
        let b = b4(d[q], j);
        a[4u * q] += b.x * wv;
        a[4u * q + 1u] += b.y * wv;
        a[4u * q + 2u] += b.z * wv;
        a[4u * q + 3u] += b.w * wv;
    }
    return a;
}

// acc += the n weight rows from w0 of one source (columns off… of its dY).
fn sweep(acc: array<vec4<f32>, MAX_ROWS>, src: u32, m0: u32, stride: u32, off: u32, n: u32,
         w0: u32, c0: u32, lane: u32) -> array<vec4<f32>, MAX_ROWS> {
    var a = acc;
    for (var o0 = 0u; o0 < n; o0 += 8u) {
        let o = min(o0 + lane, n - 1u);
        var d = dy_rows(src, m0, stride, off, o);
        if (src == 0u && p.scaled != 0u) {
            let c = scale[p.scale_off + off + o];
            for (var q = 0u; q < QR; q++) { d[q] *= c; }
        }
        let left = n - o0;
        a = fold1(a, d, 0u, w0 + o0, c0);
        if (left > 1u) { a = fold1(a, d, 1u, w0 + o0 + 1u, c0); }
        if (left > 2u) { a = fold1(a, d, 2u, w0 + o0 + 2u, c0); }
        if (left > 3u) { a = fold1(a, d, 3u, w0 + o0 + 3u, c0); }
        if (left > 4u) { a = fold1(a, d, 4u, w0 + o0 + 4u, c0); }
        if (left > 5u) { a = fold1(a, d, 5u, w0 + o0 + 5u, c0); }
        if (left > 6u) { a = fold1(a, d, 6u, w0 + o0 + 6u, c0); }
        if (left > 7u) { a = fold1(a, d, 7u, w0 + o0 + 7u, c0); }
    }
    return a;
}

@compute @workgroup_size(8)
fn gemm_input_grad(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let c = 4u * (wid.x * 8u + lane);
    let c0 = min(c, 4u * ((p.k - 1u) / 4u));
    let m0 = wid.y * ROWS;
    var acc: array<vec4<f32>, MAX_ROWS>;
    if (p.n_rows > 0u) {
        acc = sweep(acc, 0u, m0, p.n, p.n_first, p.n_rows, p.w_first, c0, lane);
    }
    if (p.n2 > 0u) {
        acc = sweep(acc, 1u, m0, p.n2, 0u, p.n2, p.w_first + p.n_rows, c0, lane);
    }
    if (p.n3 > 0u) {
        acc = sweep(acc, 2u, m0, p.n3, 0u, p.n3, p.w_first + p.n_rows + p.n2, c0, lane);
    }
    if (c >= p.k) {
        return;
    }
    for (var r = 0u; r < ROWS; r++) {
        let m = m0 + r;
        if (m >= p.m) { break; }
        for (var k = 0u; k < 4u; k++) {
            if (c + k < p.k) { put(m, c + k, acc[r][k]); }
        }
    }
}
