use d2vla::engine::model::ModelOptions;
use d2vla::engine::{init_checkpoint, Checkpoint, Engine, EngineOptions, ModelConfig, StoreDType};
use d2vla::kernels::Gpu;
fn main() {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp/d2vla-xdg");
    let gpu = Gpu::new().unwrap();
    let which: Vec<String> = std::env::args().skip(1).collect();
    for (name, cfg) in [("tiny", ModelConfig::tiny()), ("mid", ModelConfig::mid())] {
        if !which.is_empty() && !which.contains(&name.to_string()) { continue; }
        let p = std::path::PathBuf::from(format!("/tmp/d2/{name}.safetensors"));
        if Checkpoint::open(&p, None).is_err() { init_checkpoint(&cfg, 0, &p, StoreDType::F32).unwrap(); }
        let ckpt = Checkpoint::open(&p, None).unwrap();
        let engine = Engine::load(&gpu, &ckpt, &EngineOptions::default(), ModelOptions::default()).unwrap();
        let o = engine.options().clone();
        let ep = engine.start_episode(&[2, 17]).unwrap();
        let (s, f) = ep.dispatches_per_call();
        // Per-call pieces: slow = siglip + prefill + solve + 7, fast = siglip + adapter + solve + 3.
        let m = engine.model();
        let sig = d2vla::engine::model::siglip::Siglip::new(m).unwrap().pass().len();
        let ring = d2vla::engine::model::KvRing::new(&gpu, &cfg, o.n_slow).unwrap();
        let v = d2vla::kernels::Tensor::zeros(&gpu, &[4, 2], d2vla::kernels::DType::U32).unwrap();
        let vl = d2vla::kernels::Tensor::zeros(&gpu, &[1], d2vla::kernels::DType::U32).unwrap();
        let solve = d2vla::engine::model::expert::ExpertSolve::new(m, &ring, &v, &vl, 4, o.steps).unwrap().dispatches();
        let prefill = s - sig - solve - 7;
        let adapter = f - sig - solve - 3;
        let old = sig + o.n_slow * (5 + prefill) + solve + 2 + if o.fast_path { solve + o.n_slow * o.n_fast * adapter + 3 } else { 0 };
        println!("{name}: n_slow {} n_fast {}; per slow call {s}, per fast call {f} (siglip {sig}, prefill {prefill}, solve {solve}, adapter {adapter}); recorded per episode now {}, before (one prefill per slow slot, one adapter per pair) {old}", o.n_slow, o.n_fast, ep.recorded_dispatches());
    }
}
