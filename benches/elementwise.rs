//! Elementwise kernels at `pi05` shapes: the residual add over the
//! observation block's hidden state [968, 2048], the same in place, and a
//! copy of one observation block of one layer's K (968 × 256) to another
//! buffer at an offset. Bytes counted: every value read and written once.

mod common;

use common::{bench, Cost};
use d2vla::kernels::elementwise as ew;
use d2vla::kernels::{run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let n = 968 * 2048;
        let data: Vec<f32> = (0..n).map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0).collect();
        let a = Tensor::from_f32(gpu, &[968, 2048], &data).unwrap();
        let b = Tensor::from_f32(gpu, &[968, 2048], &data).unwrap();
        let out = Tensor::zeros(gpu, &[968, 2048], DType::F32).unwrap();
        let d = ew::add(&k, &a, &b, &out).unwrap();
        run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
        let cost = Cost {
            flops: n as f64,
            bytes: 12.0 * n as f64,
        };
        bench(
            &mut c,
            &format!("elementwise/{name}/add/968x2048"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let d = ew::add_inplace(&k, &a, &b).unwrap();
        bench(
            &mut c,
            &format!("elementwise/{name}/add_inplace/968x2048"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );

        let m = 968 * 256;
        let dst = Tensor::zeros(gpu, &[4 * m], DType::F32).unwrap();
        let cost = Cost {
            flops: 0.0,
            bytes: 8.0 * m as f64,
        };
        let d = ew::copy(&k, &a, 0, &dst, 2 * m, m).unwrap();
        run(gpu, &[&d]).unwrap();
        bench(
            &mut c,
            &format!("elementwise/{name}/copy_vec4/{m}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let d = ew::copy(&k, &a, 1, &dst, 2 * m + 3, m).unwrap();
        bench(
            &mut c,
            &format!("elementwise/{name}/copy_scalar/{m}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
    }
    c.final_summary();
}
