//! The engine and its episodes (SPEC §3–§5), read beside
//! `reference/episode.rs`: an [`Episode`] owns its memories
//! ([`crate::memory`]: the slow memory and the fast FIFO, each with its
//! consumers' scores and read views), SigLIP, and the two passes recorded
//! over them when it starts ([`crate::slow_pass`], [`crate::fast_pass`]).
//! [`Episode::step`] matches the call kind and runs `slow_call` or
//! `fast_call`: prepare (write the call's inputs) → submit (one submission)
//! → commit (the new block joins its memory, the actions come back).

use d2vla_kernels::resize::{Resize, ResizeVariant};
use d2vla_kernels::{run, Dispatch, Gpu, StageTimer};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::fast_pass::{FastCall, FastPass};
use crate::layout::SplitMix64;
use crate::memory::{budget, FastMemory, SlowMemory};
use crate::model::siglip::Siglip;
use crate::model::{Model, ModelOptions, WeightSource};
use crate::options::{EngineOptions, Resolved};
use crate::progress::Progress;
use crate::slow_pass::{SlowCall, SlowPass};

/// Which branch served a call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CallKind {
    Slow,
    Fast,
}

/// A camera frame as cameras and openpi clients give it: uint8 RGB, HWC,
/// any size (1 ..= [`MAX_FRAME_SIDE`] per side). The engine resizes it on
/// the GPU exactly as openpi's server does (SPEC §7).
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// `[height, width, 3]` bytes.
    pub data: &'a [u8],
    pub height: usize,
    pub width: usize,
}

/// The largest frame side the engine takes.
pub const MAX_FRAME_SIDE: usize = 8192;

impl<'a> Frame<'a> {
    pub fn new(data: &'a [u8], height: usize, width: usize) -> Self {
        Frame {
            data,
            height,
            width,
        }
    }

    /// No frame: allowed for an unavailable camera, which then sees black
    /// (openpi's zero image, −1 in model space).
    pub fn absent() -> Self {
        Frame::new(&[], 0, 0)
    }

    pub fn is_absent(&self) -> bool {
        self.data.is_empty() && self.height == 0 && self.width == 0
    }
}

/// One call's images.
#[derive(Clone, Debug)]
pub enum Images<'a> {
    /// `[C, 3, side, side]` f32 in [-1, 1], resized already.
    Model(&'a [f32]),
    /// One frame per camera, in model order, resized on the GPU.
    Frames(Vec<Frame<'a>>),
}

/// One call's inputs: the images, a flag per camera, the normalized state
/// padded to `D`, and optionally this call's instruction ids.
#[derive(Clone, Debug)]
pub struct Observation<'a> {
    pub images: Images<'a>,
    pub camera_available: &'a [bool],
    pub state: &'a [f32],
    /// This call's instruction ids (≤ S, with BOS where the checkpoint
    /// wants one); `None` keeps the episode's current ids. A fast call
    /// encodes no instruction (its block keeps the anchor's): ids it brings
    /// take effect at the next slow call. π0.5 checkpoints trained with
    /// the discrete state input need new ids every call (SPEC §7).
    pub prompt: Option<&'a [u32]>,
}

impl<'a> Observation<'a> {
    /// Model-space images `[C, 3, side, side]`, the episode's prompt.
    pub fn new(images: &'a [f32], camera_available: &'a [bool], state: &'a [f32]) -> Self {
        Observation {
            images: Images::Model(images),
            camera_available,
            state,
            prompt: None,
        }
    }

    /// Camera frames as they come, the episode's prompt.
    pub fn frames(frames: Vec<Frame<'a>>, camera_available: &'a [bool], state: &'a [f32]) -> Self {
        Observation {
            images: Images::Frames(frames),
            camera_available,
            state,
            prompt: None,
        }
    }

    /// This call's instruction ids.
    pub fn with_prompt(mut self, ids: &'a [u32]) -> Self {
        self.prompt = Some(ids);
        self
    }
}

/// One call's output.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// `[H, D]`, model space (normalized, padded).
    pub actions: Vec<f32>,
    pub kind: CallKind,
    /// Environment step of the call.
    pub t: usize,
    /// Host wall time of the call: input writes, the submission, the GPU
    /// work and the actions' readback.
    pub latency: std::time::Duration,
}

/// The model on the device and the resolved options; episodes start from it.
///
/// ```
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
    model: Model,
    options: Resolved,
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
    /// (a [`Resize`]'s pipelines do not depend on the frame size, only its
    /// buffers do, so frames of any size later find them built). Then the
    /// episode is dropped. Nothing it wrote is read again: every buffer its
    /// calls write — memories (ring slots, fast FIFO, validity), scores,
    /// read views, SigLIP's and the passes' scratch, the resize frames —
    /// is its own and goes with it; a later episode gets new buffers, which
    /// wgpu zero-initializes; the model's weights and the kernels' dummy
    /// binding are only read; host state (options, the noise seed) is not
    /// touched. A later episode's calls are bit-identical to those of an
    /// engine that did not warm up (tests/warm_up.rs checks it).
    pub fn warm_up(&self) -> Result<std::time::Duration> {
        let start = std::time::Instant::now();
        let o = &self.options;
        let fast = o.fast_path && !o.is_slow(o.e);
        // Recording builds the pipelines (most of the time where the
        // shader cache is warm), the calls' first dispatches compile them.
        let bar = Progress::steps("warming up", 2);
        bar.set_message("recording an episode (building pipelines)");
        let mut ep = Episode::new(self, &[0])?;
        bar.advance(1);
        let slow_stages = ep.slow_pass.stages(&ep.siglip).len() as u64;
        let fast_stages = match (&ep.fast_pass, fast) {
            (Some(pass), true) => pass.stages(&ep.siglip).len() as u64,
            _ => 0,
        };
        bar.set_total(2 + slow_stages + fast_stages);
        ep.warm_resize(&bar)?;
        ep.warm_call(&bar, "slow")?;
        if fast {
            ep.warm_call(&bar, "fast")?;
        }
        bar.finish();
        Ok(start.elapsed())
    }

    /// Builds an episode's memories and records its passes.
    pub fn start_episode(&self, prompt: &[u32]) -> Result<Episode<'_>> {
        Episode::new(self, prompt)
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
}

/// One robot's (or one simulated environment's) episode.
pub struct Episode<'e> {
    engine: &'e Engine,
    /// The instruction's token ids, in every slow block.
    prompt: Vec<u32>,
    calls: usize,
    rng: SplitMix64,
    siglip: Siglip,
    slow: SlowMemory,
    fast: FastMemory,
    slow_pass: SlowPass,
    /// `None` without a fast path (single-frame, or no adapter).
    fast_pass: Option<FastPass>,
    last_kind: Option<CallKind>,
    /// GPU timestamps for profiled calls, where the device has them.
    timer: Option<StageTimer>,
}

/// A prepared call of either kind.
enum Prepared {
    Slow(SlowCall),
    Fast(FastCall),
}

impl Prepared {
    fn t(&self) -> usize {
        match self {
            Prepared::Slow(c) => c.t,
            Prepared::Fast(c) => c.t,
        }
    }
}

impl<'e> Episode<'e> {
    fn new(engine: &'e Engine, prompt: &[u32]) -> Result<Self> {
        let (model, o) = (&engine.model, &engine.options);
        let (cfg, gpu) = (&model.config, model.gpu());
        check_prompt(cfg, prompt)?;
        let slow = SlowMemory::new(
            gpu,
            cfg,
            o.n_slow,
            budget(o.select, o.ratio.p, o.budget.p),
            budget(o.select, o.ratio.s, o.budget.s),
        )?;
        // Without a fast path (single-frame, or no adapter) the fast memory is
        // never written: one slot keeps the layout without the memory.
        let n_fast = if o.fast_path { o.n_fast } else { 1 };
        let fast = FastMemory::new(gpu, cfg, n_fast, budget(o.select, o.ratio.f, o.budget.f))?;
        let siglip = Siglip::new(model)?;
        let slow_pass = SlowPass::new(model, o, &siglip, &slow)?;
        let fast_pass = match o.fast_path {
            true => Some(FastPass::new(model, o, &siglip, &slow, &fast)?),
            false => None,
        };
        Ok(Episode {
            engine,
            prompt: prompt.to_vec(),
            calls: 0,
            rng: SplitMix64::new(o.seed),
            siglip,
            slow,
            fast,
            slow_pass,
            fast_pass,
            last_kind: None,
            timer: StageTimer::new(gpu, 8)?,
        })
    }

    /// The kind of the next call: slow where `t` is a multiple of `V` (or
    /// the fast path is off), fast otherwise.
    fn next_kind(&self) -> CallKind {
        match self.engine.options.is_slow(self.t()) {
            true => CallKind::Slow,
            false => CallKind::Fast,
        }
    }

    /// The next call, with noise from the episode's seeded generator.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<ActionChunk> {
        let noise = self.draw_noise();
        self.step_with_noise(obs, &noise)
    }

    /// The next call with explicit noise `X₀` `[H, D]` (reproducible runs).
    /// A call with bad inputs is an error and changes nothing.
    pub fn step_with_noise(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<ActionChunk> {
        let start = std::time::Instant::now();
        self.check(obs, noise)?;
        self.write_images(obs)?;
        let (t, kind) = (self.t(), self.next_kind());
        let actions = match kind {
            CallKind::Slow => self.slow_call(t, obs, noise)?,
            CallKind::Fast => self.fast_call(t, obs, noise)?,
        };
        self.keep_prompt(obs);
        let mut chunk = self.finish(t, kind, actions)?;
        chunk.latency = start.elapsed();
        Ok(chunk)
    }

    fn slow_call(&mut self, t: usize, obs: &Observation<'_>, noise: &[f32]) -> Result<Vec<f32>> {
        let model = &self.engine.model;
        let call = self.prepare_slow(t, obs, noise)?;
        submit(model, self.slow_pass.stages(&self.siglip))?;
        self.slow_pass
            .commit(model, &mut self.slow, &mut self.fast, call)
    }

    fn fast_call(&mut self, t: usize, obs: &Observation<'_>, noise: &[f32]) -> Result<Vec<f32>> {
        let model = &self.engine.model;
        let call = self.prepare_fast(t, obs, noise)?;
        let pass = self.fast_pass.as_ref().ok_or_else(fast_path_off)?;
        submit(model, pass.stages(&self.siglip))?;
        pass.commit(model, &mut self.fast, call)
    }

    /// Writes a slow call's inputs (SigLIP's images are written already).
    fn prepare_slow(&self, t: usize, obs: &Observation<'_>, noise: &[f32]) -> Result<SlowCall> {
        let model = &self.engine.model;
        let cams = obs.camera_available;
        let prompt = obs.prompt.unwrap_or(&self.prompt);
        self.slow_pass
            .prepare(model, &self.slow, t, cams, prompt, noise, obs.state)
    }

    /// Writes a fast call's inputs (SigLIP's images are written already).
    fn prepare_fast(&self, t: usize, obs: &Observation<'_>, noise: &[f32]) -> Result<FastCall> {
        let (model, o) = (&self.engine.model, &self.engine.options);
        let pass = self.fast_pass.as_ref().ok_or_else(fast_path_off)?;
        let (slow, fast) = (&self.slow, &self.fast);
        pass.prepare(
            model,
            o,
            slow,
            fast,
            t,
            obs.camera_available,
            noise,
            obs.state,
        )
    }

    /// The call is done (its block is stored): count it, and refuse
    /// non-finite actions rather than hand a robot NaN.
    fn finish(&mut self, t: usize, kind: CallKind, actions: Vec<f32>) -> Result<ActionChunk> {
        self.calls += 1;
        self.last_kind = Some(kind);
        if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
            return Err(EngineError::Numerics(format!(
                "the {kind:?} call at t = {t} produced a non-finite action ({} at index {i})",
                actions[i]
            )));
        }
        Ok(ActionChunk {
            actions,
            kind,
            t,
            latency: std::time::Duration::ZERO,
        })
    }

    fn check(&self, obs: &Observation<'_>, noise: &[f32]) -> Result<()> {
        self.check_observation(obs)?;
        let cfg = &self.engine.model.config;
        if noise.len() != cfg.action_horizon * cfg.action_dim
            || noise.iter().any(|v| !v.is_finite())
        {
            return Err(EngineError::Input(format!(
                "noise must be [{}, {}] finite values",
                cfg.action_horizon, cfg.action_dim
            )));
        }
        Ok(())
    }

    fn check_observation(&self, obs: &Observation<'_>) -> Result<()> {
        let cfg = &self.engine.model.config;
        if obs.camera_available.len() != cfg.cameras {
            return Err(EngineError::Input(format!(
                "{} camera flags, the model has {} cameras",
                obs.camera_available.len(),
                cfg.cameras
            )));
        }
        match &obs.images {
            Images::Model(images) => {
                let side = cfg.vision.image_size;
                let n = cfg.cameras * 3 * side * side;
                if images.len() != n {
                    return Err(EngineError::Input(format!(
                        "images must be [{}, 3, {side}, {side}] ({n} values), got {}",
                        cfg.cameras,
                        images.len()
                    )));
                }
                if let Some(i) = images.iter().position(|v| !v.is_finite()) {
                    return Err(EngineError::Input(format!(
                        "image value {i} is not finite ({})",
                        images[i]
                    )));
                }
            }
            Images::Frames(frames) => check_frames(frames, obs.camera_available)?,
        }
        if let Some(ids) = obs.prompt {
            check_prompt(cfg, ids)?;
        }
        if obs.state.len() != cfg.action_dim {
            return Err(EngineError::Input(format!(
                "state must have {} values, got {}",
                cfg.action_dim,
                obs.state.len()
            )));
        }
        if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Input(format!(
                "state value {i} is not finite ({})",
                obs.state[i]
            )));
        }
        if !obs.camera_available.iter().any(|&c| c) {
            return Err(EngineError::Input("all cameras are unavailable".into()));
        }
        Ok(())
    }

    /// SigLIP's input for the call: model-space images as they are, camera
    /// frames through the GPU resize.
    fn write_images(&mut self, obs: &Observation<'_>) -> Result<()> {
        let model = &self.engine.model;
        match &obs.images {
            Images::Model(images) => self.siglip.set_images(model, images),
            Images::Frames(frames) => self.siglip.set_frames(model, frames),
        }
    }

    /// After a call that succeeded: ids it brought are the episode's from
    /// now on (a fast call's take effect at the next slow call).
    fn keep_prompt(&mut self, obs: &Observation<'_>) {
        if let Some(ids) = obs.prompt {
            ids.clone_into(&mut self.prompt);
        }
    }

    fn draw_noise(&mut self) -> Vec<f32> {
        let cfg = &self.engine.model.config;
        (0..cfg.action_horizon * cfg.action_dim)
            .map(|_| self.rng.normal())
            .collect()
    }

    /// Checks the inputs and writes the next call's, whichever its kind
    /// (batches and profiled calls); nothing changes when the inputs are bad.
    fn prepare(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<Prepared> {
        self.check(obs, noise)?;
        self.write_images(obs)?;
        let t = self.t();
        Ok(match self.next_kind() {
            CallKind::Slow => Prepared::Slow(self.prepare_slow(t, obs, noise)?),
            CallKind::Fast => Prepared::Fast(self.prepare_fast(t, obs, noise)?),
        })
    }

    /// A prepared call's dispatches by stage, in order.
    fn stages(&self, call: &Prepared) -> Result<Vec<(&'static str, Vec<&Dispatch>)>> {
        Ok(match call {
            Prepared::Slow(_) => self.slow_pass.stages(&self.siglip),
            Prepared::Fast(_) => self
                .fast_pass
                .as_ref()
                .ok_or_else(fast_path_off)?
                .stages(&self.siglip),
        })
    }

    /// After the submission of a prepared call.
    fn commit(&mut self, call: Prepared) -> Result<ActionChunk> {
        let model = &self.engine.model;
        let t = call.t();
        let (kind, actions) = match call {
            Prepared::Slow(c) => (
                CallKind::Slow,
                self.slow_pass
                    .commit(model, &mut self.slow, &mut self.fast, c)?,
            ),
            Prepared::Fast(c) => {
                let pass = self.fast_pass.as_ref().ok_or_else(fast_path_off)?;
                (CallKind::Fast, pass.commit(model, &mut self.fast, c)?)
            }
        };
        self.finish(t, kind, actions)
    }

    /// A warm-up call ([`Engine::warm_up`]) of the kind the schedule has
    /// next, on black images and a zero state, each stage submitted on its
    /// own (one step of `bar` each).
    fn warm_call(&mut self, bar: &Progress, kind: &str) -> Result<()> {
        let cfg = &self.engine.model.config;
        let side = cfg.vision.image_size;
        let images = vec![-1.0; cfg.cameras * 3 * side * side];
        let cams = vec![true; cfg.cameras];
        let state = vec![0.0; cfg.action_dim];
        let noise = self.draw_noise();
        let obs = Observation::new(&images, &cams, &state);
        let call = self.prepare(&obs, &noise)?;
        let gpu = self.engine.model.gpu();
        for (name, ds) in self.stages(&call)? {
            bar.set_message(&format!("{kind} call: {name}"));
            run(gpu, &ds)?;
            bar.advance(1);
        }
        // The warm-up's actions are thrown away: non-finite ones (a
        // checkpoint that makes them) are the first real call's error to
        // report, not the load's.
        match self.commit(call) {
            Ok(_) | Err(EngineError::Numerics(_)) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// The frame resize kernels, once each ([`Engine::warm_up`]): the
    /// adapter's variant on a landscape and a portrait frame (rows or
    /// columns first), and the fused kernel, which the separable one falls
    /// back to for frames over one binding. Into this episode's images.
    fn warm_resize(&self, bar: &Progress) -> Result<()> {
        let model = &self.engine.model;
        let (k, gpu) = (&model.kernels, model.gpu());
        let side = model.config.vision.image_size;
        let images = &self.siglip.images;
        let mut resizes = Vec::new();
        for (h, w) in [(3, 4), (4, 3)] {
            resizes.push(Resize::new(k, h, w, side, images, 0)?);
        }
        resizes.push(Resize::with_variant(
            k,
            ResizeVariant::Fused,
            4,
            3,
            side,
            images,
            0,
        )?);
        bar.set_message("frame resize");
        for r in &resizes {
            let plan = r.plan();
            r.write(gpu, &vec![128; plan.height * plan.width * 3])?;
        }
        let all: Vec<&Dispatch> = resizes.iter().flat_map(|r| r.dispatches()).collect();
        run(gpu, &all)?;
        bar.advance(1);
        Ok(())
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
        let start = std::time::Instant::now();
        let call = self.prepare(obs, noise)?;
        let gpu = self.engine.model.gpu();
        let stages = self.stages(&call)?;
        let names: Vec<&'static str> = stages.iter().map(|(n, _)| *n).collect();
        let lists: Vec<Vec<&Dispatch>> = stages.into_iter().map(|(_, d)| d).collect();
        let (times, gpu_clock) = match &self.timer {
            Some(timer) => (timer.run(gpu, &lists)?, true),
            None => {
                let mut times = Vec::new();
                for ds in &lists {
                    let t0 = std::time::Instant::now();
                    run(gpu, ds)?;
                    times.push(t0.elapsed());
                }
                (times, false)
            }
        };
        let mut chunk = self.commit(call)?;
        self.keep_prompt(obs);
        chunk.latency = start.elapsed();
        Ok((
            chunk,
            Profile {
                stages: names.into_iter().zip(times).collect(),
                gpu_clock,
            },
        ))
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
        let gpu = self.engine.model.gpu();
        if !gpu.has_timestamps() {
            return Err(EngineError::Config(
                "timing each dispatch needs timestamp queries, which this device lacks".into(),
            ));
        }
        let start = std::time::Instant::now();
        let call = self.prepare(obs, noise)?;
        let stages = self.stages(&call)?;
        let mut names = Vec::new();
        let mut lists: Vec<Vec<&Dispatch>> = Vec::new();
        for (stage, ds) in stages {
            for d in ds {
                names.push((stage, d.label, d.workgroups()));
                lists.push(vec![d]);
            }
        }
        let timer = StageTimer::new(gpu, lists.len() as u32)?
            .ok_or_else(|| EngineError::Config("no timestamp queries".into()))?;
        let times = timer.run(gpu, &lists)?;
        let mut chunk = self.commit(call)?;
        self.keep_prompt(obs);
        chunk.latency = start.elapsed();
        let times = names
            .into_iter()
            .zip(times)
            .map(|((stage, label, workgroups), time)| DispatchTime {
                stage,
                label,
                workgroups,
                time,
            })
            .collect();
        Ok((chunk, times))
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
        let d = self.engine.model.config.action_dim;
        let state = stats.normalize_state(raw_state, d)?;
        let chunk = self.step(&Observation::new(images, camera_available, &state))?;
        let actions = stats.unnormalize_actions(&chunk.actions, d, raw_state)?;
        Ok(RobotChunk {
            actions,
            dims: stats.action_dims(),
            execute: self.engine.options.e,
            chunk,
        })
    }

    /// Starts the episode over: empty memories, t = 0, the noise generator
    /// reseeded. The recorded passes stay.
    pub fn reset(&mut self) {
        self.slow.blocks.clear();
        self.fast.blocks.clear();
        self.calls = 0;
        self.last_kind = None;
        self.rng = SplitMix64::new(self.engine.options.seed);
    }

    /// Environment step of the next call.
    pub fn t(&self) -> usize {
        self.calls * self.engine.options.e
    }

    /// The last call's read views as (block age, slot), ages counted after
    /// the call's own block is stored (current block age 0; SPEC §9): views
    /// of the consumers that ran in the last call (`p`, `s` for a slow call,
    /// `f` for a fast one), empty for the others.
    pub fn last_views(&self) -> Result<[Vec<(usize, usize)>; 3]> {
        let gpu = self.engine.model.gpu();
        Ok(match self.last_kind {
            Some(CallKind::Slow) => {
                let [p, s] = self.slow.read_views(gpu)?;
                [p, s, Vec::new()]
            }
            Some(CallKind::Fast) => [Vec::new(), Vec::new(), self.fast.read_view(gpu)?],
            None => [Vec::new(), Vec::new(), Vec::new()],
        })
    }

    /// Keeps every consumer's scores (the attention statistics `ā`, the
    /// score EMA) in every call from now on, even where no later read uses
    /// them — full-kv and single-frame, where by default
    /// they are not computed (only selection reads them; SPEC §3, §4).
    /// Traces (SPEC §9) and tests that report scores turn this on before
    /// the first call; the actions and views are the same either way.
    pub fn keep_scores(&mut self, on: bool) {
        self.slow_pass.keep_scores(on);
        if let Some(f) = &self.fast_pass {
            f.keep_scores(on);
        }
    }

    /// Scores after the last call by block age (newest first): `p`, `s` over
    /// the slow memory and `f` over the fast FIFO, each `[L][P]` per block.
    /// Where no read uses a consumer's scores they are not kept unless
    /// [`Episode::keep_scores`] asked for them.
    pub fn scores_by_age(&self) -> Result<[Vec<Vec<Vec<f32>>>; 3]> {
        let gpu = self.engine.model.gpu();
        let [p, s] = self.slow.read_scores(gpu)?;
        Ok([p, s, self.fast.read_scores(gpu)?])
    }

    /// GPU bytes by component: the engine's weights, this episode's slow
    /// memory (K/V and slot validity), fast memory, scores (p, s, f), and
    /// scratch (SigLIP's, the passes' blocks' buffers and the read views).
    /// Uniform blocks of the recorded dispatches (tens of bytes each) are
    /// not counted.
    pub fn memory(&self) -> MemoryReport {
        let (slow_kv, slow_views, slow_scores) = self.slow.bytes();
        let (fast_kv, fast_views, fast_scores) = self.fast.bytes();
        let passes = self.slow_pass.bytes() + self.fast_pass.as_ref().map_or(0, FastPass::bytes);
        MemoryReport {
            weights: self.engine.model.weights.bytes(),
            slow_memory: slow_kv,
            fast_memory: fast_kv,
            scores: slow_scores + fast_scores,
            scratch: self.siglip.bytes() + passes + slow_views + fast_views,
        }
    }

    /// Dispatches recorded for this episode (SigLIP and both passes).
    pub fn recorded_dispatches(&self) -> usize {
        self.siglip.pass().len()
            + self.slow_pass.recorded()
            + self.fast_pass.as_ref().map_or(0, FastPass::recorded)
    }

    /// The kernels one slow and one fast call submit, by stage: each stage's
    /// name with its dispatches' labels in order (the fast call's `None`
    /// without a fast path).
    #[allow(clippy::type_complexity)]
    pub fn call_kernels(
        &self,
    ) -> (
        Vec<(&'static str, Vec<&'static str>)>,
        Option<Vec<(&'static str, Vec<&'static str>)>>,
    ) {
        let labels = |stages: Vec<(&'static str, Vec<&Dispatch>)>| {
            stages
                .into_iter()
                .map(|(name, ds)| (name, ds.iter().map(|d| d.label).collect()))
                .collect()
        };
        (
            labels(self.slow_pass.stages(&self.siglip)),
            self.fast_pass
                .as_ref()
                .map(|f| labels(f.stages(&self.siglip))),
        )
    }

    /// Dispatches one slow and one fast call submit (0 without a fast path).
    pub fn dispatches_per_call(&self) -> (usize, usize) {
        let count = |stages: Vec<(&str, Vec<&Dispatch>)>| {
            stages.iter().map(|(_, d)| d.len()).sum::<usize>()
        };
        let slow = count(self.slow_pass.stages(&self.siglip));
        let fast = self
            .fast_pass
            .as_ref()
            .map_or(0, |f| count(f.stages(&self.siglip)));
        (slow, fast)
    }
}

/// Instruction ids fit the slots and the vocabulary.
fn check_prompt(cfg: &ModelConfig, ids: &[u32]) -> Result<()> {
    if ids.is_empty() {
        return Err(EngineError::Input("the prompt is empty".into()));
    }
    if ids.len() > cfg.instruction_slots {
        return Err(EngineError::Input(format!(
            "{} prompt tokens do not fit {} instruction slots",
            ids.len(),
            cfg.instruction_slots
        )));
    }
    Ok(d2vla_kernels::embed::check_ids(ids, cfg.vlm.vocab)?)
}

/// One frame per camera; an absent frame only for an unavailable camera;
/// every other frame uint8 HWC RGB of 1 ..= [`MAX_FRAME_SIDE`] per side.
fn check_frames(frames: &[Frame<'_>], camera_available: &[bool]) -> Result<()> {
    if frames.len() != camera_available.len() {
        return Err(EngineError::Input(format!(
            "{} frames for {} cameras",
            frames.len(),
            camera_available.len()
        )));
    }
    for (c, (f, &available)) in frames.iter().zip(camera_available).enumerate() {
        if f.is_absent() {
            if available {
                return Err(EngineError::Input(format!(
                    "camera {c} is available but has no frame"
                )));
            }
            continue;
        }
        if f.height == 0 || f.width == 0 || f.height > MAX_FRAME_SIDE || f.width > MAX_FRAME_SIDE {
            return Err(EngineError::Input(format!(
                "camera {c}: a {}×{} frame (each side must be 1 ..= {MAX_FRAME_SIDE})",
                f.height, f.width
            )));
        }
        let want = f.height * f.width * 3;
        if f.data.len() != want {
            return Err(EngineError::Input(format!(
                "camera {c}: {} bytes for a {}×{} RGB frame (HWC uint8: {want} bytes)",
                f.data.len(),
                f.height,
                f.width
            )));
        }
    }
    Ok(())
}

/// Submits a call's stages as one submission and waits.
fn submit(model: &Model, stages: Vec<(&'static str, Vec<&Dispatch>)>) -> Result<()> {
    let all: Vec<&Dispatch> = stages.into_iter().flat_map(|(_, d)| d).collect();
    Ok(run(model.gpu(), &all)?)
}

/// An invariant, not an input: a fast call is scheduled only with a fast path.
fn fast_path_off() -> EngineError {
    EngineError::Internal("a fast call was scheduled without a fast path".into())
}

impl Engine {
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
    /// is not drawn from) or draw it from its generator (`None`).
    pub fn step_batch_with_noise(
        &self,
        episodes: &mut [&mut Episode<'_>],
        obs: &[Observation<'_>],
        noise: &[Option<&[f32]>],
    ) -> Result<Vec<ActionChunk>> {
        if episodes.len() != obs.len() || noise.len() != obs.len() {
            return Err(EngineError::Input(format!(
                "{} episodes, {} observations and {} noises",
                episodes.len(),
                obs.len(),
                noise.len()
            )));
        }
        let cfg = &self.model.config;
        let n = cfg.action_horizon * cfg.action_dim;
        for (i, x) in noise.iter().enumerate() {
            if let Some(x) = x {
                if x.len() != n || x.iter().any(|v| !v.is_finite()) {
                    return Err(EngineError::Input(format!(
                        "episode {i}: noise must be [{}, {}] finite values",
                        cfg.action_horizon, cfg.action_dim
                    )));
                }
            }
        }
        for (i, (ep, o)) in episodes.iter().zip(obs).enumerate() {
            if !std::ptr::eq(ep.engine, self) {
                return Err(EngineError::Input(format!(
                    "episode {i} belongs to another engine"
                )));
            }
            ep.check_observation(o)
                .map_err(|e| EngineError::Input(format!("episode {i}: {e}")))?;
        }
        let start = std::time::Instant::now();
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
        let mut all: Vec<&Dispatch> = Vec::new();
        for (ep, c) in episodes.iter().zip(&calls) {
            all.extend(ep.stages(c)?.into_iter().flat_map(|(_, d)| d));
        }
        run(self.model.gpu(), &all)?;
        let mut out: Vec<ActionChunk> = episodes
            .iter_mut()
            .zip(calls)
            .zip(obs)
            .map(|((ep, c), o)| {
                let chunk = ep.commit(c)?;
                ep.keep_prompt(o);
                Ok(chunk)
            })
            .collect::<Result<_>>()?;
        for c in &mut out {
            c.latency = start.elapsed();
        }
        Ok(out)
    }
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

/// A call's actions in robot units.
#[derive(Clone, Debug)]
pub struct RobotChunk {
    /// `[H, dims]`, unnormalized.
    pub actions: Vec<f32>,
    pub dims: usize,
    /// `E`: how many of the `H` actions to execute before the next call.
    pub execute: usize,
    /// The model-space chunk (kind, t, latency).
    pub chunk: ActionChunk,
}

impl RobotChunk {
    /// The first `E` actions, `[E, dims]`.
    pub fn execute(&self) -> &[f32] {
        &self.actions[..(self.execute * self.dims).min(self.actions.len())]
    }
}

/// GPU memory by component, in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryReport {
    pub weights: u64,
    pub slow_memory: u64,
    pub fast_memory: u64,
    pub scores: u64,
    pub scratch: u64,
}

impl MemoryReport {
    pub fn total(&self) -> u64 {
        self.weights + self.slow_memory + self.fast_memory + self.scores + self.scratch
    }
}

impl std::fmt::Debug for Episode<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Episode")
            .field("t", &self.t())
            .field("prompt_len", &self.prompt.len())
            .field("slow_slots", self.slow.blocks.order())
            .field("fast_slots", self.fast.blocks.order())
            .finish()
    }
}
