//! The adapter a command runs on: wgpu's options from the environment,
//! `--backend` over `WGPU_BACKEND`.

use d2vla::kernels::{Gpu, GpuOptions};

use super::failure::{fail, Res};

/// wgpu's options from the environment, with `--backend` over WGPU_BACKEND.
pub fn gpu_options(backend: Option<&str>) -> Res<GpuOptions> {
    let mut opts = GpuOptions::from_env();
    if let Some(b) = backend {
        let parsed = wgpu::Backends::from_comma_list(b);
        if parsed.is_empty() {
            return fail(format!("unknown backend '{b}' (vulkan, gl, metal, dx12)"));
        }
        opts.backends = Some(parsed);
    }
    Ok(opts)
}

pub fn open_gpu(backend: Option<&str>) -> Res<Gpu> {
    Ok(Gpu::with_options(&gpu_options(backend)?)?)
}

/// The adapter in one line: name, backend, and whether it is a software one.
pub fn adapter_line(gpu: &Gpu) -> String {
    let info = gpu.info();
    let kind = if gpu.is_software() { ", software" } else { "" };
    format!("{} ({:?}{kind})", info.name, info.backend)
}
