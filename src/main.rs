//! The `d2vla` command-line tool: `demo` (the main job: a synthetic episode
//! on the cached `tiny` checkpoint), `bench` (the paper's comparison on this
//! adapter), `replay` (SPEC §9 episode files), `serve` and `serve-bench`
//! (the openpi websocket server), `init`, `info` and `tokenize` (a prompt
//! through the checkpoint's tokenizer).
//!
//! This file only parses the command line; each subcommand's flags and
//! work live in its own module under `commands/`, and what they share
//! (errors, adapter, cached checkpoints, the demo's scene and inputs) under
//! `cli/`.

mod cli;
mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use cli::failure::Failure;
use commands::{bench, demo, info, init, plan, quantize, replay, serve, serve_bench, tokenize};

#[derive(Parser)]
#[command(name = "d2vla", version, about = "D²-VLA inference engine on wgpu")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: a synthetic episode on the tiny model, per call and summed up.
    ///
    /// Three cameras watch coloured discs move, one camera drops out for two
    /// calls; the model is the `tiny`
    /// checkpoint (written once with seed 0 and cached), printing each call's
    /// kind, latency and the history tokens each consumer read, then slow vs
    /// fast vs single-frame latency, GPU memory by component and a checksum
    /// of the actions.
    Demo(demo::Args),
    /// The paper's comparison on this adapter: modes and a ratio sweep.
    ///
    /// single-frame vs full-kv vs d2vla at the same sizes (median latency of slow and fast calls, GPU
    /// memory, load time and first calls), the dual rate's two ratios, then a sweep of the retention
    /// ratio 1.0 … 0.3 (d2vla, every consumer) with latency and the history tokens read.
    Bench(bench::Args),
    /// Replays a recorded episode file (the README's "Replaying an episode").
    ///
    /// The engine options come from its
    /// `d2vla.options` metadata, every call with the file's noise; writes
    /// `actions`, `kind`, `t` and, with --trace, each call's read views and
    /// the scores after it.
    Replay(replay::Args),
    /// An openpi-compatible websocket policy server (openpi's protocol): an episode per connection.
    ///
    /// openpi's clients (`openpi_client.WebsocketClientPolicy`) connect
    /// unchanged; the calls of robots waiting at the same moment are stepped
    /// together on one GPU. A new episode starts on connect, when the prompt
    /// text changes, or on `"reset": true` in an observation; `"noise"`
    /// `[H, D]` f32 replaces the episode's generator for that call.
    Serve(serve::Args),
    /// The server under load: calls/s and p50/p99 latency at several client counts.
    ///
    /// The baseline is one episode stepped alone through the library (no
    /// socket); then N websocket clients on this machine call a server in
    /// lockstep, each its own episode (LIBERO-shaped observations: two
    /// 224×224 uint8 frames, the state, a prompt).
    ServeBench(serve_bench::Args),
    /// The adapters found, the one chosen, and the limits and features the kernels use.
    Info(info::Args),
    /// Writes a checkpoint of deterministic random weights for a preset or any config record.
    ///
    /// Every
    /// tensor the model reads (by openpi's names), the config in the header
    /// metadata, fresh adapters that refine nothing. One tensor is generated at
    /// a time, so `pi05` needs about 7 GB of disk but little memory.
    Init(init::Args),
    /// Writes a checkpoint with its matmul weights quantized to int8 or int4 (SPEC §11).
    ///
    /// The same tensor names, the checkpoint's records kept and `d2vla.quant`
    /// added; embeddings, norms, biases and position tables as they were.
    /// Read tensor by tensor, so memory stays around the largest tensor.
    Quantize(quantize::Args),
    /// The GPU memory a model takes, by component, without loading it: whether it fits.
    ///
    /// Weights per block at a weight format (f32, bf16, int8, int4), each
    /// robot's slow ring, fast FIFO, scores and activations, the total for
    /// --robots, the host memory of a load, and every buffer against the
    /// adapter's binding and buffer limits. A checkpoint's header only is read.
    Plan(plan::Args),
    /// A prompt through a SentencePiece tokenizer, as openpi builds it: the ids as a JSON array.
    ///
    /// The text is cleaned as openpi does (stripped, `_` and newlines to
    /// spaces) and starts with BOS; `text` appends the "\n" token (π0,
    /// pi05_libero), `pi05-state` writes "Task: …, State: <256 bins>;\nAction: "
    /// (pi05_droid, pi05_aloha, pi05_base). A prompt longer than --max-len is
    /// cut, with a warning on stderr.
    Tokenize(tokenize::Args),
}

fn main() -> ExitCode {
    d2vla::ensure_xdg_runtime_dir();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help, --version, and a bare `d2vla` (help on stderr): as clap does them.
        Err(e)
            if !e.use_stderr()
                || e.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand =>
        {
            e.exit()
        }
        Err(e) => {
            let msg = e.render().to_string();
            eprint!("d2vla: {}", msg.strip_prefix("error: ").unwrap_or(&msg));
            return ExitCode::from(2);
        }
    };
    let result = match &cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Serve(args) => serve::run(args),
        Command::ServeBench(args) => serve_bench::run(args),
        Command::Info(args) => info::run(args),
        Command::Init(args) => init::run(args),
        Command::Quantize(args) => quantize::run(args),
        Command::Plan(args) => plan::run(args),
        Command::Tokenize(args) => tokenize::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(e)) => {
            eprintln!("d2vla: {e}");
            ExitCode::FAILURE
        }
    }
}
