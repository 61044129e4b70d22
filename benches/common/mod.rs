//! Shared by the benches: the adapters to run on (`D2VLA_BENCH_BACKENDS`,
//! default `vulkan,gl`), and a timing helper that prints achieved GFLOP/s and
//! GB/s beside the analytical cost, so a reader sees how far from the
//! adapter's limit a kernel is.
#![allow(dead_code)]

use std::cell::RefCell;
use std::time::{Duration, Instant};

use criterion::Criterion;
use d2vla::kernels::{Gpu, GpuOptions, Kernels};

pub fn backends() -> Vec<(String, Kernels)> {
    d2vla::ensure_xdg_runtime_dir();
    let list = std::env::var("D2VLA_BENCH_BACKENDS").unwrap_or_else(|_| "vulkan,gl".into());
    list.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|name| {
            let gpu = Gpu::with_options(&GpuOptions {
                backends: Some(wgpu::Backends::from_comma_list(name)),
                ..GpuOptions::from_env()
            })
            .unwrap_or_else(|e| panic!("bench backend '{name}': {e}"));
            let k = Kernels::new(&gpu).unwrap_or_else(|e| panic!("kernels on {name}: {e}"));
            (name.to_string(), k)
        })
        .collect()
}

/// The analytical cost of one iteration.
#[derive(Clone, Copy)]
pub struct Cost {
    pub flops: f64,
    pub bytes: f64,
}

/// Benchmarks `f` (one whole iteration, GPU work waited for) under criterion
/// and prints the median time per iteration, with GFLOP/s and GB/s from it.
/// The median over criterion's batches (warm-up batches included) keeps a
/// slow first call or a throttled stretch from moving the figure much.
/// Returns that median (seconds), or `None` when filtered out.
pub fn bench(c: &mut Criterion, id: &str, cost: Cost, mut f: impl FnMut()) -> Option<f64> {
    let per_iter = RefCell::new(Vec::new());
    c.bench_function(id, |b| {
        b.iter_custom(|n| {
            let start = Instant::now();
            for _ in 0..n {
                f();
            }
            let e = start.elapsed();
            per_iter
                .borrow_mut()
                .push(e.as_secs_f64() / n.max(1) as f64);
            e
        })
    });
    let mut times = per_iter.into_inner();
    if times.is_empty() {
        return None; // filtered out on the command line
    }
    times.sort_by(f64::total_cmp);
    let secs = times[times.len() / 2];
    println!(
        "{id}: {:.3} ms/iter, {:.1} GFLOP/s, {:.1} GB/s (cost {:.3} GFLOP, {:.1} MB)",
        secs * 1e3,
        cost.flops / secs / 1e9,
        cost.bytes / secs / 1e9,
        cost.flops / 1e9,
        cost.bytes / 1e6
    );
    Some(secs)
}

pub fn criterion() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .without_plots()
        .configure_from_args()
}

/// Per-dispatch GPU times of calls of one kind (`Episode::step_profiled_dispatches`,
/// the same dispatches in every run): the median of each dispatch, summed per
/// stage and kernel label, largest first; each dispatch too with
/// `D2VLA_PER_DISPATCH` set.
#[allow(dead_code)]
pub fn print_per_kernel(id: &str, runs: &[Vec<d2vla::engine::DispatchTime>]) {
    let Some(first) = runs.first() else { return };
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let n = first.len();
    let each = std::env::var_os("D2VLA_PER_DISPATCH").is_some();
    // (stage, label, dispatches, summed median time)
    let mut rows: Vec<(&str, &str, usize, f64)> = Vec::new();
    for (i, d) in first.iter().enumerate() {
        let m = median(runs.iter().map(|r| r[i].time.as_secs_f64()).collect());
        if each {
            println!(
                "{id}:   #{i:<4} {:>8.3} ms  {} / {} {:?}",
                m * 1e3,
                d.stage,
                d.label,
                d.workgroups
            );
        }
        match rows.iter_mut().find(|r| r.0 == d.stage && r.1 == d.label) {
            Some(r) => {
                r.2 += 1;
                r.3 += m;
            }
            None => rows.push((d.stage, d.label, 1, m)),
        }
    }
    let total: f64 = rows.iter().map(|r| r.3).sum();
    rows.sort_by(|a, b| b.3.total_cmp(&a.3));
    println!(
        "{id}: per kernel ({n} dispatches, each timed alone, sum {:.2} ms):",
        total * 1e3
    );
    for (stage, label, count, t) in rows {
        println!(
            "{id}:   {:>8.2} ms {:>5.1}%  {count:>4}x  {stage} / {label}",
            t * 1e3,
            100.0 * t / total
        );
    }
}
