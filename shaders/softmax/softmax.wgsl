// Masked row softmax over x [R, C] f32, one workgroup per row:
//
//   v[j] = scale · x[r, j]
//   valid(r, j) = mask[j] != 0 (HAS_MASK) and j < len[r] (HAS_LEN)
//   y[r, j] = valid ? exp(v[j] − max_valid v) / Σ_valid exp(v − max) : 0
//
// Masked entries are exactly 0, and a row with no valid entry is all zeros
// (never NaN). Inputs are assumed finite: exclude entries with the mask, not
// with −inf (WGSL lets implementations assume no infinities).
//
// Bindings:
//   0 params
//   1 x [R, C] f32 (read; unused, a placeholder, when IN_PLACE)
//   2 y [R, C] f32 (written; also the input when IN_PLACE)
//   3 mask [C] u32 (read when HAS_MASK)   4 len [R] u32 (read when HAS_LEN)
//
// Pass 1: each lane keeps a running (max m, sum s of exp(v − m)) over its
// columns (lane i takes units i, i + WG, …), rescaling s when m grows; the
// lanes' pairs then merge in a tree in workgroup memory. Pass 2 writes
// exp(v − M)/S. Two reads of the row, one exp per value per pass.
// Rows past 65535 fold onto a second grid dimension.
//
// Versions (the host picks one per call), a file prepended to this one that
// defines the unit V (with its u32 and bool twins VU, VB) every column
// index below counts, and its helpers hsum, hmax and cols_below:
//   softmax_f32.wgsl   V = f32, any C;
//   softmax_vec4.wgsl  V = vec4<f32>, C a multiple of 4.

struct Params {
    rows: u32,
    cols: u32,    // columns per row, in V units
    scale: f32,
    _pad: u32,
}

override WG: u32 = 256u;
override HAS_MASK: bool = false;
override HAS_LEN: bool = false;
override IN_PLACE: bool = false;
// MAX_WG (the most lanes WG may be) is generated from the host's constant.
// Below every finite input: the max of a lane that has seen nothing.
const NEG: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<V>;
@group(0) @binding(2) var<storage, read_write> y: array<V>;
@group(0) @binding(3) var<storage, read> mask: array<VU>;
@group(0) @binding(4) var<storage, read> lens: array<u32>;

var<workgroup> red_m: array<f32, MAX_WG>;
var<workgroup> red_s: array<f32, MAX_WG>;

fn load(i: u32) -> V {
    if (IN_PLACE) { return y[i]; }
    return x[i];
}

fn valid(len: u32, j: u32) -> VB {
    var ok = VB(true);
    if (HAS_MASK) { ok = ok & (mask[j] != VU(0u)); }
    if (HAS_LEN) { ok = ok & cols_below(j, len); }
    return ok;
}

@compute @workgroup_size(WG)
fn softmax(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = wg.y * nwg.x + wg.x;
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var len = 0u;
    if (HAS_LEN) { len = lens[row]; }

    var m = NEG;
    var s = 0.0;
    for (var j = lid; j < p.cols; j += WG) {
        let ok = valid(len, j);
        if (any(ok)) {
            let v = select(V(NEG), p.scale * load(base + j), ok);
            let nm = max(m, hmax(v));
            s = s * exp(m - nm) + hsum(select(V(0.0), exp(v - nm), ok));
            m = nm;
        }
    }

    red_m[lid] = m;
    red_s[lid] = s;
    workgroupBarrier();
    for (var st = WG / 2u; st > 0u; st >>= 1u) {
        if (lid < st) {
            let m1 = red_m[lid];
            let m2 = red_m[lid + st];
            let nm = max(m1, m2);
            // An empty lane (s = 0) adds nothing whatever its m.
            red_s[lid] = red_s[lid] * exp(m1 - nm) + red_s[lid + st] * exp(m2 - nm);
            red_m[lid] = nm;
        }
        workgroupBarrier();
    }
    let mx = red_m[0];
    let total = red_s[0];
    let inv = select(0.0, 1.0 / total, total > 0.0);

    for (var j = lid; j < p.cols; j += WG) {
        let ok = valid(len, j);
        let v = p.scale * load(base + j);
        y[base + j] = select(V(0.0), exp(v - mx) * inv, ok);
    }
}
