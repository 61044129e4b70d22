//! An application that owns its `wgpu::Device` and hands it to d2vla.
//!
//! The application creates the instance, adapter and device itself (as a
//! renderer or simulator would), gives the engine a clone of the device and
//! queue with `Gpu::from_device` — no second device is opened, and the
//! application's own error and device-lost callbacks stay in place — then
//! runs a short control loop: every call it executes the first `E` of the
//! `H` actions the policy returns.
//!
//! ```sh
//! cargo run --release --example embed [checkpoint.safetensors]
//! ```
//!
//! Without an argument it writes (once) the `tiny` checkpoint of seed 0 into
//! the temp directory.

use std::process::ExitCode;

use d2vla::engine::model::ModelOptions;
use d2vla::engine::{
    init_checkpoint, Checkpoint, Engine, EngineOptions, ModelConfig, Observation, StoreDType,
};
use d2vla::kernels::Gpu;

/// Control calls in the loop.
const CALLS: usize = 6;

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("embed: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    // Mesa's EGL (the GL backend) wants one.
    d2vla::ensure_xdg_runtime_dir();

    // The application's own device.
    let instance = wgpu::Instance::default();
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))?;
    // Ask for what the engine's kernels can use where the adapter has it:
    // subgroups (the CPU adapters' GEMM) and timestamps (profiled calls),
    // and the adapter's own limits (large models bind large buffers).
    let features =
        adapter.features() & (wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY);
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("my application"),
        required_features: features,
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;
    println!(
        "application device on {} ({:?})",
        adapter.get_info().name,
        adapter.get_info().backend
    );

    // Hand it to the engine: the application keeps its handles.
    let gpu = Gpu::from_device(device.clone(), queue.clone());

    let path = match std::env::args_os().nth(1) {
        Some(p) => p.into(),
        None => {
            let p = std::env::temp_dir().join("d2vla-embed-tiny-seed0.safetensors");
            if Checkpoint::open(&p, None).is_err() {
                init_checkpoint(&ModelConfig::tiny(), 0, &p, StoreDType::F32)?;
            }
            p
        }
    };
    let ckpt = Checkpoint::open(&path, None)?;
    let options = EngineOptions::default();
    let engine = Engine::load(&gpu, &ckpt, &options, ModelOptions::default())?;
    let cfg = engine.config();
    // E, the actions to execute per call: the options as the engine runs them.
    let (side, e) = (cfg.vision.image_size, options.resolve(cfg)?.e);
    println!(
        "policy {} loaded: {} cameras of {side}×{side}, horizon H = {}, executing E = {e} per call",
        path.display(),
        cfg.cameras,
        cfg.action_horizon
    );

    let mut episode = engine.start_episode(&[2, 17, 101])?;
    let mut state = vec![0.0f32; cfg.action_dim];
    for call in 0..CALLS {
        // Stand-ins for the robot's cameras: a brightness ramp that moves.
        let images: Vec<f32> = (0..cfg.cameras * 3 * side * side)
            .map(|i| (((i % side) + call * 3) % side) as f32 / side as f32 * 2.0 - 1.0)
            .collect();
        let cameras = vec![true; cfg.cameras];
        let chunk = episode.step(&Observation::new(&images, &cameras, &state))?;
        println!("call {call}: t = {}, {:?} call, {:.1} ms; executing {e} actions (first 7 dims, model space):", chunk.t, chunk.kind, chunk.latency.as_secs_f64() * 1e3);
        for (k, action) in chunk.actions.chunks(cfg.action_dim).take(e).enumerate() {
            let dims: Vec<String> = action.iter().take(7).map(|a| format!("{a:+.3}")).collect();
            println!("  step {:>3}: [{}]", chunk.t + k, dims.join(", "));
        }
        // The executed actions move the (normalized) state: the last one is where the arm ends up.
        if let Some(last) = chunk.actions.chunks(cfg.action_dim).nth(e - 1) {
            for (s, a) in state.iter_mut().zip(last) {
                *s = a.clamp(-1.0, 1.0);
            }
        }
    }

    // The device is still the application's to use.
    device.poll(wgpu::PollType::wait_indefinitely())?;
    Ok(())
}
