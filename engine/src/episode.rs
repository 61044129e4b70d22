//! An episode: the schedule and the memories, the last of the three files a
//! call goes through (`call.rs` inputs → `engine.rs` the step over the batch
//! → `episode.rs`), read beside `reference/episode.rs`. An [`Episode`] owns
//! its memories (`memory.rs`: the slow memory and the fast FIFO, each
//! with its consumers' scores and read views), SigLIP, the two passes
//! recorded over them when it starts (`slow_pass.rs`,
//! `fast_pass.rs`) and the readout its calls come back through
//! (`readout.rs`).
//!
//! For the engine's step (`engine.rs`) an episode prepares a call
//! (the schedule picks the kind: slow where `t` is a multiple of `V`; the
//! images and the pass's inputs are written), gives its stages and readout
//! copies, and commits it (the new block joins its memory, the views and
//! actions come from the readout).

use d2vla_kernels::resize::{Resize, ResizeVariant};
use d2vla_kernels::{run, Dispatch, StageTimer};

use crate::call::{check_prompt, ActionChunk, CallKind, Images, Observation};
use crate::error::{EngineError, Result};
use crate::fast_pass::{FastCall, FastPass};
use crate::layout::SplitMix64;
use crate::memory::{budget, FastMemory, SlowMemory};
use crate::model::siglip::Siglip;
use crate::model::Model;
use crate::options::Resolved;
use crate::progress::Progress;
use crate::readout::{Readout, Words};
use crate::slow_pass::{SlowCall, SlowPass};

/// One robot's (or one simulated environment's) episode.
pub struct Episode<'e> {
    /// The engine's model and options.
    model: &'e Model,
    options: &'e Resolved,
    /// The instruction's token ids, in every slow block.
    prompt: Vec<u32>,
    calls: usize,
    /// The last call's `t` and the last slow call's (`t_s`), SPEC §5.
    t: usize,
    t_s: usize,
    rng: SplitMix64,
    siglip: Siglip,
    slow: SlowMemory,
    fast: FastMemory,
    slow_pass: SlowPass,
    /// `None` without a fast path (single-frame, or no adapter).
    fast_pass: Option<FastPass>,
    /// The last call's read views `[p, s, f]` (see [`Episode::last_views`]).
    views: [Vec<(usize, usize)>; 3],
    /// GPU timestamps for profiled calls, where the device has them.
    timer: Option<StageTimer>,
    /// The one staging buffer each call's actions and views come back in.
    readout: Readout,
}

/// A prepared call of either kind.
pub(crate) enum Prepared {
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

    fn kind(&self) -> CallKind {
        match self {
            Prepared::Slow(_) => CallKind::Slow,
            Prepared::Fast(_) => CallKind::Fast,
        }
    }
}

/// A solve's Euler state and the rows before its actions, for the readout.
fn solved(s: &crate::model::expert::ExpertSolve) -> (&d2vla_kernels::Tensor, usize) {
    (&s.x, s.junk)
}

impl<'e> Episode<'e> {
    pub(crate) fn new(model: &'e Model, o: &'e Resolved, prompt: &[u32]) -> Result<Self> {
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
        let readout = Readout::new(
            gpu,
            (solved(slow_pass.solve()), [&slow.p.view, &slow.s.view]),
            fast_pass
                .as_ref()
                .map(|f| (solved(f.solve()), &fast.f.view)),
        )?;
        Ok(Episode {
            model,
            options: o,
            prompt: prompt.to_vec(),
            calls: 0,
            t: 0,
            t_s: 0,
            rng: SplitMix64::new(o.seed),
            siglip,
            slow,
            fast,
            slow_pass,
            fast_pass,
            views: Default::default(),
            timer: StageTimer::new(gpu, 8)?,
            readout,
        })
    }

    /// The next call's `t` (0 for the first, else the last call's plus
    /// `executed`, default `E`) and kind: slow for the episode's first call,
    /// where `t − t_s ≥ V` or the fast path is off; fast otherwise (SPEC §5;
    /// with every `executed = E`, slow where `t` is a multiple of `V`).
    fn next_call(&self, executed: Option<usize>) -> (usize, CallKind) {
        if self.calls == 0 {
            return (0, CallKind::Slow);
        }
        let t = self.t + executed.unwrap_or(self.options.e);
        match !self.options.fast_path || t - self.t_s >= self.options.v {
            true => (t, CallKind::Slow),
            false => (t, CallKind::Fast),
        }
    }

    /// Starts the episode over: empty memories, t = 0, the noise generator
    /// reseeded. The recorded passes stay.
    pub fn reset(&mut self) {
        self.slow.blocks.clear();
        self.fast.blocks.clear();
        self.calls = 0;
        (self.t, self.t_s) = (0, 0);
        self.views = Default::default();
        self.rng = SplitMix64::new(self.options.seed);
    }

    /// Environment step of the next call, if it comes `E` steps after the
    /// last (a call's `executed` moves it).
    pub fn t(&self) -> usize {
        self.next_call(None).0
    }

    /// The last call's read views as (block age, slot), ages counted after
    /// the call's own block is stored (current block age 0; SPEC §9): views
    /// of the consumers that ran in the last call (`p`, `s` for a slow call,
    /// `f` for a fast one), empty for the others. They came back with the
    /// call's actions; nothing is read from the GPU here.
    pub fn last_views(&self) -> Result<[Vec<(usize, usize)>; 3]> {
        Ok(self.views.clone())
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
        let gpu = self.model.gpu();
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
            weights: self.model.weights.bytes(),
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
            labels(self.slow_pass.stages(&self.siglip, false)),
            self.fast_pass
                .as_ref()
                .map(|f| labels(f.stages(&self.siglip, false))),
        )
    }

    /// Dispatches one slow and one fast call submit (0 without a fast path).
    pub fn dispatches_per_call(&self) -> (usize, usize) {
        let count = |stages: Vec<(&str, Vec<&Dispatch>)>| {
            stages.iter().map(|(_, d)| d.len()).sum::<usize>()
        };
        let slow = count(self.slow_pass.stages(&self.siglip, false));
        let fast = self
            .fast_pass
            .as_ref()
            .map_or(0, |f| count(f.stages(&self.siglip, false)));
        (slow, fast)
    }
}

/// The episode's side of a call (the engine's step): prepare, stages,
/// readout, commit.
impl<'e> Episode<'e> {
    /// The model the episode runs on (its engine's).
    pub(crate) fn model(&self) -> &'e Model {
        self.model
    }

    pub(crate) fn options(&self) -> &'e Resolved {
        self.options
    }

    pub(crate) fn draw_noise(&mut self) -> Vec<f32> {
        let cfg = &self.model.config;
        (0..cfg.action_horizon * cfg.action_dim)
            .map(|_| self.rng.normal())
            .collect()
    }

    /// Writes the next call's inputs, whichever its kind (checked already:
    /// [`crate::call::check`]): SigLIP's images, then the pass's.
    pub(crate) fn prepare(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<Prepared> {
        let model = &self.model;
        match &obs.images {
            Images::Model(images) => self.siglip.set_images(model, images)?,
            Images::Frames(frames) => self.siglip.set_frames(model, frames)?,
        }
        let ((t, kind), o) = (self.next_call(obs.executed), &self.options);
        let cams = obs.camera_available;
        Ok(match kind {
            CallKind::Slow => {
                let prompt = obs.prompt.unwrap_or(&self.prompt);
                Prepared::Slow(self.slow_pass.prepare(
                    model,
                    &self.slow,
                    t,
                    cams,
                    prompt,
                    noise,
                    obs.state,
                    obs.rtc.as_ref(),
                )?)
            }
            CallKind::Fast => {
                let pass = self.fast_pass.as_ref().ok_or_else(fast_path_off)?;
                let (slow, fast) = (&self.slow, &self.fast);
                let t = (t, self.t_s);
                let rtc = obs.rtc.as_ref();
                Prepared::Fast(pass.prepare(model, o, slow, fast, t, cams, noise, obs.state, rtc)?)
            }
        })
    }

    /// A prepared call's dispatches by stage, in order.
    pub(crate) fn stages(&self, call: &Prepared) -> Result<Vec<(&'static str, Vec<&Dispatch>)>> {
        Ok(match call {
            Prepared::Slow(c) => self.slow_pass.stages(&self.siglip, c.guided),
            Prepared::Fast(c) => self
                .fast_pass
                .as_ref()
                .ok_or_else(fast_path_off)?
                .stages(&self.siglip, c.guided),
        })
    }

    /// Copies what the call brings back into the readout, after its stages.
    pub(crate) fn encode_readout(
        &self,
        enc: &mut wgpu::CommandEncoder,
        call: &Prepared,
    ) -> Result<()> {
        self.readout.encode(enc, call.kind())
    }

    pub(crate) fn map_readout(
        &self,
    ) -> std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>> {
        self.readout.map()
    }

    pub(crate) fn read_readout(
        &self,
        mapped: std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>,
    ) -> Result<Words> {
        self.readout.read(mapped)
    }

    /// After the submission: the call's block joins its memory (a slow call
    /// clears the fast FIFO), the views come from the readout, ids the call
    /// brought are the episode's from now on (a fast call's take effect at
    /// the next slow call), the call counts; non-finite actions are refused
    /// rather than handed to a robot.
    pub(crate) fn commit(
        &mut self,
        call: Prepared,
        obs: &Observation<'_>,
        words: &Words,
    ) -> Result<ActionChunk> {
        let (t, kind) = (call.t(), call.kind());
        match call {
            Prepared::Slow(c) => self.slow_pass.commit(&mut self.slow, &mut self.fast, c),
            Prepared::Fast(c) => {
                let pass = self.fast_pass.as_ref().ok_or_else(fast_path_off)?;
                pass.commit(&mut self.fast, c);
            }
        }
        let views = self.readout.views(words, kind)?;
        self.views = match (kind, views.as_slice()) {
            (CallKind::Slow, [p, s]) => [
                self.slow.blocks.view(p.0, p.1)?,
                self.slow.blocks.view(s.0, s.1)?,
                Vec::new(),
            ],
            (CallKind::Fast, [f]) => [Vec::new(), Vec::new(), self.fast.blocks.view(f.0, f.1)?],
            _ => {
                return Err(EngineError::Internal(
                    "a call's readout lacks its views".into(),
                ))
            }
        };
        let actions = self.readout.actions(words, kind)?;
        if let Some(ids) = obs.prompt {
            ids.clone_into(&mut self.prompt);
        }
        self.calls += 1;
        self.t = t;
        if kind == CallKind::Slow {
            self.t_s = t;
        }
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

    pub(crate) fn timer(&self) -> Option<&StageTimer> {
        self.timer.as_ref()
    }

    /// Stages of a slow and of a fast call (0 without a fast path).
    pub(crate) fn stage_counts(&self) -> (u64, u64) {
        let slow = self.slow_pass.stages(&self.siglip, false).len() as u64;
        let fast = self
            .fast_pass
            .as_ref()
            .map_or(0, |f| f.stages(&self.siglip, false).len() as u64);
        (slow, fast)
    }

    /// The frame resize kernels, once each ([`Engine::warm_up`]): the
    /// adapter's variant on a landscape and a portrait frame (rows or
    /// columns first), and the fused kernel, which the separable one falls
    /// back to for frames over one binding. Into this episode's images.
    pub(crate) fn warm_resize(&self, bar: &Progress) -> Result<()> {
        let model = &self.model;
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
}

/// An invariant, not an input: a fast call is scheduled only with a fast path.
fn fast_path_off() -> EngineError {
    EngineError::Internal("a fast call was scheduled without a fast path".into())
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
