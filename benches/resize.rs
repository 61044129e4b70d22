//! The camera-frame resize at the pi05 side: 480×640 and 720×1280 uint8
//! frames → 224×224, on each backend (the frame's upload, the resize and
//! the wait, as one call does it) and the CPU reference in the same run.
//! Bytes counted: the frame read and the f32 [3, 224, 224] written.

mod common;

use std::hint::black_box;

use common::{bench, Cost};
use d2vla::kernels::resize::{reference, Resize};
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
    for (h, w) in SIZES {
        let data = frame(h, w);
        bench(
            &mut c,
            &format!("resize/cpu-reference/{h}x{w}->{SIDE}"),
            cost(h, w),
            || {
                black_box(reference(black_box(&data), h, w, SIDE).unwrap());
            },
        );
    }
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        for (h, w) in SIZES {
            let data = frame(h, w);
            let out = Tensor::zeros(gpu, &[3, SIDE, SIDE], DType::F32).unwrap();
            let r = Resize::new(&k, h, w, SIDE, &out, 0).unwrap();
            let d: Vec<_> = r.dispatches().iter().collect();
            r.write(gpu, &data).unwrap();
            run(gpu, &d).unwrap();
            bench(
                &mut c,
                &format!("resize/{name}/{h}x{w}->{SIDE}"),
                cost(h, w),
                || {
                    r.write(gpu, &data).unwrap();
                    run(gpu, &d).unwrap();
                },
            );
        }
    }
    c.final_summary();
}
