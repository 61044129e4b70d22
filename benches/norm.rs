//! The norms at the `pi05` shapes: Gemma's RMSNorm over the observation
//! block, SigLIP's LayerNorm over one camera batch, and the expert's
//! adaptive RMSNorm over its 26 tokens. Bytes counted: x read, y written,
//! the weight (or condition) read once.

mod common;

use common::{bench, Cost};
use d2vla::kernels::norm::{self, Condition};
use d2vla::kernels::{run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let data =
            |n: usize| -> Vec<f32> { (0..n).map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0).collect() };
        let cost = |rows: usize, width: usize, extra: usize| Cost {
            flops: 4.0 * (rows * width) as f64,
            bytes: 4.0 * (2 * rows * width + extra) as f64,
        };

        let (rows, width) = (968, 2048);
        let x = Tensor::from_f32(gpu, &[rows, width], &data(rows * width)).unwrap();
        let y = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
        let w = Tensor::from_f32(gpu, &[width], &data(width)).unwrap();
        let d = norm::rms_norm(&k, &x, &w, norm::DEFAULT_EPS, &y).unwrap();
        run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
        bench(
            &mut c,
            &format!("norm/{name}/rms_norm/{rows}x{width}"),
            cost(rows, width, width),
            || run(gpu, &[&d]).unwrap(),
        );

        let (rows, width) = (768, 1152);
        let x = Tensor::from_f32(gpu, &[rows, width], &data(rows * width)).unwrap();
        let y = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
        let w = Tensor::from_f32(gpu, &[width], &data(width)).unwrap();
        let b = Tensor::from_f32(gpu, &[width], &data(width)).unwrap();
        let d = norm::layer_norm(&k, &x, &w, &b, norm::DEFAULT_EPS, &y).unwrap();
        run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
        bench(
            &mut c,
            &format!("norm/{name}/layer_norm/{rows}x{width}"),
            cost(rows, width, 2 * width),
            || run(gpu, &[&d]).unwrap(),
        );

        let (rows, width) = (26, 1024);
        let x = Tensor::from_f32(gpu, &[rows, width], &data(rows * width)).unwrap();
        let y = Tensor::zeros(gpu, &[rows, width], DType::F32).unwrap();
        let m = Tensor::from_f32(gpu, &[1, 3 * width], &data(3 * width)).unwrap();
        let d =
            norm::ada_rms_norm(&k, &x, Condition::rows(&m, rows), norm::DEFAULT_EPS, &y).unwrap();
        run(gpu, &[&d]).unwrap(); // uploads are copied at the next submission: not in the timing
        bench(
            &mut c,
            &format!("norm/{name}/ada_rms_norm/{rows}x{width}"),
            cost(rows, width, 2 * width),
            || run(gpu, &[&d]).unwrap(),
        );
    }
    c.final_summary();
}
