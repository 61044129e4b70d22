//! `d2vla quantize`: a checkpoint's matmul weights quantized to int8 or
//! int4 (SPEC §11), every other tensor and record kept.

use std::path::PathBuf;

use d2vla::engine::checkpoint::quantize_checkpoint;
use d2vla::engine::{Checkpoint, ModelConfig};
use d2vla::kernels::gemm::quant::Scheme;

use crate::cli::failure::Res;

// No doc comment: the subcommand's help is the `Quantize` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint to quantize (ours, openpi's or lerobot's layout).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The model's sizes, for a checkpoint without a d2vla.config record (openpi's).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// The scheme: int8 (−127..127) or int4 (−8..7), symmetric, one f32 scale a group.
    #[arg(long, value_enum)]
    pub weights: QuantWeights,
    /// Values of a row a scale covers [default: 128 for int8, 32 for int4]; a multiple of 16
    /// (int8) or 32 (int4). A row whose length is not a multiple ends in a shorter group.
    #[arg(long)]
    pub group: Option<u32>,
    /// The quantized checkpoint to write (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
}

/// `--weights`: the quantization scheme.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum QuantWeights {
    Int8,
    Int4,
}

pub fn run(args: &Args) -> Res<()> {
    let scheme = match args.weights {
        QuantWeights::Int8 => Scheme::Int8,
        QuantWeights::Int4 => Scheme::Int4,
    };
    let src = Checkpoint::open(&args.checkpoint, args.preset.as_deref())?;
    let r = quantize_checkpoint(&src, scheme, args.group.unwrap_or(0), &args.out)?;
    let mb = |b: u64| b as f64 / 1e6;
    println!(
        "wrote {}: {} weights quantized to {}, {} tensors copied; {:.1} MB → {:.1} MB",
        args.out.display(),
        r.quantized,
        r.quant.describe(),
        r.copied,
        mb(r.bytes_in),
        mb(r.bytes_out)
    );
    Ok(())
}
