//! `d2vla plan`: the GPU memory a model takes, by component, before
//! anything loads — weights per block at a weight format, each robot's
//! slow ring, fast FIFO, scores and activations — checked against an
//! adapter's limits, with the host memory (the token table, held on the
//! host, and the peak of a load).

use std::path::PathBuf;

use d2vla::engine::model::plan::{Plan, PlanOptions};
use d2vla::engine::model::weights::{
    planned_bytes_by_block, planned_token_table_bytes, weight_format,
};
use d2vla::engine::{Checkpoint, EngineOptions, ModelConfig};
use d2vla::kernels::gemm::quant::Scheme;
use d2vla::kernels::{DType, Gpu};
use serde_json::json;

use crate::cli::adapter::gpu_options;
use crate::cli::failure::{fail, Failure, Res};
use crate::cli::flags::Weights;

// No doc comment: the subcommand's help is the `Plan` variant's, in main.rs.
#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("sizes").required(true).args(["preset", "config", "checkpoint"])))]
pub struct Args {
    /// Model preset (with --checkpoint: for a file without a d2vla.config record).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ModelConfig::PRESETS.iter().copied()))]
    pub preset: Option<String>,
    /// A config record (SPEC §1b, JSON).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A checkpoint: only its header is read (its config, its quantization).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// How the GPU holds matmul weights [default: the checkpoint's quantization, else bf16].
    #[arg(long, value_enum)]
    pub weights: Option<Weights>,
    /// Robots (episodes) served at once: each has its own memories and scratch.
    #[arg(long, default_value_t = 1)]
    pub robots: usize,
    /// The robots use real-time chunking (`serve --rtc`, SPEC §10): each keeps
    /// the expert's activations for the guided solve's backward, and its scratch.
    #[arg(long)]
    pub rtc: bool,
    /// The adapter whose limits to check (a part of its name, as WGPU_ADAPTER_NAME) [default: the one the engine picks].
    #[arg(long)]
    pub adapter: Option<String>,
    /// The GPU's memory in GB, to say whether the whole fits (wgpu does not report it).
    #[arg(long)]
    pub memory_gb: Option<f64>,
    /// One JSON document instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The plan's numbers.
struct Sized {
    model: String,
    format: String,
    weights: Vec<(&'static str, u64)>,
    robot: Vec<(&'static str, u64)>,
    robots: usize,
    host_mapped: u64,
    host_table: u64,
    host_peak: u64,
    adapter: Option<String>,
    problems: Vec<String>,
}

impl Sized {
    fn weights_bytes(&self) -> u64 {
        self.weights.iter().map(|w| w.1).sum()
    }
    fn robot_bytes(&self) -> u64 {
        self.robot.iter().map(|w| w.1).sum()
    }
    fn total(&self) -> u64 {
        self.weights_bytes() + self.robots as u64 * self.robot_bytes()
    }
}

pub fn run(args: &Args) -> Res<()> {
    if args.robots == 0 {
        return fail("--robots must be at least 1");
    }
    let (cfg, model, matmul, mapped) = model_and_format(args)?;
    let schedule = EngineOptions::default().resolve(&cfg)?;
    let opts = PlanOptions {
        matmul_dtype: matmul,
        slow_slots: schedule.n_slow,
        fast_slots: if schedule.fast_path {
            schedule.n_fast
        } else {
            1
        },
        steps: schedule.steps,
    };
    let plan = Plan::new(&cfg, &opts)?;
    let mut sized = Sized {
        model,
        format: format_name(matmul),
        weights: planned_bytes_by_block(&cfg, matmul),
        robot: per_robot(&cfg, &opts, &plan, args.rtc),
        robots: args.robots,
        host_mapped: mapped,
        host_table: planned_token_table_bytes(&cfg, matmul),
        host_peak: load_peak(&cfg),
        adapter: None,
        problems: Vec::new(),
    };
    check_adapter(args, &cfg, &opts, &plan, &mut sized);
    if let Some(gb) = args.memory_gb {
        let have = (gb * 1e9) as u64;
        if sized.total() > have {
            sized.problems.push(format!(
                "the whole needs {}, {} more than the {} the GPU has",
                mb(sized.total()),
                mb(sized.total() - have),
                mb(have)
            ));
        }
    }
    if args.json {
        println!("{}", to_json(&sized, args.memory_gb));
    } else {
        print_table(&sized, args.memory_gb);
    }
    Ok(())
}

/// The config, what to call it, the matmul weights' dtype, and the
/// checkpoint's size on disk (0 without one).
fn model_and_format(args: &Args) -> Res<(ModelConfig, String, DType, u64)> {
    let asked = args.weights.map(|w| w.matmul_dtype());
    if let Some(path) = &args.checkpoint {
        let ckpt = Checkpoint::open(path, args.preset.as_deref())?;
        let (dtype, _) = weight_format(&ckpt, asked.unwrap_or(DType::BF16))?;
        let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        return Ok((
            ckpt.config().clone(),
            path.display().to_string(),
            dtype,
            size,
        ));
    }
    let (cfg, name) = match (&args.preset, &args.config) {
        (Some(p), _) => (ModelConfig::preset(p)?, format!("preset {p}")),
        (None, Some(path)) => {
            let json = std::fs::read_to_string(path)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            let cfg = ModelConfig::from_json(&json)
                .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
            (cfg, format!("config {}", path.display()))
        }
        (None, None) => return fail("name a --preset, a --config or a --checkpoint"),
    };
    cfg.validate()?;
    // A quantized format on a config: the scheme's default group.
    let dtype = match asked.and_then(Scheme::of) {
        Some((scheme, _)) => scheme.dtype(scheme.default_group()),
        None => asked.unwrap_or(DType::BF16),
    };
    Ok((cfg, name, dtype, 0))
}

fn format_name(dtype: DType) -> String {
    match Scheme::of(dtype) {
        Some((s, g)) => format!("{} (group {g})", s.name()),
        None => dtype.to_string(),
    }
}

/// One robot's buffers by component: its memories, their consumers' scores
/// (`p` and `s` over the slow slots, `f` over the fast ones), and the
/// blocks' activations and scratch (SigLIP, the prefill, the adapter, and
/// an expert for each pass that solves); with `rtc`, the guided solve's
/// saved activations and backward scratch (made at a robot's first guided
/// call).
fn per_robot(
    cfg: &ModelConfig,
    opts: &PlanOptions,
    plan: &Plan,
    rtc: bool,
) -> Vec<(&'static str, u64)> {
    let of = |block: &str| {
        plan.buffers
            .iter()
            .filter(|b| b.block == block)
            .map(|b| b.bytes)
            .sum::<u64>()
    };
    let scores_per_slot = (cfg.vlm.depth * cfg.block_len() * 4) as u64;
    let scores = (2 * opts.slow_slots + opts.fast_slots) as u64 * scores_per_slot;
    // The slow pass and the fast pass each solve with an expert of their own.
    let solves = if cfg.adapter.is_some() { 2 } else { 1 };
    let scratch = of("siglip") + of("prefill") + solves * of("expert") + of("adapter");
    let mut out = vec![
        ("slow memory", of("slow memory")),
        ("fast memory", of("fast memory")),
        ("scores", scores),
        ("activations and scratch", scratch),
    ];
    if rtc {
        let floats = d2vla::engine::rtc::saved_activation_floats(cfg)
            + d2vla::engine::rtc::backward_scratch_floats(cfg);
        out.push(("rtc saved activations", 4 * floats as u64));
    }
    out
}

/// Host memory at the peak of a load: the largest tensor in f32 three times
/// over (a GeGLU pair held while its other half is read, then joined).
fn load_peak(cfg: &ModelConfig) -> u64 {
    let largest = d2vla::engine::layout::tensor_specs(cfg)
        .iter()
        .map(|s| s.numel() as u64 * 4)
        .max()
        .unwrap_or(0);
    3 * largest
}

/// The adapter's limits against every buffer bound whole and every weight
/// row; its name, or why there is none.
fn check_adapter(
    args: &Args,
    cfg: &ModelConfig,
    opts: &PlanOptions,
    plan: &Plan,
    sized: &mut Sized,
) {
    let gpu = gpu_options(None).and_then(|mut o| {
        if let Some(name) = &args.adapter {
            o.adapter_name = Some(name.clone());
        }
        Ok(Gpu::with_options(&o)?)
    });
    let gpu = match gpu {
        Ok(g) => g,
        Err(Failure(e)) => {
            sized.adapter = Some(format!("none ({e})"));
            return;
        }
    };
    let line = gpu.describe().lines().next().unwrap_or("").to_string();
    sized.adapter = Some(line.trim_start_matches("adapter: ").to_string());
    let limits = gpu.limits();
    let bind = limits.max_storage_buffer_binding_size;
    for b in plan.buffers.iter().filter(|b| !b.splittable) {
        let limit = bind.min(limits.max_buffer_size);
        if b.bytes > limit {
            sized.problems.push(format!(
                "{} buffer {} needs {} in one binding, {} over the adapter's {}",
                b.block,
                b.name,
                mb(b.bytes),
                mb(b.bytes - limit),
                mb(limit)
            ));
        }
    }
    if let Err(e) = plan.check(cfg, opts, limits) {
        let e = e.to_string();
        if e.contains("weight row") {
            sized.problems.push(e);
        }
    }
}

fn mb(b: u64) -> String {
    format!("{:.1} MB", b as f64 / 1e6)
}

fn print_table(s: &Sized, memory_gb: Option<f64>) {
    println!(
        "plan: {}, weights {}, {} robot(s)",
        s.model, s.format, s.robots
    );
    println!("GPU memory");
    println!("  {:<28}{:>14}", "weights", mb(s.weights_bytes()));
    for (block, bytes) in &s.weights {
        println!("    {block:<26}{:>14}", mb(*bytes));
    }
    println!("  {:<28}{:>14}", "per robot", mb(s.robot_bytes()));
    for (what, bytes) in &s.robot {
        println!("    {what:<26}{:>14}", mb(*bytes));
    }
    println!(
        "  {:<28}{:>14}",
        format!("total for {} robot(s)", s.robots),
        mb(s.total())
    );
    println!("host memory");
    println!("  {:<28}{:>14}", "checkpoint mapped", mb(s.host_mapped));
    println!("  {:<28}{:>14}", "token table", mb(s.host_table));
    println!("  {:<28}{:>14}", "load peak (3 × largest)", mb(s.host_peak));
    println!("adapter: {}", s.adapter.as_deref().unwrap_or("none"));
    if s.problems.is_empty() {
        match memory_gb {
            Some(gb) => println!("fits (limits, and {gb} GB of GPU memory)"),
            None => println!("fits the adapter's limits (pass --memory-gb to check the whole)"),
        }
    } else {
        for p in &s.problems {
            println!("does not fit: {p}");
        }
    }
}

fn to_json(s: &Sized, memory_gb: Option<f64>) -> serde_json::Value {
    let map = |v: &[(&str, u64)]| {
        v.iter()
            .map(|(k, b)| (k.to_string(), json!(b)))
            .collect::<serde_json::Map<_, _>>()
    };
    json!({
        "model": s.model,
        "weights": s.format,
        "robots": s.robots,
        "weights_bytes": s.weights_bytes(),
        "weights_by_block": map(&s.weights),
        "per_robot_bytes": s.robot_bytes(),
        "per_robot": map(&s.robot),
        "total_bytes": s.total(),
        "host": {
            "checkpoint_mapped_bytes": s.host_mapped,
            "token_table_bytes": s.host_table,
            "load_peak_bytes": s.host_peak,
        },
        "adapter": s.adapter,
        "memory_gb": memory_gb,
        "fits": s.problems.is_empty(),
        "problems": s.problems,
    })
}
