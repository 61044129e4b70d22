//! Shared by the GPU tests: the adapters to test on, a seeded generator and
//! comparisons with stated tolerances.
//!
//! `D2VLA_TEST_BACKENDS` (default `vulkan,gl`) names the backends every GPU
//! test runs on; a named backend without an adapter fails the test, saying
//! so: a suite where nothing ran must not pass.
#![allow(dead_code)]

use std::sync::{Condvar, Mutex, OnceLock};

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
/// 6 s, which a long GEMM on llvmpipe can take. A loop (`for b in
/// backends()`) holds one backend at a time, whichever comes free first
/// ([`LockedIter`]), so while one test compiles its pipelines on lavapipe
/// another can on llvmpipe: the two cores of a small machine both work
/// (`.cargo/config.toml` runs 8 tests at once, so that a free backend finds
/// a test that wants it). Indexing or iterating the slice (`backends()[0]`,
/// `.iter()`) holds every backend until the value is dropped.
pub fn backends() -> Locked {
    let all = FORCED.with(|f| f.get()).unwrap_or_else(opened);
    Locked {
        all,
        held: std::cell::OnceCell::new(),
    }
}

/// The backends, not held: to read what they are (their names, the
/// versions their kernels chose), never to run on them.
pub fn peek() -> &'static [Backend] {
    FORCED.with(|f| f.get()).unwrap_or_else(opened)
}

/// The first backend alone, held until the value is dropped: for a test
/// that checks what one backend says (argument errors), leaving the others
/// free.
pub fn first_backend() -> One {
    let b = &peek()[0];
    One {
        backend: b,
        _turn: Turn::start(b),
    }
}

pub struct One {
    backend: &'static Backend,
    _turn: Turn,
}

impl std::ops::Deref for One {
    type Target = Backend;
    fn deref(&self) -> &Backend {
        self.backend
    }
}

/// Which opened backends a test holds now, and a signal when one is let go.
struct Holds {
    busy: Mutex<Vec<bool>>,
    freed: Condvar,
}

fn holds() -> &'static Holds {
    static HOLDS: OnceLock<Holds> = OnceLock::new();
    HOLDS.get_or_init(|| Holds {
        busy: Mutex::new(vec![false; opened().len()]),
        freed: Condvar::new(),
    })
}

/// The index in `opened()` of the device `b` runs on (a forced backend
/// shares its device, and so its hold, with the opened one of the same key).
fn device_of(b: &Backend) -> usize {
    opened()
        .iter()
        .position(|o| o.key == b.key)
        .expect("a backend that was opened")
}

/// One opened backend, held by this test until dropped (also when the test
/// panics: the others go on).
struct Hold(usize);

impl Drop for Hold {
    fn drop(&mut self) {
        let h = holds();
        h.busy.lock().unwrap_or_else(|p| p.into_inner())[self.0] = false;
        h.freed.notify_all();
    }
}

/// Waits until one of the devices `wanted` names is free and holds it: the
/// first free one in `wanted`'s order.
fn hold_any(wanted: &[usize]) -> Hold {
    let h = holds();
    let mut busy = h.busy.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        if let Some(&i) = wanted.iter().find(|&&i| !busy[i]) {
            busy[i] = true;
            return Hold(i);
        }
        busy = h.freed.wait(busy).unwrap_or_else(|p| p.into_inner());
    }
}

/// One test's turn on one backend: on its end, `--nocapture` shows how long
/// it held the backend and how many pipelines it built there (the compile
/// of a new pipeline, with Mesa's shader cache off, is most of a test's time).
struct Turn {
    start: std::time::Instant,
    built: usize,
    backend: &'static Backend,
    _hold: Hold,
}

impl Turn {
    fn start(backend: &'static Backend) -> Self {
        Self::held(backend, hold_any(&[device_of(backend)]))
    }

    fn held(backend: &'static Backend, hold: Hold) -> Self {
        Turn {
            start: std::time::Instant::now(),
            built: backend.gpu().pipelines_built(),
            backend,
            _hold: hold,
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
/// it, in the order they come free: a loop takes whichever of the backends
/// it has not run on is free first (waiting only when all of them are held),
/// so while one test compiles its pipelines on lavapipe others go on with
/// llvmpipe, and neither core waits for a long turn on the other backend.
/// Where both are free, loops start on different backends in turn. (So no
/// test may depend on the order.)
pub struct LockedIter {
    all: &'static [Backend],
    /// Positions in `all` not yet run on, in the order to prefer them.
    left: Vec<usize>,
    turn: Option<Turn>,
}

impl Iterator for LockedIter {
    type Item = &'static Backend;
    fn next(&mut self) -> Option<&'static Backend> {
        // The last backend's turn ends before the next one's starts.
        self.turn = None;
        if self.left.is_empty() {
            return None;
        }
        let devices: Vec<usize> = self.left.iter().map(|&i| device_of(&self.all[i])).collect();
        let hold = hold_any(&devices);
        let at = devices
            .iter()
            .position(|&d| d == hold.0)
            .expect("a device asked for");
        let b = &self.all[self.left.remove(at)];
        self.turn = Some(Turn::held(b, hold));
        Some(b)
    }
}

impl IntoIterator for Locked {
    type Item = &'static Backend;
    type IntoIter = LockedIter;
    fn into_iter(self) -> LockedIter {
        static LOOPS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = self.all.len().max(1);
        let first = LOOPS.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % n;
        LockedIter {
            all: self.all,
            left: (0..self.all.len()).map(|i| (first + i) % n).collect(),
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
