//! `d2vla replay`: a recorded episode file (SPEC §9) through the engine,
//! every call with the file's noise, the outputs written to `--out`.

use std::path::PathBuf;

use d2vla::engine::model::ModelOptions;
use d2vla::engine::{CallKind, Checkpoint, Engine, EpisodeFile, ModelConfig};

use crate::cli::adapter::{adapter_line, open_gpu};
use crate::cli::failure::Res;
use crate::cli::flags::Weights;
use crate::cli::inputs::{replay_inputs, robot_actions, InputArgs};

// No doc comment: the subcommand's help is the `Replay` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint (safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Preset of a checkpoint without `d2vla.config` metadata (an openpi one).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// The episode file to replay.
    #[arg(long)]
    pub episode: PathBuf,
    /// The output file (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the read views (view_p, view_s, view_f) and scores (scores_p, scores_s, scores_f).
    #[arg(long)]
    pub trace: bool,
    /// How the GPU holds matmul weights: bf16 (the default; a quantized file: as it is), f32,
    /// or int8 / int4 (an unquantized checkpoint quantized at load, SPEC §11).
    #[arg(long, value_enum, default_value = "bf16")]
    pub weights: Weights,
    /// Backends to consider, as wgpu's WGPU_BACKEND takes them (vulkan, gl, metal, dx12).
    #[arg(long)]
    pub backend: Option<String>,
    /// With --tokenizer and --prompt: every call's prompt_tokens replaced by the text, tokenized
    /// (pi05-state: with that call's state, which needs --policy for the robot's state length);
    /// with --policy and --norm-stats: also `actions_robot` [calls, H, D_robot] in robot units.
    #[command(flatten)]
    pub inputs: InputArgs,
}

pub fn run(args: &Args) -> Res<()> {
    let mut file = EpisodeFile::read(&args.episode)?;
    let ckpt = Checkpoint::open(&args.checkpoint, args.preset.as_deref())?;
    let policy = replay_inputs(&args.inputs, &mut file, ckpt.config())?;
    file.check_model(ckpt.config(), &args.episode.display().to_string())?;
    let gpu = open_gpu(args.backend.as_deref())?;
    // Engine::load shows the upload's progress bar (large uploads, on a terminal).
    let engine = Engine::load(
        &gpu,
        &ckpt,
        &file.options,
        ModelOptions {
            matmul_dtype: args.weights.matmul_dtype(),
            fuse_norms: None,
        },
    )?;
    let mut output = d2vla::engine::replay(&engine, &file, args.trace)?;
    if let Some(policy) = &policy {
        output.robot_actions = Some(robot_actions(policy, &file, &output)?);
    }
    output.write(&args.out, &file.options)?;
    let slow = output
        .kind
        .iter()
        .filter(|k| matches!(k, CallKind::Slow))
        .count();
    println!(
        "replayed {} calls ({slow} slow, {} fast, mode {}) on {}: wrote {}{}",
        output.calls,
        output.calls - slow,
        file.options.mode.name(),
        adapter_line(&gpu),
        args.out.display(),
        if args.trace { " with the trace" } else { "" }
    );
    println!(
        "actions checksum (FNV-1a of the f32 bits): {:#018x}",
        output.checksum()
    );
    Ok(())
}
