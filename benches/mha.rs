//! Dense multi-head attention at the `pi05` sizes: SigLIP's per-image
//! self-attention (3 images × 256 patches, 16 heads of 72, from a fused
//! [q|k|v] projection), the adapter's context self-attention (769 tokens,
//! 8 heads of 128, fused [q|k|v], key mask), its pooler (32 queries over the
//! 769 context rows), and the editor's single-head attentions with head dim
//! 1024: R (32 queries over P = 968 masked keys) and Dl (968 queries over the
//! 32 rows of R). FLOPs as [`mha::flops`] (every key counted; the masks here
//! keep every key); bytes: q, k, v read once and out written once.

mod common;

use common::{bench, Cost};
use d2vla::kernels::mha::{self, MhaArgs};
use d2vla::kernels::{run, DType, Kernels, Tensor};

struct Shape {
    name: &'static str,
    segments: usize,
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    /// q, k, v side by side in one tensor (self-attention).
    fused: bool,
    masked: bool,
}

fn main() {
    let shapes = [
        Shape {
            name: "siglip",
            segments: 3,
            nq: 256,
            nk: 256,
            heads: 16,
            dh: 72,
            fused: true,
            masked: false,
        },
        // The `mid` preset's SigLIP: 4 heads of 64.
        Shape {
            name: "siglip-mid",
            segments: 3,
            nq: 256,
            nk: 256,
            heads: 4,
            dh: 64,
            fused: true,
            masked: false,
        },
        // openpi's tiny config: 2 heads of 16 (the lane version's size).
        Shape {
            name: "siglip-openpi-tiny",
            segments: 3,
            nq: 256,
            nk: 256,
            heads: 2,
            dh: 16,
            fused: true,
            masked: false,
        },
        Shape {
            name: "context",
            segments: 1,
            nq: 769,
            nk: 769,
            heads: 8,
            dh: 128,
            fused: true,
            masked: true,
        },
        Shape {
            name: "pooler",
            segments: 1,
            nq: 32,
            nk: 769,
            heads: 8,
            dh: 128,
            fused: false,
            masked: true,
        },
        Shape {
            name: "editor_r",
            segments: 1,
            nq: 32,
            nk: 968,
            heads: 1,
            dh: 1024,
            fused: false,
            masked: true,
        },
        Shape {
            name: "editor_dl",
            segments: 1,
            nq: 968,
            nk: 32,
            heads: 1,
            dh: 1024,
            fused: false,
            masked: false,
        },
    ];
    let mut c = common::criterion();
    for (backend, k0) in common::backends() {
        let gpu = k0.gpu().clone();
        let gpu = &gpu;
        // Both versions (the lane one without subgroups only up to dh 32,
        // wider heads run the tiled one there too).
        let fresh = || Kernels::new(gpu).unwrap();
        let versions = vec![
            ("tiled", fresh().with_mha_lane(false)),
            ("lane", fresh().with_mha_lane(true)),
        ];
        for (version, k) in versions {
            let name = format!("{backend}/{version}");
            for s in &shapes {
                if version == "lane" && s.dh > 256 {
                    continue;
                }
                let w = s.heads * s.dh;
                let (qrows, krows) = (s.segments * s.nq, s.segments * s.nk);
                let fill = |n: usize, seed: usize| -> Vec<f32> {
                    (0..n)
                        .map(|i| (((i * 7 + seed) % 13) as f32 - 6.0) / 6.0)
                        .collect()
                };
                let (q, kt, vt, strides) = if s.fused {
                    let qkv =
                        Tensor::from_f32(gpu, &[qrows, 3 * w], &fill(qrows * 3 * w, 1)).unwrap();
                    (qkv, None, None, 3 * w)
                } else {
                    (
                        Tensor::from_f32(gpu, &[qrows, w], &fill(qrows * w, 1)).unwrap(),
                        Some(Tensor::from_f32(gpu, &[krows, w], &fill(krows * w, 2)).unwrap()),
                        Some(Tensor::from_f32(gpu, &[krows, w], &fill(krows * w, 3)).unwrap()),
                        w,
                    )
                };
                let (k_off, v_off) = if s.fused { (w, 2 * w) } else { (0, 0) };
                let mask = s
                    .masked
                    .then(|| Tensor::from_u32(gpu, &[krows], &vec![1; krows]).unwrap());
                let out = Tensor::zeros(gpu, &[qrows, w], DType::F32).unwrap();
                let d = mha::mha(
                    &k,
                    &MhaArgs {
                        q: &q,
                        q_offset: 0.into(),
                        q_stride: strides,
                        k: kt.as_ref().unwrap_or(&q),
                        k_offset: k_off.into(),
                        k_stride: strides,
                        v: vt.as_ref().unwrap_or(&q),
                        v_offset: v_off.into(),
                        v_stride: strides,
                        key_valid: mask.as_ref(),
                        segments: s.segments,
                        nq: s.nq,
                        nk: s.nk,
                        heads: s.heads,
                        head_dim: s.dh,
                        scale: 1.0 / (s.dh as f32).sqrt(),
                        out: &out,
                        out_offset: 0.into(),
                        out_stride: w,
                    },
                )
                .unwrap();
                run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
                let cost = Cost {
                    flops: mha::flops(s.segments, s.nq, s.nk, s.heads, s.dh),
                    bytes: 4.0 * (2 * qrows * w + 2 * krows * w) as f64,
                };
                let id = format!(
                    "mha/{name}/{}/{}x{}x{}x{}h{}",
                    s.name, s.segments, s.nq, s.nk, s.heads, s.dh
                );
                bench(&mut c, &id, cost, || run(gpu, &[&d]).unwrap());
            }
        }
    }
    c.final_summary();
}
