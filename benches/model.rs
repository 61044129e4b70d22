//! The model's GPU blocks at `tiny` (or the preset `D2VLA_BENCH_MODEL` names,
//! e.g. `mid`: width 256, 4 layers, 224×224 images): SigLIP over three cameras, a VLM
//! prefill against three stored blocks, the 10-step expert solve, and the
//! adapter's refinement, with the analytical FLOPs of `model::plan::flops`
//! and the weight bytes each block reads.

mod common;

use common::{bench, Cost};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::adapter::Adapter;
use d2vla::engine::model::expert::ExpertSolve;
use d2vla::engine::model::plan::flops;
use d2vla::engine::model::prefill::Prefill;
use d2vla::engine::model::siglip::Siglip;
use d2vla::engine::model::{KvRing, Model, ModelOptions};
use d2vla::kernels::Tensor;

fn config() -> (String, ModelConfig) {
    let name = std::env::var("D2VLA_BENCH_MODEL").unwrap_or_else(|_| "tiny".into());
    let cfg = ModelConfig::preset(&name).unwrap_or_else(|e| panic!("D2VLA_BENCH_MODEL: {e}"));
    (name, cfg)
}

fn main() {
    let mut c = common::criterion();
    let (preset, cfg) = config();
    let w = HostWeights::random(&cfg, 1).unwrap();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let model = Model::load(gpu, &w, ModelOptions::default()).unwrap();
        let p = cfg.block_len();
        let slow = KvRing::new(gpu, &cfg, 4).unwrap();
        let fast = KvRing::new(gpu, &cfg, 2).unwrap();
        // Three full historical blocks in slots 0..3, all slots valid.
        let cap = 4 * p;
        let hist: Vec<u32> = (0..3u32)
            .flat_map(|s| (0..p as u32).flat_map(move |t| [s, t]))
            .collect();
        let mut pairs = hist.clone();
        pairs.resize(2 * cap, u32::MAX);
        let view = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
        let view_len = Tensor::from_u32(gpu, &[1], &[3 * p as u32]).unwrap();
        let mut cond = hist.clone();
        cond.extend((0..p as u32).flat_map(|t| [3, t]));
        cond.resize(2 * cap, u32::MAX);
        let cond_view = Tensor::from_u32(gpu, &[cap, 2], &cond).unwrap();
        let cond_len = Tensor::from_u32(gpu, &[1], &[4 * p as u32]).unwrap();

        let mut s = Siglip::new(&model).unwrap();
        let v = &cfg.vision;
        s.set_images(
            &model,
            &vec![0.1; cfg.cameras * 3 * v.image_size * v.image_size],
        )
        .unwrap();
        let pre =
            Prefill::new(&model, &slow, &view, &view_len, cap, Some(&s.tokens), true).unwrap();
        pre.set_block(&model, 3, &vec![true; p], &[1, 2, 3])
            .unwrap();
        let solve = ExpertSolve::new(&model, &slow, &cond_view, &cond_len, cap, 10, true).unwrap();
        solve
            .set_inputs(
                &model,
                &vec![0.5; cfg.action_horizon * cfg.action_dim],
                &vec![0.1; cfg.action_dim],
            )
            .unwrap();
        let ad = Adapter::new(&model, &s.tokens, &slow, &fast).unwrap();
        ad.set_inputs(&model, (3, 0), 1.0 / 3.0, &[true; 3], &vec![true; p])
            .unwrap();
        // First runs compile nothing new but touch every buffer once.
        s.run(&model).unwrap();
        pre.run(&model).unwrap();
        solve.run(&model).unwrap();
        ad.run(&model).unwrap();

        let wbytes = model.weights.bytes() as f64;
        let id = |b: &str| format!("model/{preset}/{name}/{b}");
        bench(
            &mut c,
            &id("siglip"),
            Cost {
                flops: flops::siglip(&cfg),
                bytes: wbytes * 0.0,
            },
            || s.run(&model).unwrap(),
        );
        bench(
            &mut c,
            &id("prefill(3 blocks)"),
            Cost {
                flops: flops::prefill(&cfg, 3 * p),
                bytes: 0.0,
            },
            || pre.run(&model).unwrap(),
        );
        bench(
            &mut c,
            &id("expert solve(10 steps, 4 blocks)"),
            Cost {
                flops: 10.0 * flops::velocity(&cfg, 4 * p),
                bytes: 0.0,
            },
            || solve.run(&model).unwrap(),
        );
        bench(
            &mut c,
            &id("adapter"),
            Cost {
                flops: flops::adapter(&cfg),
                bytes: 0.0,
            },
            || ad.run(&model).unwrap(),
        );
        println!(
            "model/{preset}/{name}: dispatches per run: prefill {}, expert solve {}; weights {:.1} MB",
            pre.dispatches(true),
            solve.dispatches(true),
            wbytes / 1e6
        );
    }
    c.final_summary();
}
