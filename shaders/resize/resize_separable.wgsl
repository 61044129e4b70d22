// The separable version of resize.wgsl (same result, bit for bit): the two
// sums of openpi's resize_with_pad as two dispatches with an f32
// intermediate `mid`, so each inner sum is computed once per input line
// instead of once per output pixel that reads it.
//
// The CPU reference (kernels/src/resize.rs, `ResizePlan::apply`) nests the
// sums in jax's contraction order; for every output (y, x, ch):
//   rows_first:  acc = Σ_tc a[tc] · (Σ_tr b[tr] · frame[r0 + tr, c0 + tc, ch])
//   else:        acc = Σ_tr b[tr] · (Σ_tc a[tc] · frame[r0 + tr, c0 + tc, ch])
// each sum from 0.0, in tap order, one multiply then one add per tap. The
// inner sum depends only on (output row, input column) (rows_first) or
// (input row, output column): pass 1 stores it in `mid` as the same f32, and
// pass 2 adds the outer sum over it in the same order, so every total is the
// reference's. Taps past an output's nonzero weights have weight 0 and read a
// clamped (valid) line: they add +0, which changes no total (all sums are ≥ 0
// from +0), so every lane runs the same `taps` iterations with no branch.
//
//   rows_inner  (rows_first, pass 1): mid[ry, c] = Σ_tr b · frame[r0(ry) + tr, c]
//               for every input column c, 4 pixels (12 bytes) per invocation
//               from three u32 loads per tap (four where the row starts inside
//               a word); one workgroup row per resized row ry.
//   rows_outer  (rows_first, pass 2): out[y, x] = Σ_tc a · mid[ry, c0 + tc].
//   cols_inner  (pass 1, columns first): mid[r, rx] = Σ_tc a · frame[r, c0 + tc, ..]
//               for every input row r (three bytes from two u32 loads).
//   cols_outer  (pass 2): out[y, x] = Σ_tr b · mid[r0 + tr, rx].
// `mid` holds r, g, b f32s per pixel: on lavapipe every load and store of
// a lane costs per component, so no fourth component is stored or loaded.
// Pass 2 also writes the padding (lut[0] = −1); both passes index their
// invocations by (workgroup x · WG + lane, workgroup y): no division.
//
// Bindings: 0 params   1 frame bytes (pass 1; 4 per u32 word, little-endian,
//           at least 16 bytes of slack past the frame for the last loads)
//           or tables (pass 2)   2 tables (pass 1) or mid (pass 2)
//           3 mid (pass 1) or out (pass 2). Tables as in resize.wgsl.
//
// Versions: one (no f16, no subgroups).

struct SeparableParams {
    side: u32,
    rh: u32,          // resized height (0: all padding, no pass 1)
    rw: u32,          // resized width
    pad_top: u32,
    pad_left: u32,
    taps_r: u32,
    taps_c: u32,
    out_offset: u32,  // elements
    row_bytes: u32,   // width · 3
    quads: u32,       // ceil(width / 4): rows_inner's groups of 4 pixels per row
    last_row: u32,    // height − 1
    last_col: u32,    // width − 1
    col_start_at: u32,
    row_w_at: u32,
    col_w_at: u32,
    lut_at: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: SeparableParams;

// ---------------------------------------------------------------- pass 1

@group(0) @binding(1) var<storage, read> frame: array<u32>;
@group(0) @binding(2) var<storage, read> tables1: array<u32>;
@group(0) @binding(3) var<storage, read_write> mid3: array<f32>;

fn weight1(at: u32) -> f32 {
    return bitcast<f32>(tables1[at]);
}

fn put3(at: u32, v: vec3<f32>) {
    mid3[at] = v.x;
    mid3[at + 1u] = v.y;
    mid3[at + 2u] = v.z;
}

// The four bytes of the frame from byte `b` on, as one word.
fn word_at(b: u32) -> u32 {
    let w = b >> 2u;
    let o = (b & 3u) * 8u;
    let lo = frame[w];
    // WGSL shifts by the amount mod 32: o = 0 takes `lo` whole instead.
    return select((lo >> o) | (frame[w + 1u] << (32u - o)), lo, o == 0u);
}

fn bytes4(v: u32) -> vec4<f32> {
    return vec4<f32>(vec4<u32>(v & 0xffu, (v >> 8u) & 0xffu, (v >> 16u) & 0xffu, v >> 24u));
}

// The 4 pixels from byte `b` on (12 bytes, from three u32 loads where `b`
// is word-aligned, four where not), as f32 r, g, b, 0.
struct Quad {
    p0: vec4<f32>,
    p1: vec4<f32>,
    p2: vec4<f32>,
    p3: vec4<f32>,
}

fn quad_at(b: u32) -> Quad {
    let w = b >> 2u;
    let o = (b & 3u) * 8u;
    var v0 = frame[w];
    var v1 = frame[w + 1u];
    var v2 = frame[w + 2u];
    if (o != 0u) {
        // WGSL shifts by the amount mod 32: o = 0 is kept out of here.
        let v3 = frame[w + 3u];
        v0 = (v0 >> o) | (v1 << (32u - o));
        v1 = (v1 >> o) | (v2 << (32u - o));
        v2 = (v2 >> o) | (v3 << (32u - o));
    }
    let a = bytes4(v0);
    let c = bytes4(v1);
    let d = bytes4(v2);
    return Quad(
        vec4<f32>(a.xyz, 0.0),
        vec4<f32>(a.w, c.xy, 0.0),
        vec4<f32>(c.zw, d.x, 0.0),
        vec4<f32>(d.yzw, 0.0),
    );
}

@compute @workgroup_size(WG)
fn rows_inner(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let q = wg.x * WG + lid;
    let ry = wg.y;
    if (q >= p.quads) { return; }
    let r0 = tables1[ry];
    let wr = p.row_w_at + ry * p.taps_r;
    var s0 = vec4<f32>(0.0);
    var s1 = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    var s3 = vec4<f32>(0.0);
    for (var tr = 0u; tr < p.taps_r; tr++) {
        let b = weight1(wr + tr);
        let r = min(r0 + tr, p.last_row);
        let px = quad_at(r * p.row_bytes + 12u * q);
        s0 += b * px.p0;
        s1 += b * px.p1;
        s2 += b * px.p2;
        s3 += b * px.p3;
    }
    let o = (ry * p.quads + q) * 12u;
    put3(o, s0.xyz);
    put3(o + 3u, s1.xyz);
    put3(o + 6u, s2.xyz);
    put3(o + 9u, s3.xyz);
}

@compute @workgroup_size(WG)
fn cols_inner(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let rx = wg.x * WG + lid;
    let r = wg.y;
    if (rx >= p.rw) { return; }
    let c0 = tables1[p.col_start_at + rx];
    let wc = p.col_w_at + rx * p.taps_c;
    let rb = r * p.row_bytes;
    var s = vec3<f32>(0.0);
    for (var tc = 0u; tc < p.taps_c; tc++) {
        let a = weight1(wc + tc);
        let c = min(c0 + tc, p.last_col);
        s += a * bytes4(word_at(rb + c * 3u)).xyz;
    }
    put3((r * p.rw + rx) * 3u, s);
}

// ---------------------------------------------------------------- pass 2

@group(0) @binding(1) var<storage, read> tables2: array<u32>;
@group(0) @binding(2) var<storage, read> mid: array<f32>;

fn get3(at: u32) -> vec3<f32> {
    return vec3<f32>(mid[at], mid[at + 1u], mid[at + 2u]);
}
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn weight2(at: u32) -> f32 {
    return bitcast<f32>(tables2[at]);
}

fn store(y: u32, x: u32, v: vec3<u32>) {
    let plane = p.side * p.side;
    let o = p.out_offset + y * p.side + x;
    out[o] = bitcast<f32>(tables2[p.lut_at + v.x]);
    out[o + plane] = bitcast<f32>(tables2[p.lut_at + v.y]);
    out[o + 2u * plane] = bitcast<f32>(tables2[p.lut_at + v.z]);
}

fn level(acc: vec3<f32>) -> vec3<u32> {
    return vec3<u32>(clamp(round(acc), vec3<f32>(0.0), vec3<f32>(255.0)));
}

@compute @workgroup_size(WG)
fn rows_outer(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let x = wg.x * WG + lid;
    let y = wg.y;
    if (x >= p.side) { return; }
    // Unsigned wrap-around makes lines left of / above the region large.
    let ry = y - p.pad_top;
    let rx = x - p.pad_left;
    if (ry >= p.rh || rx >= p.rw) {
        store(y, x, vec3<u32>(0u));
        return;
    }
    let c0 = tables2[p.col_start_at + rx];
    let wc = p.col_w_at + rx * p.taps_c;
    let base = ry * p.quads * 12u;
    var acc = vec3<f32>(0.0);
    for (var tc = 0u; tc < p.taps_c; tc++) {
        let a = weight2(wc + tc);
        acc += a * get3(base + min(c0 + tc, p.last_col) * 3u);
    }
    store(y, x, level(acc));
}

@compute @workgroup_size(WG)
fn cols_outer(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    let x = wg.x * WG + lid;
    let y = wg.y;
    if (x >= p.side) { return; }
    let ry = y - p.pad_top;
    let rx = x - p.pad_left;
    if (ry >= p.rh || rx >= p.rw) {
        store(y, x, vec3<u32>(0u));
        return;
    }
    let r0 = tables2[ry];
    let wr = p.row_w_at + ry * p.taps_r;
    var acc = vec3<f32>(0.0);
    for (var tr = 0u; tr < p.taps_r; tr++) {
        let b = weight2(wr + tr);
        acc += b * get3((min(r0 + tr, p.last_row) * p.rw + rx) * 3u);
    }
    store(y, x, level(acc));
}
