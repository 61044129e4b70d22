//! Patch extraction and the patch embedding (im2col + GEMM) against a
//! direct convolution in f64 on every backend: SigLIP's 14-pixel patches on
//! 56×56 images, 7-pixel patches on 28×28, one and three cameras, f32 and
//! bf16 weights, a non-square image whose size is not a multiple of the
//! patch (Conv2d floors), and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::patch::{conv_reference, im2col, im2col_reference, patch_embed, PatchGeometry};
use d2vla::kernels::tensor::round_bf16;
use d2vla::kernels::{run, DType, Error, Tensor};

/// (cameras, channels, height, width, patch)
const GEOMETRIES: [(usize, usize, usize, usize, usize); 5] = [
    (1, 3, 56, 56, 14),
    (3, 3, 56, 56, 14),
    (1, 3, 28, 28, 7),
    (3, 3, 28, 28, 7),
    (2, 3, 30, 23, 7),
];

fn geometry(
    &(images, channels, height, width, patch): &(usize, usize, usize, usize, usize),
) -> PatchGeometry {
    PatchGeometry {
        images,
        channels,
        height,
        width,
        patch,
    }
}

#[test]
fn im2col_matches_reference_exactly() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, geo) in GEOMETRIES.iter().enumerate() {
            let g = geometry(geo);
            let mut rng = Rng::new(1 + i as u64);
            let images = rng.vec(g.images * g.channels * g.height * g.width, 1.0);
            let it =
                Tensor::from_f32(gpu, &[g.images, g.channels, g.height, g.width], &images).unwrap();
            // NaN everywhere first: every entry must be written.
            let n = g.rows() * g.patch_len();
            let pt = Tensor::from_f32(gpu, &[g.rows(), g.patch_len()], &vec![f32::NAN; n]).unwrap();
            assert_eq!(PatchGeometry::of(&it, g.patch).unwrap(), g);
            run(gpu, &[&im2col(k, &it, g.patch, &pt).unwrap()]).unwrap();
            let got = pt.to_vec(gpu).unwrap();
            let want = im2col_reference(&images, g);
            assert_eq!(got.len(), want.len());
            if let Some(j) = (0..n).find(|&j| got[j].to_bits() != want[j].to_bits()) {
                panic!(
                    "{} im2col {g:?}: entry {j} is {} but should be {}",
                    b.name, got[j], want[j]
                );
            }
        }
    }
}

#[test]
fn patch_embedding_matches_direct_convolution() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, geo) in GEOMETRIES.iter().enumerate() {
            let g = geometry(geo);
            for (dtype, with_bias, width) in [
                (DType::F32, true, 37),
                (DType::BF16, true, 64),
                (DType::F32, false, 16),
            ] {
                let mut rng = Rng::new(10 * i as u64 + width as u64);
                let kk = g.patch_len();
                let images = rng.vec(g.images * g.channels * g.height * g.width, 1.0);
                let mut weight = rng.vec(width * kk, 1.0 / (kk as f32).sqrt());
                if dtype == DType::BF16 {
                    weight.iter_mut().for_each(|v| *v = round_bf16(*v));
                }
                let bias = rng.vec(width, 0.5);
                let it = Tensor::from_f32(gpu, &[g.images, g.channels, g.height, g.width], &images)
                    .unwrap();
                // The conv weight [width, ch, p, p] flattened is the GEMM weight [width, ch·p²].
                let wt = Tensor::weight(gpu, [width, kk], dtype, &weight).unwrap();
                let bt = Tensor::from_f32(gpu, &[width], &bias).unwrap();
                let pt = Tensor::zeros(gpu, &[g.rows(), kk], DType::F32).unwrap();
                let out =
                    Tensor::from_f32(gpu, &[g.rows(), width], &vec![f32::NAN; g.rows() * width])
                        .unwrap();
                let d =
                    patch_embed(k, &it, g.patch, &wt, with_bias.then_some(&bt), &pt, &out).unwrap();
                run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                let want =
                    conv_reference(&images, g, &weight, with_bias.then_some(&bias[..]), width);
                // The GEMM accumulates K = ch·p² products of size ~1/sqrt(K)
                // in f32: the error grows like sqrt(K)·2⁻²⁴; 1e-5·sqrt(K) is
                // the GEMM tests' bound (~150 ulp of the typical |out| ~ 1).
                let atol = 1e-5 * (kk as f64).sqrt() + 1e-6;
                assert_close(
                    &format!(
                        "{} patch_embed {g:?} width {width} {dtype} bias {with_bias}",
                        b.name
                    ),
                    &out.to_vec(gpu).unwrap(),
                    &want,
                    atol,
                    1e-5,
                );
            }
        }
    }
}

#[test]
fn patch_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let images = Tensor::zeros(gpu, &[1, 3, 28, 28], DType::F32).unwrap();
    let flat = Tensor::zeros(gpu, &[3, 28, 28], DType::F32).unwrap();
    let patches = Tensor::zeros(gpu, &[16, 147], DType::F32).unwrap();
    let patches_bad = Tensor::zeros(gpu, &[15, 147], DType::F32).unwrap();
    let weight = Tensor::weight(gpu, [8, 147], DType::F32, &[0.0; 8 * 147]).unwrap();
    let weight_bad = Tensor::weight(gpu, [8, 146], DType::F32, &[0.0; 8 * 146]).unwrap();
    let out = Tensor::zeros(gpu, &[16, 8], DType::F32).unwrap();
    assert!(matches!(
        im2col(k, &flat, 7, &patches),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        im2col(k, &images, 7, &patches_bad),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        im2col(k, &images, 0, &patches),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        im2col(k, &images, 29, &patches),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        patch_embed(k, &images, 7, &weight_bad, None, &patches, &out),
        Err(Error::Shape { .. })
    ));
    assert!(patch_embed(k, &images, 7, &weight, None, &patches, &out).is_ok());
}
