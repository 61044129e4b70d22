//! Shared by the GPU tests: the adapters to test on, a seeded generator and
//! comparisons with stated tolerances.
//!
//! `D2VLA_TEST_BACKENDS` (default `vulkan,gl`) names the backends every GPU
//! test runs on; a named backend without an adapter fails the test, saying
//! so: a suite where nothing ran must not pass.
#![allow(dead_code)]

use std::sync::{Mutex, MutexGuard, OnceLock};

use d2vla::kernels::{Gpu, GpuOptions, Kernels};

pub struct Backend {
    pub name: String,
    /// Its name in `D2VLA_TEST_BACKENDS`.
    pub key: String,
    pub kernels: Kernels,
}

impl Backend {
    pub fn gpu(&self) -> &Gpu {
        self.kernels.gpu()
    }
}

fn open(name: &str) -> Backend {
    let backends = wgpu::Backends::from_comma_list(name);
    if backends.is_empty() {
        panic!("D2VLA_TEST_BACKENDS names an unknown backend '{name}'");
    }
    let gpu = Gpu::with_options(&GpuOptions {
        backends: Some(backends),
        ..GpuOptions::from_env()
    })
    .unwrap_or_else(|e| {
        panic!(
            "GPU tests need an adapter on backend '{name}' and found none ({e}). \
             Install Mesa's software drivers (apt-get install mesa-vulkan-drivers; \
             llvmpipe for GL comes with libegl-mesa0), or set D2VLA_TEST_BACKENDS \
             to the backends this machine has."
        )
    });
    let kernels = Kernels::new(&gpu).unwrap_or_else(|e| panic!("kernels on {name}: {e}"));
    Backend {
        name: format!("{name} ({})", gpu.info().name),
        key: name.to_string(),
        kernels,
    }
}

/// The backends every GPU test runs on, opened once per test binary. Each
/// backend is held by one test at a time: wgpu's GL backend shares one
/// context between threads and panics when a thread waits for it more than
/// 6 s, which a long GEMM on llvmpipe can take. Each backend has its own
/// lock, taken as a test reaches it (`for b in backends()`: the first
/// backend's lock, then the next one's), so while one test compiles its
/// pipelines on lavapipe another can on llvmpipe: the two cores of a small
/// machine both work. Indexing or iterating the slice (`backends()[0]`,
/// `.iter()`) holds every backend until the value is dropped.
pub fn backends() -> Locked {
    let all = FORCED.with(|f| f.get()).unwrap_or_else(opened);
    Locked {
        all,
        held: std::cell::OnceCell::new(),
    }
}

/// The lock of the opened device `b` runs on (a forced backend shares its
/// device, and so its lock, with the opened one of the same key).
fn lock(b: &Backend) -> MutexGuard<'static, ()> {
    static LOCKS: OnceLock<Vec<Mutex<()>>> = OnceLock::new();
    let all = opened();
    let locks = LOCKS.get_or_init(|| all.iter().map(|_| Mutex::new(())).collect());
    let i = all
        .iter()
        .position(|o| o.key == b.key)
        .expect("a backend that was opened");
    locks[i].lock().unwrap_or_else(|p| p.into_inner())
}

/// One test's turn on one backend: on its end, `--nocapture` shows how long
/// it held the backend and how many pipelines it built there (the compile
/// of a new pipeline, with Mesa's shader cache off, is most of a test's time).
struct Turn {
    start: std::time::Instant,
    built: usize,
    backend: &'static Backend,
    _guard: MutexGuard<'static, ()>,
}

impl Turn {
    fn start(backend: &'static Backend) -> Self {
        let guard = lock(backend);
        Turn {
            start: std::time::Instant::now(),
            built: backend.gpu().pipelines_built(),
            backend,
            _guard: guard,
        }
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        eprintln!(
            "[turn] {}: {} {:.1} s, pipelines +{}",
            std::thread::current().name().unwrap_or("?"),
            self.backend.key,
            self.start.elapsed().as_secs_f64(),
            self.backend.gpu().pipelines_built() - self.built
        );
    }
}

thread_local! {
    /// The backends [`backends`] returns on this thread while
    /// [`with_choice`] runs tests.
    static FORCED: std::cell::Cell<Option<&'static [Backend]>> = const { std::cell::Cell::new(None) };
}

/// Runs `tests` (the functions of other tests of this file, on this thread)
/// with `spec` forced over every backend's kernels through
/// `Kernels::with_choice` (`D2VLA_KERNELS`'s grammar), on the backends
/// `keep` accepts: for versions and tile sizes the rule does not pick here.
/// The pipelines they build stay in each device's cache.
pub fn with_choice(spec: &str, keep: impl Fn(&Backend) -> bool, tests: &[(&str, fn())]) {
    let forced: Vec<Backend> = opened()
        .iter()
        .filter(|b| keep(b))
        .map(|b| {
            let _turn = Turn::start(b);
            Backend {
                name: format!("{} [{spec}]", b.name),
                key: b.key.clone(),
                kernels: Kernels::new(b.gpu())
                    .and_then(|k| k.with_choice(spec))
                    .unwrap_or_else(|e| panic!("{spec} on {}: {e}", b.name)),
            }
        })
        .collect();
    assert!(!forced.is_empty(), "{spec}: no backend kept");
    // Leaked: a few kernels a test binary keeps until it exits.
    let forced: &'static [Backend] = Vec::leak(forced);
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            FORCED.with(|f| f.set(None));
        }
    }
    let _reset = Reset;
    FORCED.with(|f| f.set(Some(forced)));
    for (name, test) in tests {
        eprintln!("{name} with {spec}");
        test();
    }
}

/// The backends, to iterate (each held in its turn) or to index (all held).
pub struct Locked {
    all: &'static [Backend],
    held: std::cell::OnceCell<Vec<Turn>>,
}

impl std::ops::Deref for Locked {
    type Target = [Backend];
    fn deref(&self) -> &[Backend] {
        // In the order of `opened()`, as every test takes them: no deadlock.
        self.held
            .get_or_init(|| self.all.iter().map(Turn::start).collect());
        self.all
    }
}

/// The backends one after another, each held while the loop's body runs on
/// it. Loops start on different backends in turn (the first loop of a test
/// binary on the first backend, the next on the second, …): two tests that
/// start together compile their pipelines on two backends at once, rather
/// than the second waiting for the first's turn on the same backend.
pub struct LockedIter {
    all: &'static [Backend],
    first: usize,
    taken: usize,
    turn: Option<Turn>,
}

impl Iterator for LockedIter {
    type Item = &'static Backend;
    fn next(&mut self) -> Option<&'static Backend> {
        // The last backend's turn ends before the next one's starts.
        self.turn = None;
        if self.taken == self.all.len() {
            return None;
        }
        let b = &self.all[(self.first + self.taken) % self.all.len()];
        self.taken += 1;
        self.turn = Some(Turn::start(b));
        Some(b)
    }
}

impl IntoIterator for Locked {
    type Item = &'static Backend;
    type IntoIter = LockedIter;
    fn into_iter(self) -> LockedIter {
        static LOOPS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let first = LOOPS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        LockedIter {
            all: self.all,
            first: first % self.all.len().max(1),
            taken: 0,
            turn: None,
        }
    }
}

fn opened() -> &'static [Backend] {
    static ALL: OnceLock<Vec<Backend>> = OnceLock::new();
    ALL.get_or_init(|| {
        d2vla::ensure_xdg_runtime_dir();
        let list = std::env::var("D2VLA_TEST_BACKENDS").unwrap_or_else(|_| "vulkan,gl".into());
        let out: Vec<Backend> = list
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(open)
            .collect();
        assert!(!out.is_empty(), "D2VLA_TEST_BACKENDS names no backend");
        out
    })
}

/// xorshift64*: deterministic, dependency-free test data.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E3779B97F4A7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }
    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform() * scale).collect()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Asserts |got − want| ≤ atol + rtol·|want| everywhere, naming the worst entry.
#[track_caller]
pub fn assert_close(what: &str, got: &[f32], want: &[f64], atol: f64, rtol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g as f64 - w).abs();
        let excess = err - (atol + rtol * w.abs());
        if excess > worst.1 || excess.is_nan() || !g.is_finite() {
            worst = (i, if g.is_finite() { excess } else { f64::INFINITY });
        }
    }
    if worst.1 > 0.0 {
        let i = worst.0;
        panic!(
            "{what}: entry {i} is {} but the reference is {} (|err| {:.3e} > {atol:.1e} + {rtol:.1e}·|ref|)",
            got[i],
            want[i],
            (got[i] as f64 - want[i]).abs()
        );
    }
}
