//! Read-view selection at the `pi05` size: a ring of R = 4 slow blocks
//! (L = 18, P = 968), three historical blocks and the current one (consumer
//! `s`), at ratios 1.0 and 0.7. "GFLOP/s" counts the ranking's comparisons;
//! bytes are the visual scores of the history read, the validity of the
//! blocks read and the entries written.

mod common;

use common::{bench, Cost};
use d2vla::kernels::select::{comparisons, select, BlockShape, Budget, ViewBuffers, ViewSpec};
use d2vla::kernels::{run, Tensor};

fn main() {
    let mut c = common::criterion();
    let shape = BlockShape {
        cameras: 3,
        tokens: 256,
        instruction_slots: 200,
    };
    let (r, l, p) = (4, 18, shape.positions());
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let scores: Vec<f32> = (0..r * l * p)
            .map(|i| ((i * 7919 % 1013) as f32) / 1013.0)
            .collect();
        let validity: Vec<u32> = (0..r * p)
            .map(|i| (i % p < shape.visual() + 40) as u32)
            .collect();
        let scores = Tensor::from_f32(gpu, &[r, l, p], &scores).unwrap();
        let validity = Tensor::from_u32(gpu, &[r, p], &validity).unwrap();
        for ratio in [1.0, 0.7] {
            let spec = ViewSpec::new(shape, l, r, 3, true, Budget::ratio(ratio)).unwrap();
            let bufs = ViewBuffers::new(gpu, &spec).unwrap();
            bufs.set_blocks(gpu, &spec, &[1, 2, 3], Some(0)).unwrap();
            let d = select(
                &k,
                &spec,
                &scores,
                &validity,
                &bufs.blocks,
                &bufs.entries,
                &bufs.count,
            )
            .unwrap();
            let cost = Cost {
                flops: comparisons(&spec, 3),
                bytes: 4.0 * (3 * l * shape.visual() + 4 * p) as f64 + 8.0 * spec.max_len() as f64,
            };
            bench(
                &mut c,
                &format!("select/{name}/ratio{ratio:.1}/3+1x{p}"),
                cost,
                || run(gpu, &[&d]).unwrap(),
            );
        }
    }
    c.final_summary();
}
