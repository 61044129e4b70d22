//! The `d2vla` command-line tool.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use d2vla::kernels::{enumerate_adapters, Gpu, GpuOptions, Kernels};

#[derive(Parser)]
#[command(name = "d2vla", version, about = "D²-VLA inference engine on wgpu")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The adapters found, the one chosen, and the limits and features the kernels use.
    Info {
        /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
        #[arg(long)]
        backend: Option<String>,
    },
}

fn ensure_runtime_dir() {
    // Mesa's EGL (the GL backend) complains without XDG_RUNTIME_DIR.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let dir = std::env::temp_dir().join("d2vla-xdg");
        if std::fs::create_dir_all(&dir).is_ok() {
            std::env::set_var("XDG_RUNTIME_DIR", dir);
        }
    }
}

fn info(backend: Option<String>) -> Result<(), String> {
    let mut opts = GpuOptions::from_env();
    if let Some(b) = &backend {
        let parsed = wgpu::Backends::from_comma_list(b);
        if parsed.is_empty() {
            return Err(format!("unknown backend '{b}' (vulkan, gl, metal, dx12)"));
        }
        opts.backends = Some(parsed);
    }
    let found = enumerate_adapters(opts.backends);
    println!("adapters found: {}", found.len());
    for a in &found {
        println!("  - {a}");
    }
    let gpu = Gpu::with_options(&opts).map_err(|e| e.to_string())?;
    let kernels = Kernels::new(&gpu).map_err(|e| e.to_string())?;
    println!("\nchosen:");
    for line in gpu.describe().lines() {
        println!("  {line}");
    }
    println!("  GEMM version: {}", kernels.gemm_variant().name());
    Ok(())
}

fn main() -> ExitCode {
    ensure_runtime_dir();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info { backend } => info(backend),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("d2vla: {e}");
            ExitCode::FAILURE
        }
    }
}
