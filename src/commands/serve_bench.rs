//! `d2vla serve-bench`: the server under load. The baseline is one episode
//! stepped alone through the library; then N websocket clients on this
//! machine call a server in lockstep ([`d2vla::serve::bench`]).

use std::path::{Path, PathBuf};

use d2vla::engine::{init_checkpoint, ModelConfig, PolicyPreset, StoreDType};
use d2vla::serve::bench::Level;

use super::serve::ServeArgs;
use crate::cli::checkpoints::CACHED_SEED;
use crate::cli::failure::{fail, Failure, Res};

// No doc comment: the subcommand's help is the `ServeBench` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Client counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    pub clients: Vec<usize>,
    /// Measured calls per client.
    #[arg(long, default_value_t = 40)]
    pub calls: usize,
    /// Calls per client before measuring.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// Print one JSON document instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// serve-bench's default tokenizer.
const TEST_TOKENIZER: &[u8] = include_bytes!("../../tests/fixtures/tokenizer/test.model");

pub fn run(args: &Args) -> Res<()> {
    let (serve, calls, warmup) = (&args.serve, args.calls, args.warmup);
    if calls == 0 || args.clients.contains(&0) {
        return fail("serve-bench needs --calls and every --clients count above 0");
    }
    let dir = std::env::temp_dir().join(format!("d2vla-serve-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| Failure(format!("{}: {e}", dir.display())))?;
    let checkpoint = match &serve.checkpoint {
        Some(p) => p.clone(),
        None => {
            let p = dir.join("tiny.safetensors");
            init_checkpoint(&ModelConfig::tiny(), CACHED_SEED, &p, StoreDType::F32)?;
            p
        }
    };
    let norm_stats = match &serve.norm_stats {
        Some(p) => p.clone(),
        None => unit_norm_stats(&dir, &serve.policy)?,
    };
    let tokenizer = match &serve.tokenizer {
        Some(p) => p.clone(),
        None => {
            // The 300-piece test tokenizer fits the tiny checkpoint's vocabulary.
            let p = dir.join("test.model");
            std::fs::write(&p, TEST_TOKENIZER)
                .map_err(|e| Failure(format!("{}: {e}", p.display())))?;
            p
        }
    };
    let config = serve.config(checkpoint, tokenizer, norm_stats)?;
    let mut levels = vec![d2vla::serve::bench::alone(&config, warmup, calls)?];
    for &n in &args.clients {
        levels.push(d2vla::serve::bench::served(&config, n, warmup, calls)?);
    }
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        let doc = serde_json::json!({
            "policy": serve.policy,
            "mode": serve.mode,
            "calls_per_client": calls,
            "warmup": warmup,
            "levels": levels.iter().map(|l| l.to_json()).collect::<Vec<_>>(),
        });
        println!("{doc}");
        return Ok(());
    }
    print_table(&levels);
    Ok(())
}

/// Norm stats of q01 = −1, q99 = 1 for the policy's state and actions,
/// written into `dir`.
fn unit_norm_stats(dir: &Path, policy: &str) -> Res<PathBuf> {
    let p = dir.join("norm_stats.json");
    let preset: PolicyPreset = policy.parse()?;
    let q = |n: usize, v: f64| vec![v; n];
    let stats = serde_json::json!({"norm_stats": {
        "state": {"q01": q(preset.state_dims(), -1.0), "q99": q(preset.state_dims(), 1.0)},
        "actions": {"q01": q(preset.action_dims(), -1.0), "q99": q(preset.action_dims(), 1.0)},
    }});
    std::fs::write(&p, stats.to_string()).map_err(|e| Failure(format!("{}: {e}", p.display())))?;
    Ok(p)
}

fn print_table(levels: &[Level]) {
    println!(
        "{:>10} {:>7} {:>9} {:>9} {:>9} {:>7}",
        "clients", "calls", "calls/s", "p50 ms", "p99 ms", "batch"
    );
    for l in levels {
        let who = if l.clients == 0 {
            "alone".to_string()
        } else {
            l.clients.to_string()
        };
        println!(
            "{who:>10} {:>7} {:>9.1} {:>9.2} {:>9.2} {:>7.2}",
            l.calls, l.calls_per_s, l.p50_ms, l.p99_ms, l.mean_batch
        );
    }
}
