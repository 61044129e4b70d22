// openpi's resize_with_pad of one uint8 HWC RGB frame [h, w, 3] to side×side,
// then the model's scaling: f32 CHW [3, side, side] in [-1, 1], written into
// `out` from element `out_offset` on (camera c of the images buffer).
//
//   u8[y, x, ch] = clip(round_half_even(Σ_o wo · Σ_i wi · frame[.., .., ch]), 0, 255)
//   out[out_offset + (ch·side + y)·side + x] = lut[u8]            (lut[v] = v/255·2−1)
//
// inside the resized rh×rw region (centred: pad_top, pad_left); lut[0] (= −1)
// in the zero padding. The weights are jax.image.resize's (linear: a triangle
// kernel widened by the scale when shrinking, normalised per output), computed
// on the host; each output row / column reads `taps` consecutive input rows /
// columns from its `start` (weights past the frame's edge are 0). The two sums
// nest in jax's contraction order: with `rows_first` the inner sum runs over
// input rows (jax contracts H first, then W), else over input columns.
//
// Bindings: 0 params   1 frame bytes, 4 per u32 word, little-endian, from byte
//           `in_base` of the frame (the binding starts there)   2 tables (u32
//           words: row starts at 0, column starts at `col_start_at`, row
//           weights [rh, taps_r] at `row_w_at`, column weights [rw, taps_c] at
//           `col_w_at` as f32 bits, the 256-entry lut at `lut_at`)   3 out f32
//
// One invocation per output pixel of output rows y0..y1 (a band: a frame too
// large for one binding is read by several dispatches, each binding only the
// rows its band reads). Counts above 65535 workgroups fold onto the grid's
// second dimension.
//
// Versions: one (no f16, no subgroups).

struct Params {
    side: u32,
    height: u32,
    width: u32,
    rh: u32,          // resized height (0: the frame is all padding)
    rw: u32,          // resized width
    pad_top: u32,
    pad_left: u32,
    rows_first: u32,  // 1: the inner sum runs over input rows
    taps_r: u32,
    taps_c: u32,
    out_offset: u32,  // elements
    in_base: u32,     // bytes: where binding 1 starts in the frame
    y0: u32,          // the band's output rows
    y1: u32,
    col_start_at: u32,
    row_w_at: u32,
    col_w_at: u32,
    lut_at: u32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> frame: array<u32>;
@group(0) @binding(2) var<storage, read> tables: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// The three channel bytes of input pixel (row, col), as f32.
fn pixel(row: u32, col: u32) -> vec3<f32> {
    let b = (row * p.width + col) * 3u - p.in_base;
    var v: vec3<f32>;
    for (var ch = 0u; ch < 3u; ch++) {
        let i = b + ch;
        v[ch] = f32((frame[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
    }
    return v;
}

fn weight(at: u32) -> f32 {
    return bitcast<f32>(tables[at]);
}

fn store(y: u32, x: u32, v: vec3<u32>) {
    let plane = p.side * p.side;
    let o = p.out_offset + y * p.side + x;
    out[o] = bitcast<f32>(tables[p.lut_at + v.x]);
    out[o + plane] = bitcast<f32>(tables[p.lut_at + v.y]);
    out[o + 2u * plane] = bitcast<f32>(tables[p.lut_at + v.z]);
}

@compute @workgroup_size(WG)
fn resize(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wg.y * nwg.x + wg.x) * WG + lid;
    if (i >= (p.y1 - p.y0) * p.side) { return; }
    let y = p.y0 + i / p.side;
    let x = i % p.side;
    // Unsigned wrap-around makes rows and columns left of / above the region
    // large, so one comparison per axis finds the padding.
    let ry = y - p.pad_top;
    let rx = x - p.pad_left;
    if (ry >= p.rh || rx >= p.rw) {
        store(y, x, vec3<u32>(0u));
        return;
    }
    let r0 = tables[ry];
    let c0 = tables[p.col_start_at + rx];
    let wr = p.row_w_at + ry * p.taps_r;
    let wc = p.col_w_at + rx * p.taps_c;
    var acc = vec3<f32>(0.0);
    if (p.rows_first == 1u) {
        for (var tc = 0u; tc < p.taps_c; tc++) {
            let a = weight(wc + tc);
            if (a == 0.0) { continue; }
            var s = vec3<f32>(0.0);
            for (var tr = 0u; tr < p.taps_r; tr++) {
                let b = weight(wr + tr);
                if (b == 0.0) { continue; }
                s += b * pixel(r0 + tr, c0 + tc);
            }
            acc += a * s;
        }
    } else {
        for (var tr = 0u; tr < p.taps_r; tr++) {
            let b = weight(wr + tr);
            if (b == 0.0) { continue; }
            var s = vec3<f32>(0.0);
            for (var tc = 0u; tc < p.taps_c; tc++) {
                let a = weight(wc + tc);
                if (a == 0.0) { continue; }
                s += a * pixel(r0 + tr, c0 + tc);
            }
            acc += b * s;
        }
    }
    store(y, x, vec3<u32>(clamp(round(acc), vec3<f32>(0.0), vec3<f32>(255.0))));
}
