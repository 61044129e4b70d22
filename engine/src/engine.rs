//! The engine and the one way a call runs: the second of the three files a
//! call goes through (`call.rs` inputs → `engine.rs` the step over the batch
//! → `episode.rs` the schedule and the memories).
//!
//! Every call — [`Episode::step`], a batch ([`Engine::step_batch`]), a
//! profiled call, the warm-up's calls, the served calls and the replay — is
//! [`step_calls`] over a batch (a single call is a batch of one):
//!
//! 1. check every call's inputs ([`crate::call::check`]); bad input anywhere
//!    is an error before anything is written or changed;
//! 2. each episode writes its call's inputs ([`Episode::prepare`]: the
//!    images, the schedule's next kind, the pass's inputs);
//! 3. one submission runs every call's recorded dispatches and copies each
//!    call's actions and read views into its episode's readout
//!    ([`crate::readout`]), mapped once (a profiled or warm-up call submits
//!    its stages on their own, then the readout);
//! 4. each episode commits ([`Episode::commit`]: the new block joins its
//!    memory, the views and actions come from the readout).

use d2vla_kernels::{Dispatch, Gpu, StageTimer};

use crate::call::{self, ActionChunk, Observation, RobotChunk};
use crate::config::ModelConfig;
use crate::episode::{Episode, Prepared};
use crate::error::{EngineError, Result};
use crate::model::{Model, ModelOptions, WeightSource};
use crate::options::{EngineOptions, Resolved};
use crate::progress::Progress;
use crate::readout::Words;

/// The model on the device and the resolved options; episodes start from it.
/// (Type-checked, not run: the README's "The API" runs the same steps as a
/// doctest, and each run compiles every pipeline of the engine.)
///
/// ```no_run
/// use d2vla_engine::{init_checkpoint, Checkpoint, Engine, EngineOptions, ModelConfig, Observation, StoreDType};
/// use d2vla_engine::kernels::Gpu;
/// use d2vla_engine::model::ModelOptions;
///
/// # fn main() -> d2vla_engine::Result<()> {
/// # let path = std::env::temp_dir().join("d2vla-doc-engine-tiny.safetensors");
/// # init_checkpoint(&ModelConfig::tiny(), 0, &path, StoreDType::F32)?;
/// let gpu = Gpu::new()?;                                    // or Gpu::from_device(device, queue)
/// let ckpt = Checkpoint::open(&path, None)?;                // Some("pi05") for an openpi checkpoint
/// let engine = Engine::load(&gpu, &ckpt, &EngineOptions::default(), ModelOptions::default())?;
/// let mut episode = engine.start_episode(&[2, 17, 101])?;   // the instruction's token ids
/// let cfg = engine.config();
/// let side = cfg.vision.image_size;
/// let images = vec![0.0f32; cfg.cameras * 3 * side * side]; // [C, 3, side, side] in [-1, 1]
/// let state = vec![0.0f32; cfg.action_dim];                 // normalized, padded to D
/// let chunk = episode.step(&Observation::new(&images, &[true, true, true], &state))?;
/// assert_eq!(chunk.actions.len(), cfg.action_horizon * cfg.action_dim);
/// println!("t = {} ({:?}): {} actions in {:?}", chunk.t, chunk.kind, chunk.actions.len() / cfg.action_dim, chunk.latency);
/// # Ok(()) }
/// ```
pub struct Engine {
    pub(crate) model: Model,
    pub(crate) options: Resolved,
    /// Whether the engine warms up at load and on [`Engine::set_options`].
    warms: bool,
    load_times: LoadTimes,
}

/// The environment variable that turns the warm-up of [`Engine::load`] off:
/// `0`, `false`, `off` or `no` (any other value, or none, keeps it on).
pub const WARM_UP_ENV: &str = "D2VLA_WARM_UP";

/// How long [`Engine::load`] took, by part.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadTimes {
    /// Checking the options, building the kernels and uploading the weights.
    pub upload: std::time::Duration,
    /// [`Engine::warm_up`]; `None` where the engine loaded without it.
    pub warm_up: Option<std::time::Duration>,
}

impl LoadTimes {
    pub fn total(&self) -> std::time::Duration {
        self.upload + self.warm_up.unwrap_or_default()
    }
}

/// Whether [`Engine::load`] warms up: unless [`WARM_UP_ENV`] turns it off.
fn warm_up_by_default() -> bool {
    let off = std::env::var(WARM_UP_ENV).is_ok_and(|v| {
        matches!(
            v.trim().to_ascii_lowercase().as_str(),
            "0" | "false" | "off" | "no"
        )
    });
    !off
}

/// How a step's calls are submitted ([`step_calls`]).
pub(crate) enum Submit<'a> {
    /// Every call's dispatches and readout copies in one submission.
    Together,
    /// Each stage submitted on its own, one step of the bar each (the
    /// warm-up: `what` names the call on the bar).
    ByStage { bar: &'a Progress, what: &'a str },
    /// Each stage's time: GPU timestamps around each stage's compute pass
    /// where the device has them (one submission), else host clocks around
    /// each stage submitted on its own.
    TimedStages,
    /// Each dispatch in its own timed compute pass (one submission).
    TimedDispatches,
}

/// What a submission measured.
pub(crate) enum Timing {
    None,
    Stages(Profile),
    Dispatches(Vec<DispatchTime>),
}

/// A profiled call's time per stage.
#[derive(Clone, Debug)]
pub struct Profile {
    pub stages: Vec<(&'static str, std::time::Duration)>,
    /// Times from GPU timestamp queries (true) or host clocks around
    /// separate submissions (false: the device has no timestamp queries).
    pub gpu_clock: bool,
}

/// One dispatch's GPU time in [`Episode::step_profiled_dispatches`].
#[derive(Clone, Debug)]
pub struct DispatchTime {
    pub stage: &'static str,
    pub label: &'static str,
    pub workgroups: [u32; 3],
    pub time: std::time::Duration,
}

/// A step's calls by stage, in order: every call's stages one after the other.
type Stages<'a> = Vec<(&'static str, Vec<&'a Dispatch>)>;

impl Engine {
    /// Uploads the weights, checks the options against the model and warms
    /// up ([`Engine::warm_up`]: every pipeline an episode dispatches is
    /// compiled and run once, so that no call of an episode waits for a
    /// shader compiler), unless the environment's [`WARM_UP_ENV`] turns the
    /// warm-up off. [`Engine::load_with_warm_up`] decides it in code.
    pub fn load(
        gpu: &Gpu,
        src: &dyn WeightSource,
        options: &EngineOptions,
        model_options: ModelOptions,
    ) -> Result<Self> {
        Self::load_with_warm_up(gpu, src, options, model_options, warm_up_by_default())
    }

    /// [`Engine::load`] with the warm-up on or off whatever the environment
    /// says. Off, the first slow and the first fast call of the engine's
    /// first episode compile their pipelines (seconds on a software
    /// adapter whose shader cache is cold); results are the same either way.
    pub fn load_with_warm_up(
        gpu: &Gpu,
        src: &dyn WeightSource,
        options: &EngineOptions,
        model_options: ModelOptions,
        warm_up: bool,
    ) -> Result<Self> {
        let start = std::time::Instant::now();
        let resolved = options.resolve(src.config())?;
        let model = Model::load(gpu, src, model_options)?;
        let mut engine = Engine {
            model,
            options: resolved,
            warms: warm_up,
            load_times: LoadTimes {
                upload: start.elapsed(),
                warm_up: None,
            },
        };
        if warm_up {
            engine.load_times.warm_up = Some(engine.warm_up()?);
        }
        Ok(engine)
    }

    /// Changes the options (checked against the model) for episodes started
    /// from now on; the weights stay on the device. An engine that warmed up
    /// at load warms up again for options that differ (the new options may
    /// dispatch pipelines the old ones did not; those already built are kept).
    pub fn set_options(&mut self, options: &EngineOptions) -> Result<()> {
        let resolved = options.resolve(&self.model.config)?;
        let changed = resolved != self.options;
        self.options = resolved;
        if self.warms && changed {
            self.warm_up()?;
        }
        Ok(())
    }

    /// How long loading took: the upload, and the warm-up where it ran.
    pub fn load_times(&self) -> LoadTimes {
        self.load_times
    }

    /// Compiles and runs once every pipeline that an episode of the current
    /// options dispatches, and returns the time it took. Software adapters
    /// (lavapipe, llvmpipe) compile a pipeline at its first dispatch, which
    /// would otherwise stall an episode's first slow and first fast call.
    ///
    /// A throwaway episode is recorded (which builds the pipelines) and runs
    /// a slow call and, where the schedule has fast calls, a fast call,
    /// stage by stage (a progress bar on a terminal),
    /// and the frame resize kernels run on small frames of both orientations
    /// (a `Resize`'s pipelines do not depend on the frame size, only its
    /// buffers do, so frames of any size later find them built). Then the
    /// episode is dropped. Nothing it wrote is read again: every buffer its
    /// calls write — memories (ring slots, fast FIFO, validity), scores,
    /// read views, SigLIP's and the passes' scratch, the resize frames, the
    /// readout — is its own and goes with it; a later episode gets new
    /// buffers, which wgpu zero-initializes; the model's weights and the
    /// kernels' dummy binding are only read; host state (options, the noise
    /// seed) is not touched. A later episode's calls are bit-identical to
    /// those of an engine that did not warm up (tests/engine/warm_up.rs checks it).
    pub fn warm_up(&self) -> Result<std::time::Duration> {
        let start = std::time::Instant::now();
        let o = &self.options;
        let fast = o.fast_path && !o.is_slow(o.e);
        // Recording builds the pipelines (most of the time where the
        // shader cache is warm), the calls' first dispatches compile them.
        let bar = Progress::steps("warming up", 2);
        bar.set_message("recording an episode (building pipelines)");
        let mut ep = Episode::new(&self.model, &self.options, &[0])?;
        bar.advance(1);
        let (slow_stages, fast_stages) = ep.stage_counts();
        bar.set_total(2 + slow_stages + if fast { fast_stages } else { 0 });
        ep.warm_resize(&bar)?;
        ep.warm_call(&bar, "slow", false)?;
        if fast {
            ep.warm_call(&bar, "fast", false)?;
        }
        bar.finish();
        Ok(start.elapsed())
    }

    /// [`Engine::warm_up`] for real-time chunking (SPEC §10): a guided slow
    /// call and, where the schedule has fast calls, a guided fast call, on a
    /// throwaway episode, so that the guided solve's pipelines are compiled
    /// before a robot's first guided call (`serve --rtc` runs it at load).
    /// An episode's first guided call still records its guided solve (its
    /// buffers and bind groups), with no pipeline left to compile.
    pub fn warm_up_rtc(&self) -> Result<std::time::Duration> {
        let start = std::time::Instant::now();
        let o = &self.options;
        let fast = o.fast_path && !o.is_slow(o.e);
        let mut ep = Episode::new(&self.model, &self.options, &[0])?;
        let (slow_stages, fast_stages) = ep.stage_counts();
        let bar = Progress::steps(
            "warming up real-time chunking",
            slow_stages + if fast { fast_stages } else { 0 },
        );
        ep.warm_call(&bar, "guided slow", true)?;
        if fast {
            ep.warm_call(&bar, "guided fast", true)?;
        }
        bar.finish();
        Ok(start.elapsed())
    }

    /// Builds an episode's memories and records its passes.
    pub fn start_episode(&self, prompt: &[u32]) -> Result<Episode<'_>> {
        Episode::new(&self.model, &self.options, prompt)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.model.config
    }

    /// The options as episodes run them.
    pub fn options(&self) -> &Resolved {
        &self.options
    }

    /// The model on the device (its kernels and weights).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Advances several episodes by one call each in one submission (a batch
    /// of robots or simulated environments); equal to stepping them one by
    /// one. Each episode draws its noise from its own generator. Bad input
    /// in any episode is an error before anything is submitted or changed.
    pub fn step_batch(
        &self,
        episodes: &mut [&mut Episode<'_>],
        obs: &[Observation<'_>],
    ) -> Result<Vec<ActionChunk>> {
        self.step_batch_with_noise(episodes, obs, &vec![None; obs.len()])
    }

    /// [`Engine::step_batch`] where an episode may bring its call's noise
    /// `X₀` `[H, D]` (`Some`, as [`Episode::step_with_noise`]; its generator
    /// is not drawn from) or draw it from its generator (`None`). An input
    /// error names the episode (`episode 1: …`).
    pub fn step_batch_with_noise(
        &self,
        episodes: &mut [&mut Episode<'_>],
        obs: &[Observation<'_>],
        noise: &[Option<&[f32]>],
    ) -> Result<Vec<ActionChunk>> {
        let named = |i: usize, e: EngineError| EngineError::Input(format!("episode {i}: {e}"));
        Ok(step_calls(&self.model, episodes, obs, noise, named, Submit::Together)?.0)
    }
}

/// The one step: every call of the batch checked, prepared, submitted
/// as `submit` says and committed (see the module doc). `named` names
/// an episode in its input errors (a single call's errors are its own).
/// A call whose actions are not finite is an error after every episode
/// committed (the first such error).
pub(crate) fn step_calls(
    model: &Model,
    episodes: &mut [&mut Episode<'_>],
    obs: &[Observation<'_>],
    noise: &[Option<&[f32]>],
    named: impl Fn(usize, EngineError) -> EngineError,
    submit: Submit<'_>,
) -> Result<(Vec<ActionChunk>, Timing)> {
    let start = std::time::Instant::now();
    check_calls(model, episodes, obs, noise, named)?;
    let mut calls = Vec::with_capacity(episodes.len());
    for ((ep, o), x) in episodes.iter_mut().zip(obs).zip(noise) {
        let drawn;
        let x: &[f32] = match x {
            Some(x) => x,
            None => {
                drawn = ep.draw_noise();
                &drawn
            }
        };
        calls.push(ep.prepare(o, x)?);
    }
    let (words, timing) = submit_calls(model, episodes, &calls, submit)?;
    let mut chunks = Vec::with_capacity(calls.len());
    for (((ep, c), o), w) in episodes.iter_mut().zip(calls).zip(obs).zip(words) {
        chunks.push(ep.commit(c, o, &w));
    }
    let mut chunks = chunks.into_iter().collect::<Result<Vec<_>>>()?;
    for c in &mut chunks {
        c.latency = start.elapsed();
    }
    Ok((chunks, timing))
}

/// Every call's inputs, before anything is written.
fn check_calls(
    model: &Model,
    episodes: &[&mut Episode<'_>],
    obs: &[Observation<'_>],
    noise: &[Option<&[f32]>],
    named: impl Fn(usize, EngineError) -> EngineError,
) -> Result<()> {
    if episodes.len() != obs.len() || noise.len() != obs.len() {
        return Err(EngineError::Input(format!(
            "{} episodes, {} observations and {} noises",
            episodes.len(),
            obs.len(),
            noise.len()
        )));
    }
    let cfg = &model.config;
    for (i, ((ep, o), x)) in episodes.iter().zip(obs).zip(noise).enumerate() {
        if !std::ptr::eq(ep.model(), model) {
            return Err(EngineError::Input(format!(
                "episode {i} belongs to another engine"
            )));
        }
        let checked = match x {
            Some(x) => call::check(cfg, o, x),
            None => call::check_observation(cfg, o),
        };
        checked.map_err(|e| named(i, e))?;
    }
    Ok(())
}

/// Submits the prepared calls as `how` says, then (in the same
/// submission where it is one) the readout copies; maps every readout
/// and waits once.
fn submit_calls(
    model: &Model,
    episodes: &[&mut Episode<'_>],
    calls: &[Prepared],
    how: Submit<'_>,
) -> Result<(Vec<Words>, Timing)> {
    let gpu = model.gpu();
    let mut stages: Stages<'_> = Vec::new();
    for (ep, c) in episodes.iter().zip(calls) {
        stages.extend(ep.stages(c)?);
    }
    let mut enc = gpu.scoped("recording kernels", || {
        gpu.device().create_command_encoder(&Default::default())
    })?;
    let timing = match how {
        Submit::Together => {
            gpu.scoped("recording kernels", || record(&mut enc, &stages))?;
            Timing::None
        }
        Submit::ByStage { bar, what } => {
            for (name, ds) in &stages {
                bar.set_message(&format!("{what} call: {name}"));
                d2vla_kernels::run(gpu, ds)?;
                bar.advance(1);
            }
            Timing::None
        }
        Submit::TimedStages => Timing::Stages(time_stages(gpu, episodes, &stages)?),
        Submit::TimedDispatches => Timing::Dispatches(time_dispatches(gpu, &stages)?),
    };
    drop(stages);
    for (ep, c) in episodes.iter().zip(calls) {
        ep.encode_readout(&mut enc, c)?;
    }
    let commands = gpu.scoped("recording kernels", || enc.finish())?;
    gpu.scoped("running kernels", || gpu.queue().submit([commands]))?;
    let mapped: Vec<_> = episodes.iter().map(|ep| ep.map_readout()).collect();
    gpu.wait("running kernels")?;
    // Every readout is read (and unmapped) before any error is returned.
    let words: Vec<Result<Words>> = episodes
        .iter()
        .zip(mapped)
        .map(|(ep, m)| ep.read_readout(m))
        .collect();
    Ok((words.into_iter().collect::<Result<_>>()?, timing))
}

/// A single call through the engine's step: its errors are its own.
fn own(_: usize, e: EngineError) -> EngineError {
    e
}

/// A single call is the engine's step over a batch of one.
impl Episode<'_> {
    /// The next call, with noise from the episode's seeded generator.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<ActionChunk> {
        let noise = self.draw_noise();
        self.step_with_noise(obs, &noise)
    }

    /// The next call with explicit noise `X₀` `[H, D]` (reproducible runs).
    /// A call with bad inputs is an error and changes nothing.
    pub fn step_with_noise(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<ActionChunk> {
        Ok(self.step_one(obs, noise, Submit::Together)?.0)
    }

    /// This episode's call as the engine's step over a batch of one.
    fn step_one(
        &mut self,
        obs: &Observation<'_>,
        noise: &[f32],
        submit: Submit<'_>,
    ) -> Result<(ActionChunk, Timing)> {
        let model = self.model();
        let obs = std::slice::from_ref(obs);
        let (mut chunks, timing) =
            step_calls(model, &mut [self], obs, &[Some(noise)], own, submit)?;
        let chunk = chunks
            .pop()
            .ok_or_else(|| EngineError::Internal("a step of one call returned none".into()))?;
        Ok((chunk, timing))
    }

    /// [`Episode::step_with_noise`] with each stage's time: from GPU
    /// timestamp queries around each stage's compute pass where the device
    /// has them (one submission), else host-measured with each stage
    /// submitted and waited for on its own. The results equal an unprofiled
    /// call's; only the timing differs.
    pub fn step_profiled(
        &mut self,
        obs: &Observation<'_>,
        noise: &[f32],
    ) -> Result<(ActionChunk, Profile)> {
        match self.step_one(obs, noise, Submit::TimedStages)? {
            (chunk, Timing::Stages(profile)) => Ok((chunk, profile)),
            _ => Err(EngineError::Internal(
                "a timed call returned no stage times".into(),
            )),
        }
    }

    /// [`Episode::step_with_noise`] with every dispatch's GPU time: each
    /// dispatch runs in its own timed compute pass (one submission), so the
    /// sum is a little above a plain call's time. For kernel engineers: where
    /// a call's time goes, kernel by kernel. Needs timestamp queries.
    pub fn step_profiled_dispatches(
        &mut self,
        obs: &Observation<'_>,
        noise: &[f32],
    ) -> Result<(ActionChunk, Vec<DispatchTime>)> {
        if !self.model().gpu().has_timestamps() {
            return Err(EngineError::Config(
                "timing each dispatch needs timestamp queries, which this device lacks".into(),
            ));
        }
        match self.step_one(obs, noise, Submit::TimedDispatches)? {
            (chunk, Timing::Dispatches(times)) => Ok((chunk, times)),
            _ => Err(EngineError::Internal(
                "a timed call returned no dispatch times".into(),
            )),
        }
    }

    /// A call in robot units (SPEC §7): the raw state is normalized with
    /// `stats`, the actions come back unnormalized (relative dims plus the
    /// raw state, absolute dims as they are, padding dropped), all `H` of
    /// them; the first `E` are the ones to execute (`RobotChunk::execute`).
    pub fn step_robot(
        &mut self,
        images: &[f32],
        camera_available: &[bool],
        raw_state: &[f32],
        stats: &crate::norm_stats::NormStats,
    ) -> Result<RobotChunk> {
        let d = self.model().config.action_dim;
        let state = stats.normalize_state(raw_state, d)?;
        let chunk = self.step(&Observation::new(images, camera_available, &state))?;
        let actions = stats.unnormalize_actions(&chunk.actions, d, raw_state)?;
        Ok(RobotChunk {
            actions,
            dims: stats.action_dims(),
            execute: self.options().e,
            chunk,
        })
    }

    /// A warm-up call ([`Engine::warm_up`]) of the kind the schedule has
    /// next, on black images and a zero state, each stage submitted on its
    /// own (one step of `bar` each); `guided`: toward a prefix of zeros
    /// (d = 0, e = H: every weight of the schedule's but the last's > 0).
    fn warm_call(&mut self, bar: &Progress, what: &str, guided: bool) -> Result<()> {
        let cfg = &self.model().config;
        let side = cfg.vision.image_size;
        let images = vec![-1.0; cfg.cameras * 3 * side * side];
        let cams = vec![true; cfg.cameras];
        let state = vec![0.0; cfg.action_dim];
        let noise = self.draw_noise();
        let zeros = vec![0.0; cfg.action_horizon * cfg.action_dim];
        let prefix = crate::rtc::RtcPrefix {
            actions: &zeros,
            delay: 0,
            end: cfg.action_horizon,
        };
        let obs = Observation::new(&images, &cams, &state).with_rtc(guided.then_some(prefix));
        // The warm-up's actions are thrown away: non-finite ones (a
        // checkpoint that makes them) are the first real call's error to
        // report, not the load's.
        match self.step_one(&obs, &noise, Submit::ByStage { bar, what }) {
            Ok(_) | Err(EngineError::Numerics(_)) => Ok(()),
            Err(e) => Err(e),
        }
    }
}

/// Records the stages' dispatches, in order, into one compute pass.
fn record(enc: &mut wgpu::CommandEncoder, stages: &Stages<'_>) {
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some("d2vla"),
        timestamp_writes: None,
    });
    for d in stages.iter().flat_map(|(_, ds)| ds) {
        d.record(&mut pass);
    }
}

/// Each stage's time: the (first) episode's stage timer where the device
/// has timestamps, else host clocks around each stage on its own.
fn time_stages(gpu: &Gpu, episodes: &[&mut Episode<'_>], stages: &Stages<'_>) -> Result<Profile> {
    let names = stages.iter().map(|(n, _)| *n);
    let lists: Vec<Vec<&Dispatch>> = stages.iter().map(|(_, d)| d.clone()).collect();
    let timer = episodes.first().and_then(|ep| ep.timer());
    let (times, gpu_clock) = match timer {
        Some(timer) => (timer.run(gpu, &lists)?, true),
        None => {
            let mut times = Vec::new();
            for ds in &lists {
                let t0 = std::time::Instant::now();
                d2vla_kernels::run(gpu, ds)?;
                times.push(t0.elapsed());
            }
            (times, false)
        }
    };
    Ok(Profile {
        stages: names.zip(times).collect(),
        gpu_clock,
    })
}

/// Every dispatch's GPU time, each in its own timed compute pass.
fn time_dispatches(gpu: &Gpu, stages: &Stages<'_>) -> Result<Vec<DispatchTime>> {
    if !gpu.has_timestamps() {
        return Err(EngineError::Config(
            "timing each dispatch needs timestamp queries, which this device lacks".into(),
        ));
    }
    let mut names = Vec::new();
    let mut lists: Vec<Vec<&Dispatch>> = Vec::new();
    for (stage, ds) in stages {
        for d in ds {
            names.push((*stage, d.label, d.workgroups()));
            lists.push(vec![*d]);
        }
    }
    let timer = StageTimer::new(gpu, lists.len() as u32)?
        .ok_or_else(|| EngineError::Config("no timestamp queries".into()))?;
    let times = timer.run(gpu, &lists)?;
    Ok(names
        .into_iter()
        .zip(times)
        .map(|((stage, label, workgroups), time)| DispatchTime {
            stage,
            label,
            workgroups,
            time,
        })
        .collect())
}
