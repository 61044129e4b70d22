//! The camera-frame resize at the pi05 side: 480×640 and 720×1280 uint8
//! frames → 224×224, on each backend by both kernels (the frame's upload,
//! the resize and the wait, as one call does it) and the CPU reference in
//! the same run. Bytes counted: the frame read and the f32 [3, 224, 224]
//! written. The summary at the end gives each figure as ms, GB/s, input
//! Mpixel/s and the speed-up over the CPU reference of the same run.

mod common;

use std::hint::black_box;

use common::{bench, Cost};
use d2vla::kernels::resize::{reference, Resize, ResizeVariant};
use d2vla::kernels::{run, DType, Tensor};

const SIDE: usize = 224;
const SIZES: [(usize, usize); 2] = [(480, 640), (720, 1280)];

fn frame(h: usize, w: usize) -> Vec<u8> {
    (0..h * w * 3)
        .map(|i| ((i * 7919) % 251) as u8 ^ (i / (w * 3)) as u8)
        .collect()
}

fn cost(h: usize, w: usize) -> Cost {
    Cost {
        flops: 0.0,
        bytes: (h * w * 3 + 3 * SIDE * SIDE * 4) as f64,
    }
}

fn main() {
    let mut c = common::criterion();
    // (id, h, w, seconds)
    let mut rows: Vec<(String, usize, usize, f64)> = Vec::new();
    let mut cpu = std::collections::HashMap::new();
    for (h, w) in SIZES {
        let data = frame(h, w);
        let id = format!("resize/cpu-reference/{h}x{w}->{SIDE}");
        let secs = bench(&mut c, &id, cost(h, w), || {
            black_box(reference(black_box(&data), h, w, SIDE).unwrap());
        });
        if let Some(s) = secs {
            cpu.insert((h, w), s);
            rows.push((id, h, w, s));
        }
    }
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        for (h, w) in SIZES {
            let data = frame(h, w);
            for variant in [ResizeVariant::Fused, ResizeVariant::Separable] {
                let out = Tensor::zeros(gpu, &[3, SIDE, SIDE], DType::F32).unwrap();
                let r = Resize::with_variant(&k, variant, h, w, SIDE, &out, 0).unwrap();
                assert_eq!(r.variant(), variant, "{h}×{w} fell back");
                let d: Vec<_> = r.dispatches().iter().collect();
                r.write(gpu, &data).unwrap();
                run(gpu, &d).unwrap();
                let id = format!("resize/{name}/{}/{h}x{w}->{SIDE}", variant.name());
                let secs = bench(&mut c, &id, cost(h, w), || {
                    r.write(gpu, &data).unwrap();
                    run(gpu, &d).unwrap();
                });
                if let Some(s) = secs {
                    rows.push((id, h, w, s));
                }
            }
        }
    }
    println!("\nresize summary (median per call; GB/s of frame read + f32 output written):");
    for (id, h, w, s) in &rows {
        let vs_cpu = cpu.get(&(*h, *w)).map_or(String::new(), |c| {
            format!(", {:.2}× the CPU reference", c / s)
        });
        println!(
            "{id:<44} {:>9.3} ms {:>7.3} GB/s {:>8.1} Mpixel/s{vs_cpu}",
            s * 1e3,
            cost(*h, *w).bytes / s / 1e9,
            (h * w) as f64 / s / 1e6,
        );
    }
    c.final_summary();
}
