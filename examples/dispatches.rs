//! Dispatches per slow and fast call (`Episode::dispatches_per_call`) in
//! each mode, at the `tiny` and `mid` presets (random weights) and for any
//! checkpoints given (openpi's tiny config: `d2vla init --config
//! ../shared/bench/openpi-tiny.config.json --out /tmp/openpi-tiny.safetensors`).
//!
//! ```sh
//! cargo run --release --example dispatches [--by-kernel] [checkpoint.safetensors …]
//! ```
//!
//! `--by-kernel` also lists, per call and stage, how many dispatches each
//! kernel makes.

use d2vla::engine::layout::HostWeights;
use d2vla::engine::model::{ModelOptions, WeightSource};
use d2vla::engine::{Checkpoint, Engine, EngineOptions, Mode, ModelConfig};
use d2vla::kernels::Gpu;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    d2vla::ensure_xdg_runtime_dir();
    let gpu = Gpu::new()?;
    println!("{}", gpu.describe());
    let mut sources: Vec<(String, Box<dyn WeightSource>)> = Vec::new();
    for name in ["tiny", "mid"] {
        let cfg = ModelConfig::preset(name)?;
        sources.push((name.into(), Box::new(HostWeights::random(&cfg, 0)?)));
    }
    let args: Vec<String> = std::env::args().skip(1).collect();
    let by_kernel = args.iter().any(|a| a == "--by-kernel");
    for path in args.iter().filter(|a| *a != "--by-kernel") {
        sources.push((path.clone(), Box::new(Checkpoint::open(path, None)?)));
    }
    println!("{:<40} {:<13} {:>6} {:>6}", "model", "mode", "slow", "fast");
    for (name, src) in &sources {
        for mode in [Mode::D2vla, Mode::FullKv, Mode::SingleFrame] {
            let opts = EngineOptions {
                mode,
                ..Default::default()
            };
            let engine = Engine::load(&gpu, src.as_ref(), &opts, ModelOptions::default())?;
            let ep = engine.start_episode(&[1, 2, 3])?;
            let (slow, fast) = ep.dispatches_per_call();
            println!("{name:<40} {:<13} {slow:>6} {fast:>6}", mode.name());
            if by_kernel {
                let (slow, fast) = ep.call_kernels();
                for (call, stages) in [("slow", Some(slow)), ("fast", fast)] {
                    for (stage, labels) in stages.iter().flatten() {
                        let mut counts: Vec<(&str, usize)> = Vec::new();
                        for l in labels {
                            match counts.iter_mut().find(|(n, _)| n == l) {
                                Some((_, c)) => *c += 1,
                                None => counts.push((l, 1)),
                            }
                        }
                        let list: Vec<String> =
                            counts.iter().map(|(n, c)| format!("{n} {c}")).collect();
                        println!(
                            "    {call} {stage:<24} {:>4}: {}",
                            labels.len(),
                            list.join(", ")
                        );
                    }
                }
            }
        }
    }
    Ok(())
}
