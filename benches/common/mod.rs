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
