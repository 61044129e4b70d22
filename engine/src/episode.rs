//! The engine and its episodes (SPEC §3–§5): GPU-resident memories, the slow
//! and fast passes recorded once, and the per-call step.
//!
//! An [`Episode`] owns its memories — the slow memory (a ring of `N_slow`
//! complete blocks), the fast FIFO (`N_fast` refined blocks), each with slot
//! validity and the scores of its consumers (`p`, `s` on the slow memory, `f`
//! on the fast one) — and the passes recorded over them when it starts: one
//! slow pass per slow slot a new block can go into, one fast pass per
//! (anchor slot, FIFO slot). Eviction, insertion, zero-init and clearing move
//! ring indices on the host and rewrite the small `blocks` word lists the
//! selection and score kernels read; stored blocks are never copied or
//! recomputed. A call writes its inputs, submits one pass and reads back the
//! `[H, D]` actions.
//!
//! Slow pass: SigLIP → zero the new slot's p/s scores → Read(p) → VLM prefill
//! into the new slot → p-score EMA (view entries and the new block) →
//! Read(s) ⊕ new block → Euler solve → s-score EMA. The host clears the fast
//! FIFO. Fast pass: SigLIP → zero the new FIFO slot's f scores → adapter
//! (complete newest slow block → FIFO slot) → Read(f) ⊕ refined block →
//! Euler solve → f-score EMA.

use std::collections::VecDeque;

use d2vla_kernels::score::{self, Scale};
use d2vla_kernels::select::{self, BlockShape, Budget, ViewBuffers, ViewSpec};
use d2vla_kernels::{run, DType, Dispatch, Gpu, Readback, StageTimer, Tensor};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::layout::SplitMix64;
use crate::model::adapter::Adapter;
use crate::model::expert::ExpertSolve;
use crate::model::prefill::Prefill;
use crate::model::siglip::Siglip;
use crate::model::{KvRing, Model, ModelOptions, WeightSource};
use crate::options::{EngineOptions, Resolved};

/// Which branch served a call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CallKind {
    Slow,
    Fast,
}

/// One call's inputs, in model space: images `[C, 3, side, side]` in
/// [-1, 1], a flag per camera, and the normalized state padded to `D`.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub images: &'a [f32],
    pub camera_available: &'a [bool],
    pub state: &'a [f32],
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
/// ```no_run
/// use d2vla_engine::{Checkpoint, Engine, EngineOptions, Observation};
/// use d2vla_engine::kernels::Gpu;
/// use d2vla_engine::model::ModelOptions;
///
/// # fn main() -> d2vla_engine::Result<()> {
/// let gpu = Gpu::new()?;                                   // or Gpu::from_device(device, queue)
/// let ckpt = Checkpoint::open("tiny.safetensors", None)?;  // Some("pi05") for an openpi checkpoint
/// let engine = Engine::load(&gpu, &ckpt, &EngineOptions::default(), ModelOptions::default())?;
/// let mut episode = engine.start_episode(&[2, 17, 301])?;  // the instruction's token ids
/// let cfg = engine.config();
/// let side = cfg.vision.image_size;
/// let images = vec![0.0f32; cfg.cameras * 3 * side * side]; // [C, 3, side, side] in [-1, 1]
/// let state = vec![0.0f32; cfg.action_dim];                 // normalized, padded to D
/// let chunk = episode.step(&Observation { images: &images, camera_available: &[true, true, true], state: &state })?;
/// println!("t = {} ({:?}): {} actions in {:?}", chunk.t, chunk.kind, chunk.actions.len() / cfg.action_dim, chunk.latency);
/// # Ok(()) }
/// ```
pub struct Engine {
    pub model: Model,
    pub options: Resolved,
}

impl Engine {
    /// Uploads the weights and checks the options against the model.
    pub fn load(
        gpu: &Gpu,
        src: &dyn WeightSource,
        options: &EngineOptions,
        model_options: ModelOptions,
    ) -> Result<Self> {
        let resolved = options.resolve(src.config())?;
        let model = Model::load(gpu, src, model_options)?;
        Ok(Engine {
            model,
            options: resolved,
        })
    }

    /// Builds an episode's memories and records its passes.
    pub fn start_episode(&self, prompt: &[u32]) -> Result<Episode<'_>> {
        Episode::new(self, prompt)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.model.config
    }
}

/// A memory (slow ring or fast FIFO): ring, slot validity, its consumers'
/// scores, and which slots hold blocks, oldest first.
struct Memory {
    ring: KvRing,
    validity: Tensor,
    order: VecDeque<usize>,
    valid_host: Vec<Vec<bool>>,
}

impl Memory {
    fn new(gpu: &Gpu, cfg: &ModelConfig, slots: usize) -> Result<Self> {
        Ok(Memory {
            ring: KvRing::new(gpu, cfg, slots)?,
            validity: Tensor::zeros(gpu, &[slots, cfg.block_len()], DType::U32)?,
            order: VecDeque::new(),
            valid_host: vec![vec![false; cfg.block_len()]; slots],
        })
    }
    /// Keeps at most `keep` newest blocks and returns a free slot.
    fn make_room(&mut self, keep: usize) -> usize {
        while self.order.len() > keep {
            self.order.pop_front();
        }
        (0..self.ring.slots)
            .find(|s| !self.order.contains(s))
            .expect("a ring keeps a free slot")
    }
    fn history(&self) -> Vec<usize> {
        self.order.iter().copied().collect()
    }
}

struct Consumer {
    spec: ViewSpec,
    bufs: ViewBuffers,
    /// Kept staging buffers, so reading a view back (traces, the demo, the
    /// bench) creates nothing per call.
    entries_rb: Readback,
    count_rb: Readback,
}

impl Consumer {
    fn new(
        gpu: &Gpu,
        cfg: &ModelConfig,
        ring: usize,
        current: bool,
        ratio: f64,
        tokens: Option<usize>,
    ) -> Result<Self> {
        let block = BlockShape {
            cameras: cfg.cameras,
            tokens: cfg.tokens_per_camera(),
            instruction_slots: cfg.instruction_slots,
        };
        let spec = ViewSpec::new(
            block,
            cfg.vlm.depth,
            ring,
            ring - 1,
            current,
            Budget { ratio, tokens },
        )?;
        let bufs = ViewBuffers::new(gpu, &spec)?;
        let (entries_rb, count_rb) = (
            Readback::new(gpu, &bufs.entries)?,
            Readback::new(gpu, &bufs.count)?,
        );
        Ok(Consumer {
            spec,
            bufs,
            entries_rb,
            count_rb,
        })
    }
    fn capacity(&self) -> usize {
        self.spec.max_len()
    }
}

/// One robot's (or one simulated environment's) episode.
pub struct Episode<'e> {
    engine: &'e Engine,
    prompt: Vec<u32>,
    calls: usize,
    rng: SplitMix64,
    slow: Memory,
    fast: Memory,
    scores_p: Tensor,
    scores_s: Tensor,
    scores_f: Tensor,
    /// Kept staging buffers for reading the scores back (traces).
    scores_rb: [Readback; 3],
    p: Consumer,
    s: Consumer,
    f: Consumer,
    prefill_scale: Tensor,
    siglip: Siglip,
    prefills: Vec<Prefill>,
    solve_s: ExpertSolve,
    solve_f: Option<ExpertSolve>,
    /// `adapters[anchor][out]`.
    adapters: Vec<Vec<Adapter>>,
    /// Recorded tails of the passes (after SigLIP and the block itself).
    slow_tail: Vec<Dispatch>,
    fast_tail: Vec<Dispatch>,
    slow_head: Vec<Vec<Dispatch>>,
    fast_head: Vec<Dispatch>,
    last_kind: Option<CallKind>,
    /// GPU timestamps for profiled calls, where the device has them.
    timer: Option<StageTimer>,
}

impl<'e> Episode<'e> {
    fn new(engine: &'e Engine, prompt: &[u32]) -> Result<Self> {
        let model = &engine.model;
        let cfg = &model.config;
        let o = &engine.options;
        let gpu = model.gpu();
        let k = &model.kernels;
        if prompt.is_empty() {
            return Err(EngineError::Input("the prompt is empty".into()));
        }
        if prompt.len() > cfg.instruction_slots {
            return Err(EngineError::Input(format!(
                "{} prompt tokens do not fit {} instruction slots",
                prompt.len(),
                cfg.instruction_slots
            )));
        }
        d2vla_kernels::embed::check_ids(prompt, cfg.vlm.vocab)?;
        let (l, p) = (cfg.vlm.depth, cfg.block_len());
        let slow = Memory::new(gpu, cfg, o.n_slow)?;
        // Without a fast path (single-frame, or no adapter) the fast memory is
        // never written: one slot keeps the layout without the memory.
        let n_fast = if o.fast_path { o.n_fast } else { 1 };
        let fast = Memory::new(gpu, cfg, n_fast)?;
        let scores_p = Tensor::zeros(gpu, &[o.n_slow, l, p], DType::F32)?;
        let scores_s = Tensor::zeros(gpu, &[o.n_slow, l, p], DType::F32)?;
        let scores_f = Tensor::zeros(gpu, &[n_fast, l, p], DType::F32)?;
        let ratio = |r: f64| if o.select { r } else { 1.0 };
        let cp = Consumer::new(gpu, cfg, o.n_slow, false, ratio(o.ratio.p), o.budget.p)?;
        let cs = Consumer::new(gpu, cfg, o.n_slow, true, ratio(o.ratio.s), o.budget.s)?;
        let cf = Consumer::new(gpu, cfg, n_fast, true, ratio(o.ratio.f), o.budget.f)?;
        let prefill_scale = Tensor::zeros(gpu, &[1], DType::F32)?;
        let scores_rb = [
            Readback::new(gpu, &scores_p)?,
            Readback::new(gpu, &scores_s)?,
            Readback::new(gpu, &scores_f)?,
        ];

        let siglip = Siglip::new(model)?;
        // One prefill recorded per slow slot, all sharing the first one's buffers.
        let first = Prefill::new(
            model,
            &slow.ring,
            0,
            &cp.bufs.entries,
            &cp.bufs.count,
            cp.capacity(),
            Some(&siglip.tokens),
        )?;
        let mut prefills = Vec::with_capacity(o.n_slow);
        for slot in 1..o.n_slow {
            prefills.push(Prefill::sharing(
                &first,
                model,
                &slow.ring,
                slot,
                &cp.bufs.entries,
                &cp.bufs.count,
                Some(&siglip.tokens),
            )?);
        }
        prefills.insert(0, first);
        let solve_s = ExpertSolve::new(
            model,
            &slow.ring,
            &cs.bufs.entries,
            &cs.bufs.count,
            cs.capacity(),
            o.steps,
        )?;
        let expert_scale = score::mean_scale(cfg.expert.heads, cfg.suffix_len(), o.steps)?;
        let rho = o.rho;

        let mut slow_head = Vec::new();
        for _ in 0..o.n_slow {
            slow_head.push(vec![
                score::zero_block(k, &scores_p, &cp.bufs.blocks, 1)?,
                score::zero_block(k, &scores_s, &cs.bufs.blocks, 1)?,
                select::select(
                    k,
                    &cp.spec,
                    &scores_p,
                    &slow.validity,
                    &cp.bufs.blocks,
                    &cp.bufs.entries,
                    &cp.bufs.count,
                )?,
            ]);
        }
        // The tail reads the prefill's a_sum, which differs per slot: record per slot.
        let mut slow_tail = Vec::new();
        let mut slow_tails: Vec<Vec<Dispatch>> = Vec::new();
        for pre in &prefills {
            let sc = Scale::Tensor {
                values: &prefill_scale,
                index: 0,
            };
            slow_tails.push(vec![
                score::ema(
                    k,
                    &scores_p,
                    &pre.a_sum,
                    &cp.bufs.entries,
                    &cp.bufs.count,
                    rho,
                    sc,
                )?,
                score::ema_block(
                    k,
                    &scores_p,
                    &pre.a_sum,
                    pre.view_capacity,
                    &slow.validity,
                    &cp.bufs.blocks,
                    1,
                    rho,
                    sc,
                )?,
            ]);
        }
        slow_tail.push(select::select(
            k,
            &cs.spec,
            &scores_s,
            &slow.validity,
            &cs.bufs.blocks,
            &cs.bufs.entries,
            &cs.bufs.count,
        )?);
        let s_ema = score::ema(
            k,
            &scores_s,
            &solve_s.a_sum,
            &cs.bufs.entries,
            &cs.bufs.count,
            rho,
            Scale::Fixed(expert_scale),
        )?;
        // Per-slot p updates go in slow_head (after the prefill runs, see step()).
        for (head, tail) in slow_head.iter_mut().zip(slow_tails) {
            head.extend(tail);
        }

        let (mut solve_f, mut adapters, mut fast_head, mut fast_tail) =
            (None, Vec::new(), Vec::new(), Vec::new());
        if o.fast_path {
            let sf = ExpertSolve::new(
                model,
                &fast.ring,
                &cf.bufs.entries,
                &cf.bufs.count,
                cf.capacity(),
                o.steps,
            )?;
            // One adapter recorded per (anchor, FIFO slot), all sharing the first one's buffers.
            let first = Adapter::new(model, &siglip.tokens, &slow.ring, 0, &fast.ring, 0)?;
            for a in 0..o.n_slow {
                let mut row = Vec::with_capacity(o.n_fast);
                for out in 0..o.n_fast {
                    if (a, out) != (0, 0) {
                        row.push(Adapter::sharing(
                            &first,
                            model,
                            &siglip.tokens,
                            &slow.ring,
                            a,
                            &fast.ring,
                            out,
                        )?);
                    }
                }
                adapters.push(row);
            }
            adapters[0].insert(0, first);
            fast_head.push(score::zero_block(k, &scores_f, &cf.bufs.blocks, 1)?);
            fast_tail.push(select::select(
                k,
                &cf.spec,
                &scores_f,
                &fast.validity,
                &cf.bufs.blocks,
                &cf.bufs.entries,
                &cf.bufs.count,
            )?);
            fast_tail.push(score::ema(
                k,
                &scores_f,
                &sf.a_sum,
                &cf.bufs.entries,
                &cf.bufs.count,
                rho,
                Scale::Fixed(expert_scale),
            )?);
            solve_f = Some(sf);
        }
        let mut ep = Episode {
            engine,
            prompt: prompt.to_vec(),
            calls: 0,
            rng: SplitMix64::new(o.seed),
            slow,
            fast,
            scores_p,
            scores_s,
            scores_f,
            scores_rb,
            p: cp,
            s: cs,
            f: cf,
            prefill_scale,
            siglip,
            prefills,
            solve_s,
            solve_f,
            adapters,
            slow_tail,
            fast_tail,
            slow_head,
            fast_head,
            last_kind: None,
            timer: StageTimer::new(gpu, 8)?,
        };
        ep.slow_tail.push(s_ema);
        Ok(ep)
    }

    fn check(&self, obs: &Observation<'_>) -> Result<()> {
        let cfg = &self.engine.model.config;
        if obs.camera_available.len() != cfg.cameras {
            return Err(EngineError::Input(format!(
                "{} camera flags, the model has {} cameras",
                obs.camera_available.len(),
                cfg.cameras
            )));
        }
        let side = cfg.vision.image_size;
        let n = cfg.cameras * 3 * side * side;
        if obs.images.len() != n {
            return Err(EngineError::Input(format!(
                "images must be [{}, 3, {side}, {side}] ({n} values), got {}",
                cfg.cameras,
                obs.images.len()
            )));
        }
        if let Some(i) = obs.images.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Input(format!(
                "image value {i} is not finite ({})",
                obs.images[i]
            )));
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

    /// The next call, with noise from the episode's seeded generator.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<ActionChunk> {
        let noise = self.draw_noise();
        self.step_with_noise(obs, &noise)
    }

    fn draw_noise(&mut self) -> Vec<f32> {
        let cfg = &self.engine.model.config;
        (0..cfg.action_horizon * cfg.action_dim)
            .map(|_| self.rng.normal())
            .collect()
    }

    /// The next call with explicit noise `X₀` `[H, D]` (reproducible runs).
    pub fn step_with_noise(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<ActionChunk> {
        let start = std::time::Instant::now();
        let call = self.prepare(obs, noise)?;
        run(self.engine.model.gpu(), &self.dispatches(&call))?;
        let mut chunk = self.finish(call)?;
        chunk.latency = start.elapsed();
        Ok(chunk)
    }

    /// Checks the inputs, moves the ring indices and writes the call's
    /// inputs; nothing changes when the inputs are bad.
    fn prepare(&mut self, obs: &Observation<'_>, noise: &[f32]) -> Result<Call> {
        let engine = self.engine;
        let model = &engine.model;
        let cfg = &model.config;
        let o = &engine.options;
        let gpu = model.gpu();
        self.check(obs)?;
        if noise.len() != cfg.action_horizon * cfg.action_dim
            || noise.iter().any(|v| !v.is_finite())
        {
            return Err(EngineError::Input(format!(
                "noise must be [{}, {}] finite values",
                cfg.action_horizon, cfg.action_dim
            )));
        }
        let t = self.calls * o.e;
        self.siglip.set_images(model, obs.images)?;
        let tokens = cfg.tokens_per_camera();
        if o.is_slow(t) {
            let target = self.slow.make_room(o.n_slow - 1);
            let history = self.slow.history();
            let mut valid: Vec<bool> = obs
                .camera_available
                .iter()
                .flat_map(|&c| std::iter::repeat_n(c, tokens))
                .collect();
            valid.extend((0..cfg.instruction_slots).map(|i| i < self.prompt.len()));
            let n_valid = valid.iter().filter(|&&v| v).count();
            let pre = &self.prefills[target];
            pre.set_block(model, &valid, &self.prompt)?;
            self.slow.validity.write_u32_at(
                gpu,
                target * cfg.block_len(),
                &valid.iter().map(|&v| v as u32).collect::<Vec<_>>(),
            )?;
            self.p
                .bufs
                .set_blocks(gpu, &self.p.spec, &history, Some(target))?;
            self.s
                .bufs
                .set_blocks(gpu, &self.s.spec, &history, Some(target))?;
            self.prefill_scale
                .write_f32(gpu, &[score::mean_scale(cfg.vlm.heads, n_valid, 1)?])?;
            self.solve_s.set_inputs(model, noise, obs.state)?;
            pre.clear_stats(model)?;
            self.solve_s.clear_stats(model)?;
            Ok(Call {
                t,
                slot: target,
                anchor: 0,
                valid,
            })
        } else {
            let anchor = *self
                .slow
                .order
                .back()
                .ok_or_else(|| EngineError::Input("a fast call needs a slow anchor".into()))?;
            let solve = self
                .solve_f
                .as_ref()
                .ok_or_else(|| EngineError::Input("the fast path is off".into()))?;
            let out = self.fast.make_room(o.n_fast - 1);
            let history = self.fast.history();
            let (_, delta) = o.anchor(t);
            let anchor_valid = self.slow.valid_host[anchor].clone();
            self.adapters[anchor][out].set_inputs(
                model,
                delta,
                obs.camera_available,
                &anchor_valid,
            )?;
            self.fast.validity.write_u32_at(
                gpu,
                out * cfg.block_len(),
                &anchor_valid.iter().map(|&v| v as u32).collect::<Vec<_>>(),
            )?;
            self.f
                .bufs
                .set_blocks(gpu, &self.f.spec, &history, Some(out))?;
            solve.set_inputs(model, noise, obs.state)?;
            solve.clear_stats(model)?;
            Ok(Call {
                t,
                slot: out,
                anchor,
                valid: anchor_valid,
            })
        }
    }

    /// The call's recorded dispatches, in order.
    fn dispatches(&self, call: &Call) -> Vec<&Dispatch> {
        self.stages(call).into_iter().flat_map(|(_, d)| d).collect()
    }

    /// The call's dispatches by stage, in order.
    fn stages(&self, call: &Call) -> Vec<(&'static str, Vec<&Dispatch>)> {
        let sig: Vec<&Dispatch> = self.siglip.pass().dispatches.iter().collect();
        if self.engine.options.is_slow(call.t) {
            let head = &self.slow_head[call.slot];
            vec![
                ("scores and read view p", head[..3].iter().collect()),
                ("siglip", sig),
                (
                    "vlm prefill",
                    self.prefills[call.slot].dispatch_list().collect(),
                ),
                (
                    "scores p, read view s",
                    head[3..].iter().chain(&self.slow_tail[..1]).collect(),
                ),
                ("expert solve", self.solve_s.dispatch_list().collect()),
                ("scores s", self.slow_tail[1..].iter().collect()),
            ]
        } else {
            let solve = self.solve_f.as_ref().expect("prepared a fast call");
            vec![
                ("scores f", self.fast_head.iter().collect()),
                ("siglip", sig),
                (
                    "adapter",
                    self.adapters[call.anchor][call.slot]
                        .dispatch_list()
                        .collect(),
                ),
                ("read view f", self.fast_tail[..1].iter().collect()),
                ("expert solve", solve.dispatch_list().collect()),
                ("scores f", self.fast_tail[1..].iter().collect()),
            ]
        }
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
        let stages = self.stages(&call);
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
        let mut chunk = self.finish(call)?;
        chunk.latency = start.elapsed();
        Ok((
            chunk,
            Profile {
                stages: names.into_iter().zip(times).collect(),
                gpu_clock,
            },
        ))
    }

    /// After the submission: the new block joins its memory, the actions come back.
    fn finish(&mut self, call: Call) -> Result<ActionChunk> {
        let model = &self.engine.model;
        let slow = self.engine.options.is_slow(call.t);
        let actions = if slow {
            self.slow.order.push_back(call.slot);
            self.slow.valid_host[call.slot] = call.valid;
            // The fast FIFO's blocks refined the previous anchor: cleared.
            self.fast.order.clear();
            self.solve_s.actions(model)?
        } else {
            self.fast.order.push_back(call.slot);
            self.fast.valid_host[call.slot] = call.valid;
            self.solve_f
                .as_ref()
                .expect("prepared a fast call")
                .actions(model)?
        };
        self.calls += 1;
        let kind = if slow { CallKind::Slow } else { CallKind::Fast };
        self.last_kind = Some(kind);
        // Never hand a robot NaN: the call has happened (its block is
        // stored), but its actions are refused.
        if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
            return Err(EngineError::Numerics(format!(
                "the {kind:?} call at t = {} produced a non-finite action ({} at index {i})",
                call.t, actions[i]
            )));
        }
        Ok(ActionChunk {
            actions,
            kind,
            t: call.t,
            latency: std::time::Duration::ZERO,
        })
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
        let chunk = self.step(&Observation {
            images,
            camera_available,
            state: &state,
        })?;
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
        self.slow.order.clear();
        self.fast.order.clear();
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
        let age = |order: &VecDeque<usize>, slot: u32| {
            order
                .iter()
                .rev()
                .position(|&s| s as u32 == slot)
                .unwrap_or(usize::MAX)
        };
        let read = |c: &Consumer, order: &VecDeque<usize>| -> Result<Vec<(usize, usize)>> {
            let n = c
                .bufs
                .count
                .read_words_with(gpu, &c.count_rb)?
                .first()
                .copied()
                .unwrap_or(0) as usize;
            let words = c.bufs.entries.read_words_with(gpu, &c.entries_rb)?;
            if 2 * n > words.len() {
                return Err(EngineError::Gpu(d2vla_kernels::Error::Readback(format!(
                    "view count {n} exceeds the {} entries held",
                    words.len() / 2
                ))));
            }
            Ok(words[..2 * n]
                .chunks(2)
                .map(|e| (age(order, e[0]), e[1] as usize))
                .collect())
        };
        Ok(match self.last_kind {
            Some(CallKind::Slow) => [
                read(&self.p, &self.slow.order)?,
                read(&self.s, &self.slow.order)?,
                Vec::new(),
            ],
            Some(CallKind::Fast) => [Vec::new(), Vec::new(), read(&self.f, &self.fast.order)?],
            None => [Vec::new(), Vec::new(), Vec::new()],
        })
    }

    /// Scores after the last call by block age (newest first): `p`, `s` over
    /// the slow memory and `f` over the fast FIFO, each `[L][P]` per block.
    pub fn scores_by_age(&self) -> Result<[Vec<Vec<Vec<f32>>>; 3]> {
        let gpu = self.engine.model.gpu();
        let cfg = &self.engine.model.config;
        let (l, p) = (cfg.vlm.depth, cfg.block_len());
        let by_age =
            |t: &Tensor, rb: &Readback, order: &VecDeque<usize>| -> Result<Vec<Vec<Vec<f32>>>> {
                let all = t.to_vec_with(gpu, rb)?;
                Ok(order
                    .iter()
                    .rev()
                    .map(|&slot| {
                        (0..l)
                            .map(|li| all[(slot * l + li) * p..(slot * l + li + 1) * p].to_vec())
                            .collect()
                    })
                    .collect())
            };
        Ok([
            by_age(&self.scores_p, &self.scores_rb[0], &self.slow.order)?,
            by_age(&self.scores_s, &self.scores_rb[1], &self.slow.order)?,
            by_age(&self.scores_f, &self.scores_rb[2], &self.fast.order)?,
        ])
    }

    /// GPU bytes by component: the engine's weights, this episode's slow
    /// memory (K/V and slot validity), fast memory, scores (p, s, f), and
    /// scratch (the recorded blocks' buffers and the read views). Uniform
    /// blocks of the recorded dispatches (tens of bytes each) are not counted.
    pub fn memory(&self) -> MemoryReport {
        let ring =
            |m: &Memory| m.ring.layers.iter().map(|t| t.bytes()).sum::<u64>() + m.validity.bytes();
        let views =
            |c: &Consumer| c.bufs.blocks.bytes() + c.bufs.entries.bytes() + c.bufs.count.bytes();
        let scratch = self.siglip.bytes()
            // The recorded variants share the first prefill's and adapter's buffers.
            + self.prefills[0].bytes()
            + self.solve_s.bytes()
            + self.solve_f.as_ref().map_or(0, |s| s.bytes())
            + self.adapters.first().and_then(|r| r.first()).map_or(0, |a| a.bytes())
            + views(&self.p)
            + views(&self.s)
            + views(&self.f)
            + self.prefill_scale.bytes();
        MemoryReport {
            weights: self.engine.model.weights.bytes(),
            slow_memory: ring(&self.slow),
            fast_memory: ring(&self.fast),
            scores: self.scores_p.bytes() + self.scores_s.bytes() + self.scores_f.bytes(),
            scratch,
        }
    }
}

/// One prepared call: its step, the slot its block goes into, the anchor
/// (fast calls) and the new block's validity.
struct Call {
    t: usize,
    slot: usize,
    anchor: usize,
    valid: Vec<bool>,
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
        if episodes.len() != obs.len() {
            return Err(EngineError::Input(format!(
                "{} episodes but {} observations",
                episodes.len(),
                obs.len()
            )));
        }
        for (i, (ep, o)) in episodes.iter().zip(obs).enumerate() {
            if !std::ptr::eq(ep.engine, self) {
                return Err(EngineError::Input(format!(
                    "episode {i} belongs to another engine"
                )));
            }
            ep.check(o)
                .map_err(|e| EngineError::Input(format!("episode {i}: {e}")))?;
        }
        let start = std::time::Instant::now();
        let mut calls = Vec::with_capacity(episodes.len());
        for (ep, o) in episodes.iter_mut().zip(obs) {
            let noise = ep.draw_noise();
            calls.push(ep.prepare(o, &noise)?);
        }
        let refs: Vec<&Dispatch> = episodes
            .iter()
            .zip(&calls)
            .flat_map(|(ep, c)| ep.dispatches(c))
            .collect();
        run(self.model.gpu(), &refs)?;
        let mut out: Vec<ActionChunk> = episodes
            .iter_mut()
            .zip(calls)
            .map(|(ep, c)| ep.finish(c))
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
            .field("slow_slots", &self.slow.order)
            .field("fast_slots", &self.fast.order)
            .finish()
    }
}
