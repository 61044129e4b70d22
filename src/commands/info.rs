//! `d2vla info`: the adapters found, the one chosen, the limits and
//! features the kernels use, and per kernel family the version chosen for
//! it and why (`KernelChoice`; `D2VLA_KERNELS` overrides).

use d2vla::kernels::{enumerate_adapters, Gpu, Kernels};

use crate::cli::adapter::gpu_options;
use crate::cli::failure::Res;

// No doc comment: the subcommand's help is the `Info` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    pub backend: Option<String>,
}

pub fn run(args: &Args) -> Res<()> {
    let opts = gpu_options(args.backend.as_deref())?;
    let found = enumerate_adapters(opts.backends);
    println!("adapters found: {}", found.len());
    for a in &found {
        println!("  - {a}");
    }
    let gpu = Gpu::with_options(&opts)?;
    let kernels = Kernels::new(&gpu)?;
    println!("\nchosen:");
    for line in gpu.describe().lines() {
        println!("  {line}");
    }
    println!("\nkernels (family, version, why; D2VLA_KERNELS=family=version,... overrides):");
    for family in kernels.report() {
        println!("  {family}");
    }
    Ok(())
}
