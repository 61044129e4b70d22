//! `d2vla init`: a checkpoint of deterministic random weights for a preset
//! or any config record.

use std::path::PathBuf;

use d2vla::engine::layout::tensor_specs;
use d2vla::engine::{init_checkpoint, ModelConfig, StoreDType};

use crate::cli::checkpoints::default_dtype;
use crate::cli::failure::{fail, Failure, Res};

// No doc comment: the subcommand's help is the `Init` variant's, in main.rs.
#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("sizes").required(true).args(["preset", "config"])))]
pub struct Args {
    /// Model preset.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// A config record (JSON, as examples/pi05-small.config.json) instead of a preset: any size.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the SplitMix64 stream: one seed, one checkpoint.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The checkpoint file to write (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Storage dtype of every tensor [default: bf16 for pi05, f32 for the others].
    #[arg(long, value_enum)]
    pub dtype: Option<DType>,
}

/// `--dtype`: the storage dtype of every tensor.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum DType {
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

pub fn run(args: &Args) -> Res<()> {
    let (cfg, shown) = match (&args.preset, &args.config) {
        (Some(p), _) => (ModelConfig::preset(p)?, format!("preset {p}")),
        (None, Some(path)) => {
            let json = std::fs::read_to_string(path)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            let cfg = ModelConfig::from_json(&json)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            (cfg, format!("config {}", path.display()))
        }
        (None, None) => return fail("name a --preset or a --config file"),
    };
    let dtype = args
        .dtype
        .map(StoreDType::from)
        .unwrap_or(default_dtype(args.preset.as_deref().unwrap_or("")));
    let (out, seed) = (&args.out, args.seed);
    init_checkpoint(&cfg, seed, out, dtype)?;
    let specs = tensor_specs(&cfg);
    let params: usize = specs.iter().map(|s| s.numel()).sum();
    println!(
        "wrote {}: {shown}, seed {seed}, {} tensors, {params} parameters in {dtype}",
        out.display(),
        specs.len()
    );
    Ok(())
}
