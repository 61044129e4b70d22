//! The patch embedding at the `pi05` shape: 3 cameras of 224×224, 14-pixel
//! patches (768 patches of 588 values), width 1152 — patch extraction alone,
//! then extraction + GEMM with f32 and bf16 weights. Bytes counted: images
//! read and patches written (im2col); images, weight and output (the whole
//! embedding, as if the patches never left the chip).

mod common;

use common::{bench, Cost};
use d2vla::kernels::gemm;
use d2vla::kernels::patch::{im2col, patch_embed, PatchGeometry};
use d2vla::kernels::{run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    let g = PatchGeometry {
        images: 3,
        channels: 3,
        height: 224,
        width: 224,
        patch: 14,
    };
    let width = 1152;
    let pixels = g.images * g.channels * g.height * g.width;
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let data: Vec<f32> = (0..pixels)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0)
            .collect();
        let images =
            Tensor::from_f32(gpu, &[g.images, g.channels, g.height, g.width], &data).unwrap();
        let patches = Tensor::zeros(gpu, &[g.rows(), g.patch_len()], DType::F32).unwrap();
        let out = Tensor::zeros(gpu, &[g.rows(), width], DType::F32).unwrap();
        let d = im2col(&k, &images, g.patch, &patches).unwrap();
        run(gpu, &[&d]).unwrap();
        let cost = Cost {
            flops: 0.0,
            bytes: 8.0 * pixels as f64,
        };
        bench(
            &mut c,
            &format!("patch/{name}/im2col/3x3x224x224"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let w: Vec<f32> = (0..width * g.patch_len())
            .map(|i| ((i * 5 % 11) as f32 - 5.0) / 110.0)
            .collect();
        let bias = Tensor::from_f32(gpu, &[width], &vec![0.1; width]).unwrap();
        for dtype in [DType::F32, DType::BF16] {
            let wt = Tensor::weight(gpu, [width, g.patch_len()], dtype, &w).unwrap();
            let d = patch_embed(&k, &images, g.patch, &wt, Some(&bias), &patches, &out).unwrap();
            let refs: Vec<_> = d.iter().collect();
            run(gpu, &refs).unwrap();
            let wbytes = if dtype == DType::BF16 { 2.0 } else { 4.0 };
            let cost = Cost {
                flops: gemm::flops(g.rows(), width, g.patch_len()),
                bytes: 4.0 * (pixels + g.rows() * width) as f64
                    + wbytes * (width * g.patch_len()) as f64,
            };
            let id = format!(
                "patch/{name}/embed/{dtype}/{}x{}x{width}",
                g.rows(),
                g.patch_len()
            );
            bench(&mut c, &id, cost, || run(gpu, &refs).unwrap());
        }
    }
    c.final_summary();
}
