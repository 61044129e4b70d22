//! The `d2vla` command-line tool.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use d2vla::engine::layout::tensor_specs;
use d2vla::engine::{init_checkpoint, ModelConfig, StoreDType};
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
    /// Writes a checkpoint of deterministic random weights for a preset: every
    /// tensor the model reads (openpi names, SPEC §1), the config in the header
    /// metadata, fresh adapters that refine nothing. One tensor is generated at
    /// a time, so `pi05` needs about 7 GB of disk but little memory.
    Init {
        /// Model preset.
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
        preset: String,
        /// Seed of the SplitMix64 stream: one seed, one checkpoint.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The checkpoint file to write (replaced if it exists).
        #[arg(long)]
        out: PathBuf,
        /// Storage dtype of every tensor [default: bf16 for pi05, f32 for the others].
        #[arg(long, value_enum)]
        dtype: Option<DType>,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum DType {
    F32,
    Bf16,
    F16,
}

impl From<DType> for StoreDType {
    fn from(d: DType) -> Self {
        match d {
            DType::F32 => StoreDType::F32,
            DType::Bf16 => StoreDType::BF16,
            DType::F16 => StoreDType::F16,
        }
    }
}

fn init(preset: &str, seed: u64, out: &Path, dtype: Option<DType>) -> Result<(), String> {
    let cfg = ModelConfig::preset(preset).map_err(|e| e.to_string())?;
    // pi05 in f32 would be 13 GB; bf16 is what the GPU keeps matmul weights in.
    let dtype =
        dtype.map(StoreDType::from).unwrap_or(if preset == "pi05" { StoreDType::BF16 } else { StoreDType::F32 });
    init_checkpoint(&cfg, seed, out, dtype).map_err(|e| e.to_string())?;
    let specs = tensor_specs(&cfg);
    let params: usize = specs.iter().map(|s| s.numel()).sum();
    println!(
        "wrote {}: preset {preset}, seed {seed}, {} tensors, {params} parameters in {dtype}",
        out.display(),
        specs.len()
    );
    Ok(())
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
        Command::Init { preset, seed, out, dtype } => init(&preset, seed, &out, dtype),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("d2vla: {e}");
            ExitCode::FAILURE
        }
    }
}
