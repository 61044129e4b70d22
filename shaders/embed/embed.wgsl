// Embedding gather with scale, over one part of the table:
//
//   out[out_row0 + t, e] = scale · table[ids[t], e]      t < n, e < W
//
// Bindings:
//   0 params
//   1 ids [n] u32
//   2 table: the rows [row0, row0 + part_rows) of the [V, W] table, each row
//     `row_words` 32-bit words: W f32, or W bf16 two per word (element 2j in
//     the low half) when TABLE_BF16
//   3 out [rows, W] f32 (written)
//
// A table larger than one storage binding is split by rows into parts; the
// host dispatches once per part and each dispatch writes only the tokens
// whose id falls in its rows. An id ≥ V (the host rejects those when it
// uploads ids) gets a zero row from the first part's dispatch, and no
// dispatch ever reads outside its part.
//
// One workgroup per token (ids past 65535 fold onto the grid's second
// dimension); its lanes stride over the row's words (one f32, or two bf16
// values each). A part that does not own the token leaves at once, the
// whole workgroup together, so the parts that do not own a token cost
// little (lavapipe: one invocation per output word instead made each of the
// nine parts of the pi05 table cost 2 ms, mostly idle lanes).
//
// Versions: one.

struct Params {
    n: u32,
    width: u32,
    row_words: u32,   // words per table row (the stride)
    words: u32,       // words that hold one row's W values
    row0: u32,
    part_rows: u32,
    vocab: u32,
    out_row0: u32,
    scale: f32,
    first_part: u32,  // 1 on the dispatch that zeroes rows of invalid ids
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;
override TABLE_BF16: bool = false;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> table: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn embed(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let t = wg.y * nwg.x + wg.x;
    if (t >= p.n) { return; }
    let id = ids[t];
    let valid = id < p.vocab;
    if (valid) {
        if (id < p.row0 || id - p.row0 >= p.part_rows) { return; }
    } else if (p.first_part == 0u) {
        return;
    }
    let src = (id - p.row0) * p.row_words;
    let o = (p.out_row0 + t) * p.width;
    for (var w = lid; w < p.words; w += WG) {
        var word = 0u;
        if (valid) { word = table[src + w]; }
        if (TABLE_BF16) {
            let e = 2u * w;
            out[o + e] = p.scale * bitcast<f32>(word << 16u);
            if (e + 1u < p.width) {
                out[o + e + 1u] = p.scale * bitcast<f32>(word & 0xffff0000u);
            }
        } else {
            out[o + w] = p.scale * bitcast<f32>(word);
        }
    }
}
