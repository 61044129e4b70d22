//! Masked softmax at the `pi05` prefill shape: 8 heads × 968 queries over
//! 3872 keys (three history blocks and the current one), scale 1/16, with a
//! column mask, in place. Bytes counted: the row read twice, written once.

mod common;

use common::{bench, Cost};
use d2vla::kernels::softmax::softmax;
use d2vla::kernels::{run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let (rows, cols) = (8 * 968, 3872);
        let data: Vec<f32> = (0..rows * cols)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 3.0)
            .collect();
        let mask: Vec<u32> = (0..cols).map(|j| (j % 10 != 0) as u32).collect();
        let x = Tensor::from_f32(gpu, &[rows, cols], &data).unwrap();
        let m = Tensor::from_u32(gpu, &[cols], &mask).unwrap();
        let cost = Cost {
            flops: 4.0 * (rows * cols) as f64,
            bytes: 12.0 * (rows * cols) as f64,
        };
        let d = softmax(&k, &x, 1.0 / 16.0, Some(&m), None, &x).unwrap();
        run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
        bench(
            &mut c,
            &format!("softmax/{name}/masked_in_place/{rows}x{cols}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let y = Tensor::zeros(gpu, &[rows, 3870], DType::F32).unwrap();
        let x2 = Tensor::from_f32(gpu, &[rows, 3870], &data[..rows * 3870]).unwrap();
        let d = softmax(&k, &x2, 1.0 / 16.0, None, None, &y).unwrap();
        run(gpu, &[&d]).unwrap();
        let cost = Cost {
            flops: 4.0 * (rows * 3870) as f64,
            bytes: 12.0 * (rows * 3870) as f64,
        };
        bench(
            &mut c,
            &format!("softmax/{name}/scalar/{rows}x3870"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
    }
    c.final_summary();
}
