//! The bench's results as one JSON document (`--json`) or as tables.

use d2vla::engine::{CallKind, MemoryReport};
use d2vla::kernels::Gpu;
use serde_json::json;

use super::measure::{DualRate, Measured, Results};
use super::rtc::{KindRow, RtcAt, RtcMeasured};
use crate::cli::failure::Res;
use crate::cli::report::{fmt_bytes, fmt_ms, median};

fn opt_json(v: Option<f64>) -> serde_json::Value {
    v.map_or(serde_json::Value::Null, |x| json!(x))
}

fn memory_json(m: &MemoryReport) -> serde_json::Value {
    json!({"weights": m.weights, "slow_memory": m.slow_memory, "fast_memory": m.fast_memory,
           "scores": m.scores, "scratch": m.scratch, "total": m.total()})
}

fn fmt_read(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.1}"))
}

fn fmt_gflop(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.4}"))
}

fn fmt_ratio(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.2}"))
}

fn fmt_s(d: Option<std::time::Duration>) -> String {
    d.map_or("-".to_string(), |d| format!("{:.2} s", d.as_secs_f64()))
}

/// The history tokens read per consumer, `p/s/f`.
fn fmt_history(m: &Measured) -> String {
    format!(
        "{}/{}/{}",
        fmt_read(m.read_mean(0)),
        fmt_read(m.read_mean(1)),
        fmt_read(m.read_mean(2))
    )
}

/// The whole bench as one JSON document on stdout.
pub fn print_json(
    gpu: &Gpu,
    preset: &str,
    checkpoint: &str,
    r: &Results,
    rtc: Option<&RtcMeasured>,
    more: &[RtcAt],
) -> Res<()> {
    let (cfg, d, steps, dual) = (&r.cfg, &r.schedule, r.schedule.steps, &r.dual);
    let doc = json!({
        "adapter": {"name": gpu.info().name, "backend": format!("{:?}", gpu.info().backend), "software": gpu.is_software()},
        "preset": preset,
        "checkpoint": checkpoint,
        "schedule": {"E": d.e, "V": d.v, "n_slow": d.n_slow, "n_fast": d.n_fast, "steps": steps},
        "warmup_calls": r.warmup,
        "measured_calls": r.calls,
        "modes": r.modes.iter().map(|(mode, m)| {
            let (gs, gf) = m.gflop(cfg, steps);
            json!({
                "mode": mode.name(),
                "slow": {"calls": m.slow.len(), "median_s": opt_json(median(&m.slow)), "latencies_s": m.slow, "gflop": opt_json(gs)},
                "fast": {"calls": m.fast.len(), "median_s": opt_json(median(&m.fast)), "latencies_s": m.fast, "gflop": opt_json(gf)},
                "history_read_mean": {"p": opt_json(m.read_mean(0)), "s": opt_json(m.read_mean(1)), "f": opt_json(m.read_mean(2))},
                "memory_bytes": memory_json(&m.memory),
                "load_s": {"upload": m.load.upload.as_secs_f64(), "warm_up": opt_json(m.load.warm_up.map(|d| d.as_secs_f64())), "total": m.load.total().as_secs_f64()},
                "first_call": {
                    "slow_s": opt_json(m.first_slow), "slow_vs_median": opt_json(m.first_vs_median(CallKind::Slow)),
                    "fast_s": opt_json(m.first_fast), "fast_vs_median": opt_json(m.first_vs_median(CallKind::Fast)),
                },
                "fast_per_flop_share": opt_json(m.fast_per_flop_share(cfg, steps)),
            })
        }).collect::<Vec<_>>(),
        "dual_rate": {
            "calls_per_period": dual.calls_per_period,
            "mean_d2vla_call_s": opt_json(dual.mean_d2vla_s),
            "single_frame_call_s": opt_json(dual.single_frame_s),
            "mean_d2vla_vs_single_frame": opt_json(dual.mean_vs_single_frame),
            "mean_d2vla_vs_single_frame_target": DualRate::MEAN_TARGET,
            "mean_d2vla_vs_single_frame_gflop": opt_json(dual.mean_vs_single_frame_flop),
            "fast_per_flop_share": opt_json(dual.fast_per_flop_share),
            "fast_per_flop_share_target": DualRate::FAST_TARGET,
        },
        "sweep": r.sweep.iter().map(|(ratio, m)| json!({
            "ratio": ratio,
            "slow_median_s": opt_json(median(&m.slow)),
            "fast_median_s": opt_json(median(&m.fast)),
            "history_read_mean": {"p": opt_json(m.read_mean(0)), "s": opt_json(m.read_mean(1)), "f": opt_json(m.read_mean(2))},
        })).collect::<Vec<_>>(),
        "rtc": rtc.map(|m| rtc_json(m, cfg, steps)),
        "rtc_configs": more.iter().map(|a| {
            let mut v = rtc_json(&a.measured, &a.cfg, a.steps);
            v["config"] = json!(a.config);
            v["preset"] = json!(a.preset);
            v
        }).collect::<Vec<_>>(),
    });
    println!("{}", serde_json::to_string_pretty(&doc)?);
    Ok(())
}

/// The bench as tables on stdout: the modes, their memory, their load and
/// first calls, the dual rate, and the ratio sweep.
pub fn print_tables(adapter: &str, preset: &str, r: &Results, rtc: Option<&RtcMeasured>) {
    let d = &r.schedule;
    println!("d2vla bench on {adapter}: preset {preset}, E = {}, V = {}, N_slow = {}, N_fast = {}, {} Euler steps", d.e, d.v, d.n_slow, d.n_fast, d.steps);
    println!("each run: {} calls to fill the memories, then {} measured calls; latency: median per kind; history p/s/f: tokens read from earlier blocks, mean per call\n", r.warmup, r.calls);
    print_modes(r);
    print_memory(r);
    print_load(r);
    print_dual(&r.dual);
    print_sweep(&r.sweep);
    if let Some(m) = rtc {
        print_rtc(m, &r.cfg, r.schedule.steps, "");
    }
}

/// `--rtc-config`'s run, as the preset's.
pub fn print_rtc_at(a: &RtcAt) {
    let at = format!(" at {} ({})", a.config, a.preset);
    print_rtc(&a.measured, &a.cfg, a.steps, &at);
}

fn print_modes(r: &Results) {
    println!(
        "{:<13} {:>10} {:>10} {:>10} {:>10}  {:>17}  {:>10}",
        "mode", "slow", "fast", "GFLOP slow", "GFLOP fast", "history p/s/f", "GPU memory"
    );
    for (mode, m) in &r.modes {
        let (gs, gf) = m.gflop(&r.cfg, r.schedule.steps);
        println!(
            "{:<13} {:>10} {:>10} {:>10} {:>10}  {:>17}  {:>10}",
            mode.name(),
            fmt_ms(median(&m.slow)),
            fmt_ms(median(&m.fast)),
            fmt_gflop(gs),
            fmt_gflop(gf),
            fmt_history(m),
            fmt_bytes(m.memory.total())
        );
    }
}

fn print_memory(r: &Results) {
    println!("\nGPU memory by component");
    println!(
        "{:<13} {:>11} {:>11} {:>11} {:>11} {:>11}",
        "mode", "weights", "slow mem", "fast mem", "scores", "scratch"
    );
    for (mode, m) in &r.modes {
        let r = &m.memory;
        println!(
            "{:<13} {:>11} {:>11} {:>11} {:>11} {:>11}",
            mode.name(),
            fmt_bytes(r.weights),
            fmt_bytes(r.slow_memory),
            fmt_bytes(r.fast_memory),
            fmt_bytes(r.scores),
            fmt_bytes(r.scratch)
        );
    }
}

fn print_load(r: &Results) {
    println!("\nload and first calls (the first call of each kind of the episode, warm-up calls included, per the kind's median)");
    println!(
        "{:<13} {:>9} {:>9} {:>11} {:>6} {:>11} {:>6}",
        "mode", "upload", "warm-up", "first slow", "×", "first fast", "×"
    );
    for (mode, m) in &r.modes {
        println!(
            "{:<13} {:>9} {:>9} {:>11} {:>6} {:>11} {:>6}",
            mode.name(),
            fmt_s(Some(m.load.upload)),
            fmt_s(m.load.warm_up),
            fmt_ms(m.first_slow),
            fmt_ratio(m.first_vs_median(CallKind::Slow)),
            fmt_ms(m.first_fast),
            fmt_ratio(m.first_vs_median(CallKind::Fast)),
        );
    }
}

fn print_dual(dual: &DualRate) {
    let k = dual.calls_per_period;
    println!("\ndual rate (medians of this run)");
    println!(
        "  mean d2vla call (1 slow + {} fast per V) / single-frame call: {} / {} = {} (target ≤ {})",
        k - 1,
        fmt_ms(dual.mean_d2vla_s),
        fmt_ms(dual.single_frame_s),
        fmt_ratio(dual.mean_vs_single_frame),
        DualRate::MEAN_TARGET
    );
    println!(
        "    in analytical GFLOP (the ratio if every pass ran at one FLOP rate): {}",
        fmt_ratio(dual.mean_vs_single_frame_flop)
    );
    println!(
        "  d2vla fast call / its FLOP share of a slow call, (fast/slow time) / (fast/slow GFLOP): {} (target ≤ {})",
        fmt_ratio(dual.fast_per_flop_share),
        DualRate::FAST_TARGET
    );
}

fn print_sweep(sweep: &[(f64, Measured)]) {
    let total_read = |m: &Measured| (0..3).map(|g| m.read_mean(g).unwrap_or(0.0)).sum::<f64>();
    let full = sweep.first().map(|(_, m)| total_read(m)).unwrap_or(0.0);
    if sweep.is_empty() {
        return;
    }
    println!("\nretention ratio sweep (d2vla, every consumer)");
    println!(
        "{:>5} {:>10} {:>10}  {:>17} {:>9}",
        "ratio", "slow", "fast", "history p/s/f", "vs 1.0"
    );
    for (r, m) in sweep {
        let rel = if full > 0.0 {
            format!("{:.2}", total_read(m) / full)
        } else {
            "-".into()
        };
        println!(
            "{r:>5.1} {:>10} {:>10}  {:>17} {:>9}",
            fmt_ms(median(&m.slow)),
            fmt_ms(median(&m.fast)),
            fmt_history(m),
            rel
        );
    }
}

/// The real-time chunking run as JSON: the prefix, and per kind the plain
/// and guided medians, their ratio, GFLOP and GFLOP/s.
fn rtc_json(m: &RtcMeasured, cfg: &d2vla::engine::ModelConfig, steps: usize) -> serde_json::Value {
    let kind = |k: &KindRow| {
        json!({
            "plain_median_s": opt_json(k.plain_s), "guided_median_s": opt_json(k.guided_s),
            "guided_vs_plain": opt_json(k.ratio),
            "plain_gflop": opt_json(k.plain_gflop), "guided_gflop": opt_json(k.guided_gflop),
            "plain_gflop_per_s": opt_json(k.plain_rate()), "guided_gflop_per_s": opt_json(k.guided_rate()),
        })
    };
    let [slow, fast] = m.rows(cfg, steps);
    json!({
        "executed": m.executed, "delay": m.delay, "prefix_end": m.end,
        "calls": {"slow": m.guided.slow.len(), "fast": m.guided.fast.len()},
        "slow": kind(&slow), "fast": kind(&fast),
        "guided_vs_plain_target": RTC_TARGET,
    })
}

/// Issue 26: the guided solve at most 3× the plain one on lavapipe.
const RTC_TARGET: f64 = 3.0;

fn fmt_rate(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.2}"))
}

fn print_rtc(m: &RtcMeasured, cfg: &d2vla::engine::ModelConfig, steps: usize, at: &str) {
    println!(
        "\nreal-time chunking (SPEC §10){at}: the guided solve next to the plain one, one engine, two episodes in lockstep on the same inputs, {} actions between calls, d = {}, e = {} ({} guided calls measured)",
        m.executed,
        m.delay,
        m.end,
        m.guided.slow.len() + m.guided.fast.len()
    );
    println!(
        "{:<5} {:>10} {:>10} {:>13} {:>11} {:>12} {:>14} {:>15}",
        "kind",
        "plain",
        "guided",
        "guided/plain",
        "GFLOP plain",
        "GFLOP guided",
        "GFLOP/s plain",
        "GFLOP/s guided"
    );
    let [slow, fast] = m.rows(cfg, steps);
    for (name, k) in [("slow", slow), ("fast", fast)] {
        if k.plain_s.is_none() {
            continue;
        }
        println!(
            "{name:<5} {:>10} {:>10} {:>13} {:>11} {:>12} {:>14} {:>15}",
            fmt_ms(k.plain_s),
            fmt_ms(k.guided_s),
            fmt_ratio(k.ratio),
            fmt_gflop(k.plain_gflop),
            fmt_gflop(k.guided_gflop),
            fmt_rate(k.plain_rate()),
            fmt_rate(k.guided_rate()),
        );
    }
    println!("  target: guided/plain ≤ {RTC_TARGET} (issue 26, on lavapipe); a guided call's GFLOP: the plain call's plus one expert VJP per Euler step");
}
