//! Dense multi-head attention against its f64 reference on every backend:
//! odd sizes (queries and keys not multiples of a tile, head dims 1 to 2052,
//! 1 to 16 heads), segments that must not see each other, key masks with a
//! fully masked segment and garbage (NaN) in masked keys, column slices of
//! wider rows (a fused [q|k|v] tensor, a pooler-like cross-attention over a
//! fused [k|v]), more keys than a tile, scales from 0 to large, other tile
//! sizes (forced in process), and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::mha::{self, MhaArgs, RefArgs};
use d2vla::kernels::{run, DType, Error, Kernels, Tensor};

// Tolerances. A score z = scale·q·k is an f32 dot product of ≤ 2052 terms:
// its error is about √dh·ε·scale·Σ|q_d k_d| ≲ 2e-6 for these inputs (scores
// of order 1), which is also the relative error it gives a probability. The
// output then sums ≤ 2500 terms p·v with |v| ≤ 1 (≲ √nk·ε more), one exp per
// score (a few ulp) and a division. We allow 2e-5 absolute + 1e-4 relative:
// dropping a single key of 2500 under near-uniform attention moves an
// output by ~2e-4, so even that fails.
const ATOL: f64 = 2e-5;
const RTOL: f64 = 1e-4;
/// Filled into `out` before a call: what the kernel must leave alone stays this.
const SENTINEL: f32 = -7.25;

/// Host data of one call: q, k, v are column slices of `q_data`, `k_data`,
/// `v_data`, or all of `q_data` when `fused` (one buffer bound three times).
struct Case {
    name: String,
    segments: usize,
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    scale: f32,
    q_data: Vec<f32>,
    k_data: Vec<f32>,
    v_data: Vec<f32>,
    fused: bool,
    q_offset: usize,
    q_stride: usize,
    k_offset: usize,
    k_stride: usize,
    v_offset: usize,
    v_stride: usize,
    mask: Option<Vec<u32>>,
    out_offset: usize,
    out_stride: usize,
}

impl Case {
    /// Separate dense q, k, v, out `[rows, heads·dh]`, entries in ±`amp`,
    /// scale 1/√dh, and a random mask (a key masked with probability 1/4) if
    /// `masked`.
    #[allow(clippy::too_many_arguments)]
    fn dense(
        seed: u64,
        segments: usize,
        nq: usize,
        nk: usize,
        heads: usize,
        dh: usize,
        masked: bool,
    ) -> Case {
        let mut rng = Rng::new(seed);
        let w = heads * dh;
        let mask = masked.then(|| {
            (0..segments * nk)
                .map(|_| (rng.below(4) != 0) as u32)
                .collect()
        });
        Case {
            name: format!("dense s{segments} nq{nq} nk{nk} h{heads} dh{dh} mask {masked}"),
            segments,
            nq,
            nk,
            heads,
            dh,
            scale: 1.0 / (dh as f32).sqrt(),
            q_data: rng.vec(segments * nq * w, 2.0),
            k_data: rng.vec(segments * nk * w, 2.0),
            v_data: rng.vec(segments * nk * w, 1.0),
            fused: false,
            q_offset: 0,
            q_stride: w,
            k_offset: 0,
            k_stride: w,
            v_offset: 0,
            v_stride: w,
            mask,
            out_offset: 0,
            out_stride: w,
        }
    }

    fn out_len(&self) -> usize {
        self.out_offset + (self.segments * self.nq - 1) * self.out_stride + self.heads * self.dh + 3
    }

    fn reference(&self) -> Vec<f64> {
        let (k, v) = if self.fused {
            (&self.q_data, &self.q_data)
        } else {
            (&self.k_data, &self.v_data)
        };
        mha::reference(&RefArgs {
            q: &self.q_data,
            q_offset: self.q_offset,
            q_stride: self.q_stride,
            k,
            k_offset: self.k_offset,
            k_stride: self.k_stride,
            v,
            v_offset: self.v_offset,
            v_stride: self.v_stride,
            key_valid: self.mask.as_deref(),
            segments: self.segments,
            nq: self.nq,
            nk: self.nk,
            heads: self.heads,
            head_dim: self.dh,
            scale: self.scale,
        })
    }

    /// Runs the kernel; returns the output rows (dense, as the reference
    /// lays them out) after checking every other element of `out` is untouched.
    fn gpu(&self, k: &Kernels) -> Vec<f32> {
        let gpu = k.gpu();
        let up = |d: &[f32]| Tensor::from_f32(gpu, &[d.len()], d).unwrap();
        let qt = up(&self.q_data);
        let (kt, vt) = if self.fused {
            (None, None)
        } else {
            (Some(up(&self.k_data)), Some(up(&self.v_data)))
        };
        let mt = self
            .mask
            .as_ref()
            .map(|m| Tensor::from_u32(gpu, &[m.len()], m).unwrap());
        let n_out = self.out_len();
        let out = Tensor::from_f32(gpu, &[n_out], &vec![SENTINEL; n_out]).unwrap();
        let d = mha::mha(
            k,
            &MhaArgs {
                q: &qt,
                q_offset: self.q_offset.into(),
                q_stride: self.q_stride,
                k: kt.as_ref().unwrap_or(&qt),
                k_offset: self.k_offset.into(),
                k_stride: self.k_stride,
                v: vt.as_ref().unwrap_or(&qt),
                v_offset: self.v_offset.into(),
                v_stride: self.v_stride,
                key_valid: mt.as_ref(),
                segments: self.segments,
                nq: self.nq,
                nk: self.nk,
                heads: self.heads,
                head_dim: self.dh,
                scale: self.scale,
                out: &out,
                out_offset: self.out_offset.into(),
                out_stride: self.out_stride,
            },
        )
        .unwrap_or_else(|e| panic!("{}: {e}", self.name));
        run(gpu, &[&d]).unwrap();
        assert_eq!(
            qt.to_vec(gpu).unwrap(),
            self.q_data,
            "{}: mha wrote q",
            self.name
        );
        let all = out.to_vec(gpu).unwrap();
        let w = self.heads * self.dh;
        let mut rows = Vec::with_capacity(self.segments * self.nq * w);
        let mut written = vec![false; n_out];
        for r in 0..self.segments * self.nq {
            let at = self.out_offset + r * self.out_stride;
            rows.extend_from_slice(&all[at..at + w]);
            written[at..at + w].iter_mut().for_each(|x| *x = true);
        }
        for (i, (&x, &wr)) in all.iter().zip(&written).enumerate() {
            assert!(
                wr || x == SENTINEL,
                "{}: out[{i}] is outside the output rows but holds {x}",
                self.name
            );
        }
        rows
    }

    fn check(&self, b: &common::Backend, atol: f64, rtol: f64) -> Vec<f32> {
        let got = self.gpu(&b.kernels);
        let want = self.reference();
        assert_close(
            &format!("{}: {}", b.name, self.name),
            &got,
            &want,
            atol,
            rtol,
        );
        got
    }
}

#[test]
fn mha_matches_reference_at_odd_sizes() {
    // (segments, nq, nk, heads, head dim, masked)
    let shapes = [
        (1, 1, 1, 1, 8, false),
        (2, 7, 13, 2, 8, true),
        (1, 9, 33, 16, 16, false),
        (3, 19, 23, 2, 72, true),
        (2, 37, 45, 2, 128, true),
        (1, 33, 70, 1, 1024, true), // the editor's R: few queries, many keys
        (1, 70, 11, 1, 1024, false), // its Dl: many queries, few keys
        (2, 5, 9, 3, 13, true),     // scalar version
        (1, 6, 17, 2, 1, false),
        (1, 4, 6, 1, 1023, true),  // scalar, 4 units per lane
        (1, 3, 5, 1, 2052, false), // vec4, 3 units per lane
        // The lane version's sizes (head dims ≤ 32): more than one block
        // of 64 queries, a partial last one, key counts off the tile of 8.
        (3, 130, 77, 2, 32, true),
        (1, 65, 9, 3, 4, false),
        (2, 64, 64, 2, 24, true),
        (1, 256, 256, 2, 16, false), // SigLIP at openpi's tiny config
        // The wide lane version's (head dims 36…256, walked a vec4 at a
        // time; 16 keys a tile): odd vec4 counts, key counts off the tile.
        (2, 130, 41, 2, 36, true),
        (1, 70, 16, 1, 256, false),
        (3, 64, 17, 3, 72, false),
    ];
    check_shapes(&shapes, 10);
}

/// Each `(segments, nq, nk, heads, head dim, masked)` against the
/// reference, seeds from `seed`.
fn check_shapes(shapes: &[(usize, usize, usize, usize, usize, bool)], seed: u64) {
    for b in backends() {
        for (i, &(s, nq, nk, h, dh, m)) in shapes.iter().enumerate() {
            Case::dense(seed + i as u64, s, nq, nk, h, dh, m).check(b, ATOL, RTOL);
        }
    }
}

/// For [`other_tile_sizes`]: the tiled version's edges at every forced
/// tile (each shape × tile is a pipeline of its own): query and key counts
/// off the tile, several d-slices a head (dh 72 at 8 or 24 lanes), the
/// scalar module (dh 13), the vec4 one with 3 units a lane (dh 2052), masks.
fn odd_sizes_at_tile_edges() {
    check_shapes(
        &[
            (2, 7, 13, 2, 8, true),
            (3, 19, 23, 2, 72, true),
            (2, 5, 9, 3, 13, true),
            (1, 3, 5, 1, 2052, false),
            (3, 130, 77, 2, 32, true),
        ],
        40,
    );
}

#[test]
fn segments_never_see_each_other() {
    for b in backends() {
        for dh in [16, 7, 40] {
            let mut c = Case::dense(40 + dh as u64, 3, 11, 29, 2, dh, true);
            // Segment 1 has no valid key: its rows are exactly zero.
            let mask = c.mask.as_mut().unwrap();
            mask[c.nk..2 * c.nk].iter_mut().for_each(|m| *m = 0);
            let first = c.check(b, ATOL, RTOL);
            let per_seg = c.nq * c.heads * dh;
            assert!(
                first[per_seg..2 * per_seg].iter().all(|&x| x == 0.0),
                "{}: a fully masked segment must be zeros",
                b.name
            );
            // New keys and values for segment 2 change segment 2 only, bit for bit.
            let mut rng = Rng::new(99);
            let seg_kv = c.nk * c.heads * dh;
            let (k2, v2) = (rng.vec(seg_kv, 2.0), rng.vec(seg_kv, 1.0));
            c.k_data[2 * seg_kv..].copy_from_slice(&k2);
            c.v_data[2 * seg_kv..].copy_from_slice(&v2);
            let second = c.check(b, ATOL, RTOL);
            assert_eq!(
                first[..2 * per_seg],
                second[..2 * per_seg],
                "{}: segment 2's keys leaked into another segment",
                b.name
            );
            assert_ne!(
                first[2 * per_seg..],
                second[2 * per_seg..],
                "{}: segment 2 ignored its own keys",
                b.name
            );
        }
    }
}

#[test]
fn masked_keys_get_nothing() {
    for b in backends() {
        for dh in [16, 9, 72] {
            let mut c = Case::dense(60 + dh as u64, 4, 5, 150, 2, dh, true);
            let (nk, w) = (c.nk, c.heads * dh);
            let mask = c.mask.as_mut().unwrap();
            // Segment 0 keeps only key 137 (in the second tile): every output
            // row is that key's v exactly (probability exp(0)/1 = 1).
            mask[..nk]
                .iter_mut()
                .enumerate()
                .for_each(|(j, m)| *m = (j == 137) as u32);
            // Segment 1 keeps nothing; segment 2 everything.
            mask[nk..2 * nk].iter_mut().for_each(|m| *m = 0);
            mask[2 * nk..3 * nk].iter_mut().for_each(|m| *m = 1);
            // Masked keys hold NaN and huge values: none may reach an output.
            for key in 0..c.segments * nk {
                if c.mask.as_ref().unwrap()[key] == 0 {
                    let bad = if key % 2 == 0 { f32::NAN } else { 1.0e30 };
                    c.k_data[key * w..(key + 1) * w]
                        .iter_mut()
                        .for_each(|x| *x = bad);
                    c.v_data[key * w..(key + 1) * w]
                        .iter_mut()
                        .for_each(|x| *x = bad);
                }
            }
            let got = c.check(b, ATOL, RTOL);
            assert!(
                got.iter().all(|x| x.is_finite()),
                "{}: a masked key leaked",
                b.name
            );
            for i in 0..c.nq {
                assert_eq!(
                    got[i * w..(i + 1) * w],
                    c.v_data[137 * w..138 * w],
                    "{}: a single valid key gets probability 1",
                    b.name
                );
            }
            assert!(
                got[c.nq * w..2 * c.nq * w].iter().all(|&x| x == 0.0),
                "{}: all keys masked gives zeros",
                b.name
            );
            // Without a mask, every key counts (the NaNs reach the output).
            c.mask = None;
            c.k_data
                .iter_mut()
                .chain(c.v_data.iter_mut())
                .for_each(|x| {
                    if !x.is_finite() || x.abs() > 10.0 {
                        *x = 0.5
                    }
                });
            c.check(b, ATOL, RTOL);
        }
    }
}

/// A `[rows, 3·width + pad]` tensor holding q, k and v side by side after
/// `lead` leading columns.
fn fused_case(
    seed: u64,
    segments: usize,
    n: usize,
    heads: usize,
    dh: usize,
    lead: usize,
    pad: usize,
) -> Case {
    let mut c = Case::dense(seed, segments, n, n, heads, dh, true);
    let w = heads * dh;
    let stride = lead + 3 * w + pad;
    let mut rng = Rng::new(seed + 1000);
    let mut data = rng.vec(segments * n * stride, 5.0); // the columns between are garbage
    for r in 0..segments * n {
        data[r * stride + lead..][..w].copy_from_slice(&c.q_data[r * w..][..w]);
        data[r * stride + lead + w..][..w].copy_from_slice(&c.k_data[r * w..][..w]);
        data[r * stride + lead + 2 * w..][..w].copy_from_slice(&c.v_data[r * w..][..w]);
    }
    c.name = format!("fused s{segments} n{n} h{heads} dh{dh} lead {lead} pad {pad}");
    c.q_data = data;
    c.k_data.clear();
    c.v_data.clear();
    c.fused = true;
    (c.q_offset, c.k_offset, c.v_offset) = (lead, lead + w, lead + 2 * w);
    (c.q_stride, c.k_stride, c.v_stride) = (stride, stride, stride);
    (c.out_offset, c.out_stride) = (lead + 4, w + pad + 8);
    c
}

#[test]
fn column_slices_of_wider_rows() {
    for b in backends() {
        // vec4: every offset and stride a multiple of 4.
        fused_case(80, 2, 21, 3, 8, 4, 4).check(b, ATOL, RTOL);
        fused_case(81, 3, 17, 2, 72, 8, 12).check(b, ATOL, RTOL);
        // scalar: odd offsets and strides (head dims that would take vec4).
        fused_case(82, 2, 13, 2, 16, 1, 3).check(b, ATOL, RTOL);
        fused_case(83, 1, 9, 1, 1024, 3, 0).check(b, ATOL, RTOL);
        // The pooler: 32 queries of their own over 769 context rows, keys and
        // values from one fused [k|v] projection, 8 heads of 128.
        let mut c = Case::dense(84, 1, 32, 769, 8, 128, true);
        let w = 8 * 128;
        c.name = "pooler cross-attention".into();
        let mut kv = vec![0.0; 769 * 2 * w];
        for r in 0..769 {
            kv[r * 2 * w..][..w].copy_from_slice(&c.k_data[r * w..][..w]);
            kv[r * 2 * w + w..][..w].copy_from_slice(&c.v_data[r * w..][..w]);
        }
        c.k_data = kv.clone();
        c.v_data = kv;
        (c.k_offset, c.k_stride, c.v_offset, c.v_stride) = (0, 2 * w, w, 2 * w);
        c.check(b, ATOL, RTOL);
    }
}

#[test]
fn more_keys_than_a_tile_and_any_scale() {
    for b in backends() {
        for (dh, masked) in [(72, true), (32, false), (6, true)] {
            let mut c = Case::dense(100 + dh as u64, 2, 20, 2500, 2, dh, masked);
            for scale in [0.0, 1.0 / (dh as f32).sqrt(), 3.0] {
                c.scale = scale;
                c.name = format!("nk 2500 dh {dh} mask {masked} scale {scale}");
                // Scale 3 makes scores of order ±30: without the max
                // subtraction exp overflows. Its errors scale with it.
                let tol = if scale > 1.0 { 10.0 } else { 1.0 };
                let got = c.check(b, ATOL * tol, RTOL * tol);
                if scale == 0.0 {
                    // Every valid key gets the same weight: the mean of their v.
                    let w = c.heads * dh;
                    let valid: Vec<usize> = (0..c.nk)
                        .filter(|&j| c.mask.as_ref().is_none_or(|m| m[j] != 0))
                        .collect();
                    let mean = valid.iter().map(|&j| c.v_data[j * w] as f64).sum::<f64>()
                        / valid.len() as f64;
                    assert!(
                        (got[0] as f64 - mean).abs() < 1e-5,
                        "{}: scale 0 must average the values",
                        b.name
                    );
                }
            }
        }
    }
}

#[test]
fn mha_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let (s, nq, nk, h, dh) = (2, 3, 5, 2, 8);
    let q = Tensor::zeros(gpu, &[s * nq, h * dh], DType::F32).unwrap();
    let kv = Tensor::zeros(gpu, &[s * nk, h * dh], DType::F32).unwrap();
    let out = Tensor::zeros(gpu, &[s * nq, h * dh], DType::F32).unwrap();
    let mask = Tensor::from_u32(gpu, &[s * nk], &[1; 10]).unwrap();
    let good = || MhaArgs {
        q: &q,
        q_offset: 0.into(),
        q_stride: h * dh,
        k: &kv,
        k_offset: 0.into(),
        k_stride: h * dh,
        v: &kv,
        v_offset: 0.into(),
        v_stride: h * dh,
        key_valid: Some(&mask),
        segments: s,
        nq,
        nk,
        heads: h,
        head_dim: dh,
        scale: 0.3,
        out: &out,
        out_offset: 0.into(),
        out_stride: h * dh,
    };
    assert!(mha::mha(k, &good()).is_ok());
    let shape = |a: MhaArgs| matches!(mha::mha(k, &a), Err(Error::Shape { .. }));
    let invalid = |a: MhaArgs| matches!(mha::mha(k, &a), Err(Error::Invalid { .. }));
    let dtype = |a: MhaArgs| matches!(mha::mha(k, &a), Err(Error::DType { .. }));
    // Zero sizes.
    assert!(shape(MhaArgs {
        segments: 0,
        ..good()
    }));
    assert!(shape(MhaArgs { nq: 0, ..good() }));
    assert!(shape(MhaArgs { nk: 0, ..good() }));
    assert!(shape(MhaArgs { heads: 0, ..good() }));
    assert!(shape(MhaArgs {
        head_dim: 0,
        ..good()
    }));
    // Slices past the end, strides that overlap heads of the next row.
    assert!(shape(MhaArgs {
        q_offset: 1.into(),
        ..good()
    }));
    assert!(shape(MhaArgs {
        k_offset: 4.into(),
        ..good()
    }));
    assert!(shape(MhaArgs {
        v_stride: h * dh + 1,
        ..good()
    }));
    assert!(shape(MhaArgs {
        out_offset: 8.into(),
        ..good()
    }));
    assert!(shape(MhaArgs {
        q_stride: h * dh - 1,
        ..good()
    }));
    assert!(shape(MhaArgs {
        out_stride: dh,
        ..good()
    }));
    assert!(shape(MhaArgs { heads: 3, ..good() }));
    assert!(shape(MhaArgs {
        nk: 6,
        key_valid: None,
        ..good()
    }));
    assert!(shape(MhaArgs { nq: 4, ..good() }));
    assert!(shape(MhaArgs {
        q_offset: usize::MAX.into(),
        ..good()
    }));
    assert!(shape(MhaArgs {
        q_stride: usize::MAX,
        ..good()
    }));
    // Both heads fit when they are half as wide.
    assert!(mha::mha(
        k,
        &MhaArgs {
            heads: 4,
            head_dim: 4,
            ..good()
        }
    )
    .is_ok());
    // The mask: length and dtype.
    let mask_short = Tensor::from_u32(gpu, &[9], &[1; 9]).unwrap();
    let mask_f32 = Tensor::zeros(gpu, &[s * nk], DType::F32).unwrap();
    assert!(shape(MhaArgs {
        key_valid: Some(&mask_short),
        ..good()
    }));
    assert!(dtype(MhaArgs {
        key_valid: Some(&mask_f32),
        ..good()
    }));
    // Dtypes of q, k, v, out; padded rows.
    let ids = Tensor::from_u32(gpu, &[s * nq, h * dh], &[0; 96]).unwrap();
    let bf = Tensor::upload(
        gpu,
        &[s * nk, h * dh],
        DType::BF16,
        d2vla::kernels::RowPadding::Dense,
        &[0.0; 160],
    )
    .unwrap();
    assert!(dtype(MhaArgs { q: &ids, ..good() }));
    assert!(dtype(MhaArgs { k: &bf, ..good() }));
    assert!(dtype(MhaArgs { v: &bf, ..good() }));
    assert!(dtype(MhaArgs {
        out: &ids,
        ..good()
    }));
    let padded = Tensor::weight(gpu, [s * nk, 6], DType::F32, &[0.0; 60]).unwrap();
    assert!(invalid(MhaArgs {
        k: &padded,
        heads: 1,
        head_dim: 6,
        k_stride: 6,
        ..good()
    }));
    // out must not share a buffer with an input.
    assert!(invalid(MhaArgs { out: &q, ..good() }));
    assert!(invalid(MhaArgs { out: &kv, ..good() }));
    // Scale.
    assert!(invalid(MhaArgs {
        scale: f32::NAN,
        ..good()
    }));
    assert!(invalid(MhaArgs {
        scale: f32::INFINITY,
        ..good()
    }));
}

/// The tile sizes adapt to the shape; run every other test of this file
/// (the odd sizes on the tiled version's edges) again with other query
/// blocks, key tiles and lane counts (forced
/// through `Kernels::with_choice`): 32 queries ×
/// 16 keys with at most 8 lanes (so every head wider than 16 units is split into
/// d-slices), 16 × 32, and 32 × 32 with at most 24 lanes; all of them with
/// the tiled version (`D2VLA_KERNELS=mha=tiled,…`), which lavapipe would otherwise
/// leave for the lane version at head dims ≤ 32.
fn other_tile_sizes(rows: &str, keys: &str, lanes: &str) {
    common::with_choice(
        &format!("mha=tiled,mha_rows={rows},mha_keys={keys},mha_lanes={lanes}"),
        |_| true,
        &[
            ("odd_sizes_at_tile_edges", odd_sizes_at_tile_edges),
            (
                "segments_never_see_each_other",
                segments_never_see_each_other,
            ),
            ("masked_keys_get_nothing", masked_keys_get_nothing),
            ("column_slices_of_wider_rows", column_slices_of_wider_rows),
            (
                "more_keys_than_a_tile_and_any_scale",
                more_keys_than_a_tile_and_any_scale,
            ),
            ("mha_rejects_bad_arguments", mha_rejects_bad_arguments),
        ],
    );
}

// One `#[test]` per tile, so that they spread over both backends.
#[test]
fn other_tile_sizes_32_rows_16_keys() {
    other_tile_sizes("32", "16", "8");
}

#[test]
fn other_tile_sizes_16_rows_32_keys() {
    other_tile_sizes("16", "32", "256");
}

#[test]
fn other_tile_sizes_32_rows_32_keys() {
    other_tile_sizes("32", "32", "24");
}
