//! The camera-frame resize (kernels::resize) on every backend: against
//! openpi's own `resize_with_pad` (fixtures made by
//! tests/fixtures/resize/make_fixtures.py from frames this file regenerates),
//! the GPU against the CPU reference on many sizes (odd, 1×N, N×1, tall,
//! wide, growing, sides 56 and 224, bytes not a multiple of 4), the output
//! offset, frames cut into bands of rows (a lowered binding limit, and a real
//! 8192×8192 frame), and the refusals.

use crate::common;

use std::collections::HashMap;

use common::{backends, Backend, Rng};
use d2vla::kernels::resize::{
    reference, reference_u8, to_chw, Resize, ResizePlan, ResizeVariant, MAX_SIDE,
};
use d2vla::kernels::{run, DType, Error, Gpu, Kernels, Tensor};

// ------------------------------------------------------------ input frames

fn splitmix64(z: u64) -> u64 {
    let z = z.wrapping_add(0x9E3779B97F4A7C15);
    let z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    let z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

/// make_fixtures.py's `frame(h, w)`, byte for byte: noise in the top third,
/// smooth gradients in the middle third, sharp edges in the bottom third.
fn frame(h: usize, w: usize) -> Vec<u8> {
    let seed = ((h * 8192 + w) as u64) << 32;
    let mut out = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let i = ((y * w + x) * 3 + c) as u64;
                let v = if 3 * y < h {
                    (splitmix64(i ^ seed) >> 56) as usize
                } else if 3 * y < 2 * h {
                    ((x * 255 * (c + 1)) / (3 * (w.max(2) - 1))
                        + (y * 255 * (3 - c)) / (3 * (h.max(2) - 1)))
                        .min(255)
                } else {
                    (if ((x / 5) + (y / 7)) % 2 == 0 { 255 } else { 0 }) ^ (c * 85)
                };
                out.push(v as u8);
            }
        }
    }
    out
}

/// make_fixtures.py's checksum of a frame.
fn checksum(f: &[u8]) -> u64 {
    f.iter()
        .enumerate()
        .map(|(i, &v)| v as u64 * (i as u64 % 251 + 1))
        .sum()
}

fn fixtures() -> HashMap<String, (Vec<usize>, Vec<u8>)> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/resize/openpi.safetensors"
    );
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(name, t)| (name, (t.shape().to_vec(), t.data().to_vec())))
        .collect()
}

/// (h, w, side) of every openpi case.
fn cases(fx: &HashMap<String, (Vec<usize>, Vec<u8>)>) -> Vec<(usize, usize, usize)> {
    let mut out: Vec<_> = fx
        .keys()
        .filter_map(|k| {
            let mut it = k
                .strip_prefix('h')?
                .split(['_', 'w', 's'])
                .filter(|s| !s.is_empty());
            Some((
                it.next()?.parse().ok()?,
                it.next()?.parse().ok()?,
                it.next()?.parse().ok()?,
            ))
        })
        .collect();
    out.sort();
    out
}

// ------------------------------------------------------------ comparisons

/// The uint8 level of a value the kernel wrote (v/255·2−1), or None when it
/// is not exactly one of the 256 values the model's scaling gives.
fn level(v: f32) -> Option<u8> {
    let l = ((v + 1.0) / 2.0 * 255.0).round();
    (0.0..=255.0)
        .contains(&l)
        .then_some(l as u8)
        .filter(|&l| (l as f32 / 255.0 * 2.0 - 1.0).to_bits() == v.to_bits())
}

/// CHW f32 as written by the kernel → HWC levels.
fn levels_hwc(what: &str, chw: &[f32], side: usize) -> Vec<u8> {
    let plane = side * side;
    let mut out = vec![0u8; 3 * plane];
    for ch in 0..3 {
        for p in 0..plane {
            let v = chw[ch * plane + p];
            out[p * 3 + ch] =
                level(v).unwrap_or_else(|| panic!("{what}: value {v} at [{ch}, {p}] is no level"));
        }
    }
    out
}

/// (max |diff|, % equal).
fn agreement(got: &[u8], want: &[u8]) -> (u8, f64) {
    assert_eq!(got.len(), want.len());
    let max = got
        .iter()
        .zip(want)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap_or(0);
    let equal = got.iter().zip(want).filter(|(a, b)| a == b).count();
    (max, 100.0 * equal as f64 / got.len() as f64)
}

/// Runs the adapter's kernel on one frame into a fresh output (NaN first:
/// every value must be written) and returns the HWC levels.
fn gpu_levels(k: &Kernels, data: &[u8], h: usize, w: usize, side: usize) -> Vec<u8> {
    variant_levels(k, k.variants().resize, data, h, w, side)
}

/// [`gpu_levels`] by the given kernel (which must be the one recorded).
fn variant_levels(
    k: &Kernels,
    variant: ResizeVariant,
    data: &[u8],
    h: usize,
    w: usize,
    side: usize,
) -> Vec<u8> {
    let gpu = k.gpu();
    let n = 3 * side * side;
    let out = Tensor::from_f32(gpu, &[3, side, side], &vec![f32::NAN; n]).unwrap();
    let r = Resize::with_variant(k, variant, h, w, side, &out, 0).unwrap();
    if variant == ResizeVariant::Separable && data.len() as u64 + 16 <= gpu.max_binding_size() {
        assert_eq!(r.variant(), variant, "{h}×{w}→{side}");
    }
    r.write(gpu, data).unwrap();
    run(gpu, &r.dispatches().iter().collect::<Vec<_>>()).unwrap();
    levels_hwc(&format!("{h}×{w}→{side}"), &out.to_vec(gpu).unwrap(), side)
}

// ------------------------------------------------------------ tests

#[test]
fn frames_are_the_fixture_scripts() {
    let fx = fixtures();
    let mut n = 0;
    for (name, (_, data)) in &fx {
        let Some(hw) = name.strip_prefix("sum_h") else {
            continue;
        };
        let (h, w) = hw.split_once("_w").unwrap();
        let (h, w) = (h.parse().unwrap(), w.parse().unwrap());
        let want = u64::from_le_bytes(data[..8].try_into().unwrap());
        assert_eq!(
            checksum(&frame(h, w)),
            want,
            "frame({h}, {w}) differs from make_fixtures.py's"
        );
        n += 1;
    }
    assert!(n >= 10, "only {n} frame checksums in the fixtures");
}

/// openpi parity: every pixel within 1 level, ≥ 99 % equal, for the CPU
/// reference and the GPU on every backend.
#[test]
fn matches_openpi_resize_with_pad() {
    let fx = fixtures();
    let cases = cases(&fx);
    assert!(cases.len() >= 14, "{} openpi cases", cases.len());
    let mut worst: Vec<String> = Vec::new();
    let check = |who: &str,
                 h: usize,
                 w: usize,
                 side: usize,
                 got: &[u8],
                 want: &[u8],
                 worst: &mut Vec<String>| {
        let (max, equal) = agreement(got, want);
        println!(
            "openpi parity {who:>28} {h:>4}×{w:<4} → {side:>3}: max diff {max}, {equal:.3} % equal"
        );
        if max > 1 || equal < 99.0 {
            worst.push(format!(
                "{who} {h}×{w}→{side}: max diff {max}, {equal:.3} % equal"
            ));
        }
    };
    for &(h, w, side) in &cases {
        let (shape, want) = &fx[&format!("h{h}_w{w}_s{side}")];
        assert_eq!(shape, &[side, side, 3]);
        let data = frame(h, w);
        let cpu = reference_u8(&data, h, w, side).unwrap();
        check("CPU reference", h, w, side, &cpu, want, &mut worst);
        // The f32 reference is the levels, scaled.
        assert_eq!(reference(&data, h, w, side).unwrap(), to_chw(&cpu, side));
    }
    for b in backends() {
        for &(h, w, side) in &cases {
            let want = &fx[&format!("h{h}_w{w}_s{side}")].1;
            let got = gpu_levels(&b.kernels, &frame(h, w), h, w, side);
            check(
                &b.name.chars().take(28).collect::<String>(),
                h,
                w,
                side,
                &got,
                want,
                &mut worst,
            );
        }
    }
    assert!(
        worst.is_empty(),
        "outside the parity bound:\n{}",
        worst.join("\n")
    );
}

/// Sizes the openpi cases do not cover: odd, 1×N, N×1, tall, wide, growing,
/// tiny, byte counts not a multiple of 4.
const SIZES: &[(usize, usize, usize)] = &[
    (1, 1, 56),
    (1, 7, 56),
    (7, 1, 56),
    (1, 500, 224),
    (500, 1, 224),
    (3, 1000, 224),
    (1000, 3, 224),
    (5, 7, 224),
    (13, 11, 56),
    (56, 56, 56),
    (55, 57, 56),
    (100, 100, 224),
    (333, 77, 224),
    (77, 333, 56),
    (481, 641, 224),
    (1080, 1920, 224),
    (2000, 37, 56),
    (37, 2000, 224),
    (97, 89, 13),
];

/// GPU against the CPU reference, both kernels: the same weights and the
/// same sums in the same order (one multiply, one add per tap), so every
/// level is the reference's, exactly.
#[test]
fn gpu_matches_cpu_reference() {
    let mut rng = Rng::new(11);
    let mut sizes = SIZES.to_vec();
    for _ in 0..8 {
        let side = [56, 224][rng.below(2)];
        sizes.push((1 + rng.below(700), 1 + rng.below(700), side));
    }
    // Both contraction orders must be covered.
    let orders: Vec<bool> = sizes
        .iter()
        .map(|&(h, w, side)| ResizePlan::new(h, w, side).unwrap().rows_first)
        .collect();
    assert!(orders.contains(&true) && orders.contains(&false));
    for b in backends() {
        let mut bad = Vec::new();
        for &(h, w, side) in &sizes {
            let data = frame(h, w);
            let want = reference_u8(&data, h, w, side).unwrap();
            for variant in [ResizeVariant::Fused, ResizeVariant::Separable] {
                let got = variant_levels(&b.kernels, variant, &data, h, w, side);
                let (max, equal) = agreement(&got, &want);
                println!(
                    "{} {:>9} GPU vs CPU {h}×{w} → {side}: max diff {max}, {equal:.3} % equal",
                    b.name,
                    variant.name()
                );
                if got != want {
                    bad.push(format!(
                        "{} {h}×{w}→{side}: max diff {max}, {equal:.3} % equal",
                        variant.name()
                    ));
                }
            }
        }
        assert!(
            bad.is_empty(),
            "{}: GPU differs from the CPU reference:\n{}",
            b.name,
            bad.join("\n")
        );
    }
}

/// Camera 1 of 3 in an images buffer: its values at 3·side²…, the others untouched;
/// a second frame through the same Resize (an odd byte count: the last word is
/// a partial one) replaces the first.
#[test]
fn writes_at_the_offset_and_takes_new_frames() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        let (h, w, side) = (37, 51, 56); // 5661 bytes: not a multiple of 4
        assert_ne!(h * w * 3 % 4, 0);
        let n = 3 * side * side;
        for variant in [ResizeVariant::Fused, ResizeVariant::Separable] {
            let images =
                Tensor::from_f32(gpu, &[3, 3, side, side], &vec![f32::NAN; 3 * n]).unwrap();
            let r = Resize::with_variant(k, variant, h, w, side, &images, n).unwrap();
            assert_eq!(r.variant(), variant);
            let mut rng = Rng::new(3);
            for round in 0..2 {
                let data: Vec<u8> = (0..h * w * 3).map(|_| rng.next_u64() as u8).collect();
                r.write(gpu, &data).unwrap();
                run(gpu, &r.dispatches().iter().collect::<Vec<_>>()).unwrap();
                let all = images.to_vec(gpu).unwrap();
                assert!(
                    all[..n].iter().chain(&all[2 * n..]).all(|v| v.is_nan()),
                    "{}: other cameras written",
                    b.name
                );
                let got = levels_hwc("camera 1", &all[n..2 * n], side);
                let want = reference_u8(&data, h, w, side).unwrap();
                let (max, equal) = agreement(&got, &want);
                assert!(
                    got == want,
                    "{} {variant:?} round {round}: max diff {max}, {equal:.3} % equal",
                    b.name
                );
            }
        }
    }
}

fn banded(b: &Backend, limit: u64) -> Kernels {
    let gpu: Gpu = b.gpu().clone().with_max_binding_size(limit);
    Kernels::new(&gpu).unwrap()
}

/// Frames larger than one binding: bands of output rows, each binding the
/// input rows it reads, give what one binding gives. (The lowered limit
/// applies to the output too, so it stays above 3·side² floats.)
#[test]
fn large_frames_are_read_in_bands() {
    for b in backends() {
        for &(h, w, side, limit) in &[
            (600, 500, 56, 64 << 10),
            (2000, 37, 56, 64 << 10),
            (700, 900, 224, 640 << 10),
            (333, 1001, 224, 640 << 10),
        ] {
            let k = banded(b, limit);
            let data = frame(h, w);
            assert!(data.len() as u64 > limit);
            let n = 3 * side * side;
            let out = Tensor::from_f32(k.gpu(), &[3, side, side], &vec![f32::NAN; n]).unwrap();
            let r = Resize::new(&k, h, w, side, &out, 0).unwrap();
            assert!(
                r.dispatches().len() > 2,
                "{h}×{w}: {} bands",
                r.dispatches().len()
            );
            let got = gpu_levels(&k, &data, h, w, side);
            let whole = gpu_levels(&b.kernels, &data, h, w, side);
            println!(
                "{} {h}×{w}→{side}: {} bands of ≤ {} KiB",
                b.name,
                r.dispatches().len(),
                limit >> 10
            );
            assert_eq!(
                got, whole,
                "{} {h}×{w}→{side}: bands differ from one binding",
                b.name
            );
        }
        // One output row reading more than a binding holds is refused.
        let k = banded(b, 64 << 10);
        let out = Tensor::zeros(k.gpu(), &[3, 2, 2], DType::F32).unwrap();
        let e = Resize::new(&k, 1000, 1000, 2, &out, 0).unwrap_err();
        assert!(matches!(e, Error::TooLarge { .. }), "{e}");
        println!("{}: {e}", b.name);
    }
}

/// The largest frame accepted, 8192×8192 (192 MiB, above lavapipe's 128 MiB
/// binding limit), at the model's side.
#[test]
fn largest_frame_works() {
    let (h, w, side) = (MAX_SIDE, MAX_SIDE, 224);
    // A cheap frame (the fixture formula would take long at this size).
    let data: Vec<u8> = (0..h * w * 3)
        .map(|i| {
            (i as u32).wrapping_mul(2654435761).rotate_right(13) as u8 ^ (i / (w * 3 * 97)) as u8
        })
        .collect();
    let want = reference_u8(&data, h, w, side).unwrap();
    for b in backends() {
        let out = Tensor::zeros(b.gpu(), &[3, side, side], DType::F32).unwrap();
        let r = Resize::new(&b.kernels, h, w, side, &out, 0).unwrap();
        println!(
            "{}: 8192×8192 by the {} kernel in {} dispatch(es), binding limit {} MiB",
            b.name,
            r.variant().name(),
            r.dispatches().len(),
            b.gpu().max_binding_size() >> 20
        );
        r.write(b.gpu(), &data).unwrap();
        run(b.gpu(), &r.dispatches().iter().collect::<Vec<_>>()).unwrap();
        let got = levels_hwc("8192²", &out.to_vec(b.gpu()).unwrap(), side);
        let (max, equal) = agreement(&got, &want);
        println!(
            "{} GPU vs CPU 8192×8192 → 224: max diff {max}, {equal:.3} % equal",
            b.name
        );
        assert!(
            got == want,
            "{}: max diff {max}, {equal:.3} % equal",
            b.name
        );
    }
}

#[test]
fn bad_inputs_are_refused() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let out = Tensor::zeros(gpu, &[2, 3, 56, 56], DType::F32).unwrap();
    let n = 3 * 56 * 56;
    for (h, w, side) in [
        (0, 10, 56),
        (10, 0, 56),
        (10, 10, 0),
        (MAX_SIDE + 1, 10, 56),
        (10, MAX_SIDE + 1, 56),
        (10, 10, MAX_SIDE + 1),
    ] {
        let e = Resize::new(k, h, w, side, &out, 0).unwrap_err();
        assert!(matches!(e, Error::Invalid { .. }), "{h}×{w}→{side}: {e}");
        assert!(e.to_string().contains("outside 1..=8192"), "{e}");
        assert!(ResizePlan::new(h, w, side).is_err());
        assert!(reference_u8(&[], h, w, side).is_err());
    }
    // The output: past its end, wrong dtype.
    assert!(matches!(
        Resize::new(k, 10, 10, 56, &out, n + 1),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        Resize::new(k, 10, 10, 56, &out, usize::MAX),
        Err(Error::Shape { .. })
    ));
    assert!(Resize::new(k, 10, 10, 56, &out, n).is_ok());
    let ids = Tensor::zeros(gpu, &[n], DType::U32).unwrap();
    assert!(matches!(
        Resize::new(k, 10, 10, 56, &ids, 0),
        Err(Error::DType { .. })
    ));
    // The frame: wrong length (a grey or RGBA frame of the same size, one byte short).
    let r = Resize::new(k, 10, 10, 56, &out, 0).unwrap();
    for len in [0, 100, 400, 299, 301] {
        let e = r.write(gpu, &vec![0u8; len]).unwrap_err();
        assert!(
            e.to_string().contains("10×10 RGB uint8 frame is 300 bytes"),
            "{e}"
        );
        assert!(reference(&vec![0u8; len], 10, 10, 56).is_err());
    }
    assert!(r.write(gpu, &[0u8; 300]).is_ok());
}
