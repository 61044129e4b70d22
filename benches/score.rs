//! Score updates at the `pi05` size: the EMA over a consumer `s` view
//! (three historical blocks at ratio 0.7 and the current block, 18 layers),
//! the own-block update of a prefill's current block, zeroing one new block, and clearing all R = 4 blocks. Bytes: each
//! touched score read and written, each `a_sum` word read.

mod common;

use common::{bench, Cost};
use d2vla::kernels::score::{clear, ema, ema_block, zero_block, Scale, DEFAULT_RHO};
use d2vla::kernels::select::{select, BlockShape, Budget, ViewBuffers, ViewSpec};
use d2vla::kernels::{run, DType, Tensor};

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
        let data: Vec<f32> = (0..r * l * p)
            .map(|i| ((i * 7919 % 1013) as f32) / 1013.0)
            .collect();
        let scores = Tensor::from_f32(gpu, &[r, l, p], &data).unwrap();
        let validity = Tensor::from_u32(gpu, &[r, p], &vec![1; r * p]).unwrap();
        let spec = ViewSpec::new(shape, l, r, 3, true, Budget::ratio(0.7)).unwrap();
        let bufs = ViewBuffers::new(gpu, &spec).unwrap();
        bufs.set_blocks(gpu, &spec, &[1, 2, 3], Some(0)).unwrap();
        let sel = select(
            &k,
            &spec,
            &scores,
            &validity,
            &bufs.blocks,
            &bufs.entries,
            &bufs.count,
        )
        .unwrap();
        run(gpu, &[&sel]).unwrap();
        let n = bufs.read(gpu).unwrap().len();
        let a_sum = Tensor::zeros(gpu, &[l, spec.max_len()], DType::F32).unwrap();
        let d = ema(
            &k,
            &scores,
            &a_sum,
            &bufs.entries,
            &bufs.count,
            DEFAULT_RHO,
            Scale::Fixed(1.0 / 208.0),
        )
        .unwrap();
        let cost = Cost {
            flops: 4.0 * (n * l) as f64,
            bytes: 12.0 * (n * l) as f64 + 8.0 * n as f64,
        };
        bench(&mut c, &format!("score/{name}/ema/{n}x{l}"), cost, || {
            run(gpu, &[&d]).unwrap()
        });
        let a_own = Tensor::zeros(gpu, &[l, spec.max_len() + p], DType::F32).unwrap();
        let d = ema_block(
            &k,
            &scores,
            &a_own,
            spec.max_len(),
            &validity,
            &bufs.blocks,
            1,
            DEFAULT_RHO,
            Scale::Fixed(1.0 / 7744.0),
        )
        .unwrap();
        let cost = Cost {
            flops: 4.0 * (p * l) as f64,
            bytes: 12.0 * (p * l) as f64 + 4.0 * p as f64,
        };
        bench(
            &mut c,
            &format!("score/{name}/ema_block/{p}x{l}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let d = zero_block(&k, &scores, &bufs.blocks, 1).unwrap();
        let cost = Cost {
            flops: 0.0,
            bytes: 4.0 * (l * p) as f64,
        };
        bench(
            &mut c,
            &format!("score/{name}/zero_block/{l}x{p}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
        let d = clear(&k, &scores).unwrap();
        let cost = Cost {
            flops: 0.0,
            bytes: 4.0 * (r * l * p) as f64,
        };
        bench(
            &mut c,
            &format!("score/{name}/clear/{r}x{l}x{p}"),
            cost,
            || run(gpu, &[&d]).unwrap(),
        );
    }
    c.final_summary();
}
