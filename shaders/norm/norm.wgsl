// Row normalizations over x [R, W] f32, one workgroup per row.
//
//   rms_norm      y = x · rsqrt(mean(x²) + eps) · (1 + w)           w [W]   (Gemma)
//   ada_rms_norm  y = x · rsqrt(mean(x²) + eps) · (1 + scale) + shift
//                 with the condition m [B, 3W] = [scale | shift | gate] per row:
//                 x row r reads m row c = r / rows_per_cond, scale at
//                 cond_offset + c·cond_stride + j and shift W values later
//                 (cond_stride 0 broadcasts one condition row)
//   layer_norm    y = (x − mean(x)) · rsqrt(var(x) + eps) · w + b     w, b [W]
//
// Bindings (each entry uses a prefix of them):
//   0 params   1 x [R, W] f32   2 y [R, W] f32 (written)
//   3 w [W] (rms_norm, layer_norm) or m (ada_rms_norm)   4 b [W] (layer_norm)
//
// The WG lanes of a workgroup stride over the row (lane i takes units
// i, i + WG, … of V), then combine their partial sums with a tree in workgroup
// memory. LayerNorm takes two passes over the row (mean, then the centred
// sum of squares), so a row far from zero loses nothing to cancellation.
// Rows past 65535 fold onto a second grid dimension.
//
// Versions (the host picks one per call), a file prepended to this one that
// defines the load unit V and its horizontal sum `hsum`:
//   norm_f32.wgsl   V = f32, any width;
//   norm_vec4.wgsl  V = vec4<f32>, W, cond_offset and cond_stride multiples of 4.
// Offsets, strides and the loop bounds below count V units, except `width`
// (elements, the divisor of the mean). WG (a power of two, at most MAX_WG) is
// set per adapter.

struct Params {
    rows: u32,
    width: u32,      // elements per row
    width_v: u32,    // V units per row
    eps: f32,
    rows_per_cond: u32,
    cond_stride: u32,
    cond_offset: u32,
    _pad0: u32,
}

override WG: u32 = 256u;
// MAX_WG (the most lanes WG may be) is generated from the host's constant.

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<V>;
@group(0) @binding(2) var<storage, read_write> y: array<V>;
@group(0) @binding(3) var<storage, read> w: array<V>;
@group(0) @binding(4) var<storage, read> b: array<V>;

var<workgroup> red: array<f32, MAX_WG>;

// Sum of `v` over the workgroup; every lane gets the total.
fn workgroup_sum(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    let total = red[0];
    // `red` is reused by the next reduction.
    workgroupBarrier();
    return total;
}

fn row_index(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.y * nwg.x + wg.x;
}

// 1 / rms of row `base`, as every lane of the workgroup sees it.
fn inv_rms(lid: u32, base: u32) -> f32 {
    var ss = 0.0;
    for (var j = lid; j < p.width_v; j += WG) {
        let v = x[base + j];
        ss += hsum(v * v);
    }
    let total = workgroup_sum(lid, ss);
    return inverseSqrt(total / f32(p.width) + p.eps);
}

@compute @workgroup_size(WG)
fn rms_norm(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_index(wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    let r = inv_rms(lid, base);
    for (var j = lid; j < p.width_v; j += WG) {
        y[base + j] = x[base + j] * r * (1.0 + w[j]);
    }
}

@compute @workgroup_size(WG)
fn ada_rms_norm(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_index(wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    let r = inv_rms(lid, base);
    let scale0 = p.cond_offset + (row / p.rows_per_cond) * p.cond_stride;
    let shift0 = scale0 + p.width_v;
    for (var j = lid; j < p.width_v; j += WG) {
        y[base + j] = x[base + j] * r * (1.0 + w[scale0 + j]) + w[shift0 + j];
    }
}

@compute @workgroup_size(WG)
fn layer_norm(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_index(wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    var s = 0.0;
    for (var j = lid; j < p.width_v; j += WG) {
        s += hsum(x[base + j]);
    }
    let mean = workgroup_sum(lid, s) / f32(p.width);
    var ss = 0.0;
    for (var j = lid; j < p.width_v; j += WG) {
        let d = x[base + j] - mean;
        ss += hsum(d * d);
    }
    let r = inverseSqrt(workgroup_sum(lid, ss) / f32(p.width) + p.eps);
    for (var j = lid; j < p.width_v; j += WG) {
        y[base + j] = (x[base + j] - mean) * r * w[j] + b[j];
    }
}

// ------------------------------------------------ one lane per row (`rows`)
// The `*_rows` entries: 8 rows per workgroup, lane i of workgroup g takes
// row 8g + i whole — no workgroup memory, no barrier, no idle lane at narrow
// widths. On CPU adapters a barrier splits the shader into coroutines and a
// reduction tree over 32 lanes costs more than the row (openpi's tiny config
// has widths 32 and 64).

const ROWS_WG: u32 = 8u;

fn row_of(lid: u32, wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return row_index(wg, nwg) * ROWS_WG + lid;
}

fn row_inv_rms(base: u32) -> f32 {
    var ss = 0.0;
    for (var j = 0u; j < p.width_v; j++) {
        let v = x[base + j];
        ss += hsum(v * v);
    }
    return inverseSqrt(ss / f32(p.width) + p.eps);
}

@compute @workgroup_size(ROWS_WG)
fn rms_norm_rows(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_of(lid, wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    let r = row_inv_rms(base);
    for (var j = 0u; j < p.width_v; j++) {
        y[base + j] = x[base + j] * r * (1.0 + w[j]);
    }
}

@compute @workgroup_size(ROWS_WG)
fn ada_rms_norm_rows(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_of(lid, wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    let r = row_inv_rms(base);
    let scale0 = p.cond_offset + (row / p.rows_per_cond) * p.cond_stride;
    let shift0 = scale0 + p.width_v;
    for (var j = 0u; j < p.width_v; j++) {
        y[base + j] = x[base + j] * r * (1.0 + w[scale0 + j]) + w[shift0 + j];
    }
}

@compute @workgroup_size(ROWS_WG)
fn layer_norm_rows(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = row_of(lid, wg, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.width_v;
    var s = 0.0;
    for (var j = 0u; j < p.width_v; j++) {
        s += hsum(x[base + j]);
    }
    let mean = s / f32(p.width);
    var ss = 0.0;
    for (var j = 0u; j < p.width_v; j++) {
        let d = x[base + j] - mean;
        ss += hsum(d * d);
    }
    let r = inverseSqrt(ss / f32(p.width) + p.eps);
    for (var j = 0u; j < p.width_v; j++) {
        y[base + j] = (x[base + j] - mean) * r * w[j] + b[j];
    }
}
