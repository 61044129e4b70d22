//! The time embedding at the `pi05` shape: the ten τ of one Euler solve,
//! dim 1024. Tiny: what it measures is the cost of one dispatch. Bytes
//! counted: τ and the table read, the embedding written.

mod common;

use common::{bench, Cost};
use d2vla::kernels::time::{frequency_table, sinusoid, MAX_PERIOD, MIN_PERIOD};
use d2vla::kernels::{run, DType, Tensor};

fn main() {
    let mut c = common::criterion();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let (b, dim) = (10, 1024);
        let tau: Vec<f32> = (0..b).map(|i| 1.0 - i as f32 / b as f32).collect();
        let tt = Tensor::from_f32(gpu, &[b], &tau).unwrap();
        let freqs = frequency_table(gpu, dim, MIN_PERIOD, MAX_PERIOD).unwrap();
        let out = Tensor::zeros(gpu, &[b, dim], DType::F32).unwrap();
        let d = sinusoid(&k, &tt, &freqs, &out).unwrap();
        run(gpu, &[&d]).unwrap();
        let cost = Cost {
            flops: 4.0 * (b * dim) as f64,
            bytes: 4.0 * (b + dim / 2 + b * dim) as f64,
        };
        bench(
            &mut c,
            &format!("time/{name}/sinusoid/{b}x{dim}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
    }
    c.final_summary();
}
