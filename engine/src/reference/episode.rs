//! The CPU reference *episode*: a whole D²-VLA episode (SPEC §3–§5) in plain
//! Rust on [`RefModel`], call by call, so a GPU engine can be compared
//! against it on every call's actions, read views and scores (SPEC §9).
//!
//! State between calls:
//! - the slow memory `Q_slow`: at most `N_slow` complete blocks (raw K/V
//!   from the VLM prefill), oldest first, each with the scores of its two
//!   consumers, `h[p]` and `h[s]` (`[L][P]`, starting at 0);
//! - the fast FIFO `Q_fast`: at most `N_fast` refined blocks `Z̃_t`, oldest
//!   first, each with its `h[f]` scores.
//!
//! A slow call (`t = t_s`) keeps the `N_slow − 1` newest slow blocks (the
//! others leave with their scores), reads them through `Read(p)` for the
//! prefill of the current block, stores that block, updates `h[p]` of the
//! viewed history entries and of the current block's valid slots (from the
//! prefill's own `ā` of them), reads `Read(s)` over the kept history ⊕ the
//! current block complete, solves, updates `h[s]` of the viewed entries and
//! clears the fast FIFO with its scores. A fast call (`t ≠ t_s`) refines the
//! newest slow block — the complete anchor stored at `t_s`, never a view nor
//! an earlier refinement — with the current images and `δ`, keeps the
//! `N_fast − 1` newest refined blocks, appends `Z̃_t`, reads `Read(f)` over
//! the kept ones ⊕ `Z̃_t` complete, solves and updates `h[f]`. Every read
//! selects with the scores as they were before the call, through
//! [`select::select_reference`] (the GPU kernel's CPU twin: same quotas, same
//! NaN and tie rules).
//!
//! Choices SPEC leaves open, and what this episode does:
//! - Scores are stored as f32. The EMA is done in f32 as `score.wgsl`'s `ema`
//!   and `ema_block` entry points compute it, `h = ρ·h + (1 − ρ)·(ā·scale)`,
//!   with `ā` (the reference model's f64 average over heads, valid queries
//!   and flow steps) rounded once to f32 and `scale = 1` (the average is
//!   already taken); `ρ` is the resolved f32 and `1 − ρ` is computed in f32.
//!   Rust does not fuse the multiply-adds; a GPU compiler may, so scores
//!   agree with the GPU to a few ulps, not bit for bit.
//! - The prefill updates `h[p]` of the current block at its valid slots only
//!   (as `ema_block` does); invalid slots keep 0. The current block's `h[s]`
//!   starts at 0 and is updated by the solve like any view entry.
//! - The anchor of a fast call is the newest slow block; `t = 0` is always a
//!   slow call, so one exists. A refined block keeps the anchor's validity
//!   (cameras masked at `t_s` stay invalid in `Z̃_t`; cameras masked now are
//!   only masked inside the adapter), as [`RefModel::refine`] defines it.
//! - In single-frame mode (`select` off) every read is the uncompressed one
//!   (ratio 1.0, no budget); with `N_slow = 1` there is no history anyway,
//!   so `view_p` is empty and `view_s` is the current block. Scores are kept
//!   and reported there too (they never influence a call).
//! - Observations are checked before anything runs: `C` camera flags,
//!   `C·3·side²` image values, `D` state values (also in π0.5 mode, where the
//!   state is ignored: SPEC §9 records it as `[calls, 32]` in every mode),
//!   `H·D` noise values, all finite — a masked camera's image too, since
//!   every camera is encoded. Image values outside [-1, 1] are not rejected.
//!   A call that fails leaves the episode as it was, `t` included.
//! - [`RefEpisode::t`] is the environment step of the *next* call.

use d2vla_kernels::select::{self, BlockShape, Budget, ViewSpec};

use super::{check_prompt, input_err, Condition, RefBlock, RefModel};
use crate::error::{EngineError, Result};
use crate::layout::HostWeights;
use crate::options::{EngineOptions, Resolved};
use crate::rtc::RtcPrefix;

/// Which branch a call ran (SPEC §5): the engine's own type.
pub use crate::call::CallKind;

/// One call's inputs.
#[derive(Clone, Copy, Debug)]
pub struct RefObservation<'a> {
    /// `[C, 3, side, side]` in [-1, 1].
    pub images: &'a [f32],
    /// `[C]`
    pub camera_available: &'a [bool],
    /// `[D]`, model space (normalized, padded).
    pub state: &'a [f32],
    /// `[H, D]`: `X₀` of the flow solve.
    pub noise: &'a [f32],
    /// This call's instruction ids; `None` keeps the current ones. A fast
    /// call encodes no instruction: its ids take effect at the next slow call.
    pub prompt: Option<&'a [u32]>,
    /// Environment steps since the previous call (`None`: `E`; SPEC §5).
    pub executed: Option<usize>,
}

/// What one call did.
#[derive(Clone, Debug, PartialEq)]
pub struct RefStep {
    pub t: usize,
    pub kind: CallKind,
    /// `[H, D]`, model space.
    pub actions: Vec<f32>,
    /// Read views as (block age, slot), ages counted after the call's own
    /// block is stored (current block age 0): SPEC §9. Empty when the
    /// consumer did not run.
    pub view_p: Vec<(usize, usize)>,
    pub view_s: Vec<(usize, usize)>,
    pub view_f: Vec<(usize, usize)>,
    /// Scores after the call, by age: `[N_slow]` (`scores_p`, `scores_s`) or
    /// `[N_fast]` (`scores_f`) of `[L][P]`, `None` where no block.
    pub scores_p: Vec<Option<Vec<Vec<f32>>>>,
    pub scores_s: Vec<Option<Vec<Vec<f32>>>>,
    pub scores_f: Vec<Option<Vec<Vec<f32>>>>,
}

/// A memory: blocks oldest first, at most `capacity`, and per block its
/// consumers' scores, each `[L·P]` (layer-major, as the GPU's `[R, L, P]`
/// score buffers hold one ring slot).
#[derive(Clone, Debug)]
struct Memory {
    blocks: Vec<RefBlock>,
    /// `[block][consumer][L·P]`
    scores: Vec<Vec<Vec<f32>>>,
    capacity: usize,
}

impl Memory {
    fn new(capacity: usize) -> Self {
        Memory {
            blocks: Vec::with_capacity(capacity),
            scores: Vec::with_capacity(capacity),
            capacity,
        }
    }

    /// How many of the oldest blocks leave before a new one is stored
    /// (keep at most `capacity − 1`).
    fn to_evict(&self) -> usize {
        self.blocks.len().saturating_sub(self.capacity - 1)
    }

    fn clear(&mut self) {
        self.blocks.clear();
        self.scores.clear();
    }

    /// Consumer `g`'s scores by age, `[capacity]`.
    fn scores_by_age(
        &self,
        g: usize,
        layers: usize,
        positions: usize,
    ) -> Vec<Option<Vec<Vec<f32>>>> {
        let n = self.blocks.len();
        (0..self.capacity)
            .map(|age| {
                (age < n).then(|| {
                    self.scores[n - 1 - age][g]
                        .chunks(positions)
                        .take(layers)
                        .map(<[f32]>::to_vec)
                        .collect()
                })
            })
            .collect()
    }
}

/// Consumer indices into [`Memory::scores`].
const P: usize = 0;
const S: usize = 1;
const F: usize = 0;

/// A whole D²-VLA episode on the CPU reference model.
pub struct RefEpisode<'a> {
    model: RefModel<'a>,
    opts: Resolved,
    prompt: Vec<u32>,
    view_p: ViewSpec,
    view_s: ViewSpec,
    view_f: ViewSpec,
    slow: Memory,
    fast: Memory,
    calls: usize,
    /// The last call's `t` and the last slow call's.
    t: usize,
    t_s: usize,
}

impl<'a> RefEpisode<'a> {
    /// A new episode (empty memories, `t = 0`) with the instruction `prompt`
    /// repeated in every slow block. Errors: options the model cannot run,
    /// a prompt longer than `S`, token ids outside the vocabulary.
    pub fn new(w: &'a HostWeights, opts: &EngineOptions, prompt: &[u32]) -> Result<Self> {
        let cfg = &w.config;
        let opts = opts.resolve(cfg)?;
        check_prompt(cfg, prompt)?;
        let (cameras, tokens, instruction_slots) =
            (cfg.cameras, cfg.tokens_per_camera(), cfg.instruction_slots);
        let shape = BlockShape {
            cameras,
            tokens,
            instruction_slots,
        };
        let budget = |ratio: f64, tokens: Option<usize>| {
            if opts.select {
                Budget { ratio, tokens }
            } else {
                Budget::full()
            }
        };
        let spec = |ring: usize, current: bool, b: Budget| {
            ViewSpec::new(shape, cfg.vlm.depth, ring, ring - 1, current, b)
                .map_err(|e| EngineError::Config(format!("read view: {e}")))
        };
        let view_p = spec(opts.n_slow, false, budget(opts.ratio.p, opts.budget.p))?;
        let view_s = spec(opts.n_slow, true, budget(opts.ratio.s, opts.budget.s))?;
        let view_f = spec(opts.n_fast, true, budget(opts.ratio.f, opts.budget.f))?;
        Ok(RefEpisode {
            model: RefModel::new(w),
            slow: Memory::new(opts.n_slow),
            fast: Memory::new(opts.n_fast),
            opts,
            prompt: prompt.to_vec(),
            view_p,
            view_s,
            view_f,
            calls: 0,
            t: 0,
            t_s: 0,
        })
    }

    /// The environment step of the next call if it comes `E` steps after
    /// the last (0 for the first).
    pub fn t(&self) -> usize {
        self.next_t(None)
    }

    fn next_t(&self, executed: Option<usize>) -> usize {
        match self.calls {
            0 => 0,
            _ => self.t + executed.unwrap_or(self.opts.e),
        }
    }

    /// The options as this episode runs them.
    pub fn options(&self) -> &Resolved {
        &self.opts
    }

    /// The call at `t` = the last call's plus `executed` (default `E`; 0 for
    /// the first): slow for the first, where `t − t_s ≥ V` or the fast path
    /// is off, fast otherwise (with every `executed = E`: slow where `t` is a
    /// multiple of `V`). A call that fails changes nothing.
    pub fn step(&mut self, obs: &RefObservation<'_>) -> Result<RefStep> {
        self.step_guided(obs, None)
    }

    /// [`RefEpisode::step`] with a real-time chunking prefix (SPEC §10): the
    /// call's solve is the guided one, with the episode's `rtc_schedule` and
    /// `rtc_max_guidance`; `None` is the plain call.
    pub fn step_guided(
        &mut self,
        obs: &RefObservation<'_>,
        prefix: Option<RtcPrefix<'_>>,
    ) -> Result<RefStep> {
        self.check(obs)?;
        if obs.executed == Some(0) {
            return Err(EngineError::Input("executed must be at least 1".into()));
        }
        if let Some(p) = &prefix {
            let cfg = self.model.config();
            p.check(cfg.action_horizon, cfg.action_dim)?;
        }
        let t = self.next_t(obs.executed);
        let slow = self.calls == 0 || !self.opts.fast_path || t - self.t_s >= self.opts.v;
        let step = if slow {
            self.slow_call(t, obs, prefix.as_ref())?
        } else {
            self.fast_call(t, obs, prefix.as_ref())?
        };
        self.calls += 1;
        self.t = t;
        if slow {
            self.t_s = t;
        }
        if let Some(ids) = obs.prompt {
            self.prompt = ids.to_vec();
        }
        Ok(step)
    }

    fn check(&self, obs: &RefObservation<'_>) -> Result<()> {
        let cfg = self.model.config();
        if let Some(ids) = obs.prompt {
            check_prompt(cfg, ids)?;
        }
        let side = cfg.vision.image_size;
        let (c, h, d) = (cfg.cameras, cfg.action_horizon, cfg.action_dim);
        if obs.camera_available.len() != c {
            return Err(input_err(format!(
                "{} camera flags for {c} cameras",
                obs.camera_available.len()
            )));
        }
        for (what, x, n) in [
            (
                format!("images ([C = {c}, 3, {side}, {side}])"),
                obs.images,
                c * 3 * side * side,
            ),
            (format!("state ([D = {d}])"), obs.state, d),
            (format!("noise ([H = {h}, D = {d}])"), obs.noise, h * d),
        ] {
            if x.len() != n {
                return Err(input_err(format!(
                    "{what} has {} values, expected {n}",
                    x.len()
                )));
            }
            if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                return Err(input_err(format!("{what}: value {i} is {}", x[i])));
            }
        }
        Ok(())
    }

    fn slow_call(
        &mut self,
        t: usize,
        obs: &RefObservation<'_>,
        prefix: Option<&RtcPrefix<'_>>,
    ) -> Result<RefStep> {
        let m = &self.model;
        let cfg = m.config();
        let (layers, positions) = (cfg.vlm.depth, cfg.block_len());
        let rho = self.opts.rho;
        let evict = self.slow.to_evict();
        let n_hist = self.slow.blocks.len() - evict;

        // Read(p) over the kept history, then the prefill of the current block.
        let history = &self.slow.blocks[evict..];
        let kept_scores = &self.slow.scores[evict..];
        let mut valid_all: Vec<&[bool]> = history.iter().map(|b| b.valid.as_slice()).collect();
        let hist_p: Vec<&[f32]> = kept_scores.iter().map(|s| s[P].as_slice()).collect();
        let view_p = read(&self.view_p, &valid_all, &hist_p, n_hist, layers, positions)?;
        let tokens = m.siglip(obs.images)?;
        let prompt = obs.prompt.unwrap_or(&self.prompt);
        let x = m.block_embeddings(&tokens, prompt)?;
        let valid = m.block_validity(obs.camera_available, prompt.len());
        let pre = m.prefill(&x, &valid, history, &view_p)?;

        // h[p]: the viewed history entries, and the current block from its own ā.
        let mut scores_p: Vec<Vec<f32>> = kept_scores.iter().map(|s| s[P].clone()).collect();
        scores_p.push(vec![0.0; layers * positions]);
        ema(&mut scores_p, &view_p, &pre.abar_view, rho, positions);
        let own: Vec<(usize, usize)> = (0..positions)
            .filter(|&j| valid[j])
            .map(|j| (n_hist, j))
            .collect();
        let abar_own: Vec<Vec<f64>> = pre
            .abar_block
            .iter()
            .map(|a| own.iter().map(|&(_, j)| a[j]).collect())
            .collect();
        ema(&mut scores_p, &own, &abar_own, rho, positions);

        // Read(s) over the kept history ⊕ the current block (its s scores start at 0).
        let mut scores_s: Vec<Vec<f32>> = kept_scores.iter().map(|s| s[S].clone()).collect();
        scores_s.push(vec![0.0; layers * positions]);
        valid_all.push(&valid);
        let s_refs: Vec<&[f32]> = scores_s.iter().map(Vec::as_slice).collect();
        let view_s = read(&self.view_s, &valid_all, &s_refs, n_hist, layers, positions)?;

        // The solve reads the stored blocks in place: store the current block
        // first and take it back if the solve fails.
        self.slow.blocks.push(pre.block);
        let cond = Condition {
            blocks: &self.slow.blocks[evict..],
            view: &view_s,
        };
        let solved = match solve(&self.model, &self.opts, obs, &cond, prefix) {
            Ok(s) => s,
            Err(e) => {
                self.slow.blocks.pop();
                return Err(e);
            }
        };
        ema(&mut scores_s, &view_s, &solved.abar, rho, positions);

        // Commit: evict (blocks and their scores), store the scores, clear the fast FIFO.
        self.slow.blocks.drain(..evict);
        self.slow.scores = scores_p
            .into_iter()
            .zip(scores_s)
            .map(|(p, s)| vec![p, s])
            .collect();
        self.fast.clear();
        let n = n_hist + 1;
        Ok(RefStep {
            t,
            kind: CallKind::Slow,
            actions: solved.actions,
            view_p: by_age(&view_p, n),
            view_s: by_age(&view_s, n),
            view_f: Vec::new(),
            scores_p: self.slow.scores_by_age(P, layers, positions),
            scores_s: self.slow.scores_by_age(S, layers, positions),
            scores_f: self.fast.scores_by_age(F, layers, positions),
        })
    }

    fn fast_call(
        &mut self,
        t: usize,
        obs: &RefObservation<'_>,
        prefix: Option<&RtcPrefix<'_>>,
    ) -> Result<RefStep> {
        let m = &self.model;
        let cfg = m.config();
        let (layers, positions) = (cfg.vlm.depth, cfg.block_len());
        let rho = self.opts.rho;
        let delta = ((t - self.t_s) as f64 / self.opts.v as f64) as f32;
        // The anchor K_c(t_s): the newest slow block, stored complete at t_s.
        let anchor = self
            .slow
            .blocks
            .last()
            .expect("t = 0 is a slow call, so a slow block exists");
        let tokens = m.siglip(obs.images)?;
        let refined = m.refine(anchor, &tokens, obs.camera_available, delta)?;

        let evict = self.fast.to_evict();
        let n_hist = self.fast.blocks.len() - evict;
        let mut scores_f: Vec<Vec<f32>> = self.fast.scores[evict..]
            .iter()
            .map(|s| s[F].clone())
            .collect();
        scores_f.push(vec![0.0; layers * positions]);
        let mut valid_all: Vec<&[bool]> = self.fast.blocks[evict..]
            .iter()
            .map(|b| b.valid.as_slice())
            .collect();
        valid_all.push(&refined.valid);
        let f_refs: Vec<&[f32]> = scores_f.iter().map(Vec::as_slice).collect();
        let view_f = read(&self.view_f, &valid_all, &f_refs, n_hist, layers, positions)?;

        self.fast.blocks.push(refined);
        let cond = Condition {
            blocks: &self.fast.blocks[evict..],
            view: &view_f,
        };
        let solved = match solve(&self.model, &self.opts, obs, &cond, prefix) {
            Ok(s) => s,
            Err(e) => {
                self.fast.blocks.pop();
                return Err(e);
            }
        };
        ema(&mut scores_f, &view_f, &solved.abar, rho, positions);

        self.fast.blocks.drain(..evict);
        self.fast.scores = scores_f.into_iter().map(|f| vec![f]).collect();
        Ok(RefStep {
            t,
            kind: CallKind::Fast,
            actions: solved.actions,
            view_p: Vec::new(),
            view_s: Vec::new(),
            view_f: by_age(&view_f, n_hist + 1),
            scores_p: self.slow.scores_by_age(P, layers, positions),
            scores_s: self.slow.scores_by_age(S, layers, positions),
            scores_f: self.fast.scores_by_age(F, layers, positions),
        })
    }
}

/// A consumer's read view (SPEC §4) over `validity.len()` blocks laid out
/// as ring slots `0, 1, …` (oldest first): the first `n_hist` are history,
/// the next (when the spec has a current block) the current one. Returns
/// `(block index, slot)` entries in view order.
/// The plain solve, or the guided one when the call has a prefix.
fn solve(
    model: &RefModel<'_>,
    opts: &Resolved,
    obs: &RefObservation<'_>,
    cond: &Condition<'_>,
    prefix: Option<&RtcPrefix<'_>>,
) -> Result<super::SolveOut> {
    match prefix {
        None => model.solve(obs.noise, obs.state, cond, opts.steps),
        Some(p) => model.guided_solve(obs.noise, obs.state, cond, opts.steps, p, &opts.rtc),
    }
}

fn read(
    spec: &ViewSpec,
    validity: &[&[bool]],
    scores: &[&[f32]],
    n_hist: usize,
    layers: usize,
    positions: usize,
) -> Result<Vec<(usize, usize)>> {
    let ring = spec.ring();
    let mut flat_scores = vec![0.0f32; ring * layers * positions];
    let mut flat_valid = vec![0u32; ring * positions];
    for (i, (v, s)) in validity.iter().zip(scores).enumerate() {
        flat_scores[i * layers * positions..(i + 1) * layers * positions].copy_from_slice(s);
        for (w, &ok) in flat_valid[i * positions..(i + 1) * positions]
            .iter_mut()
            .zip(v.iter())
        {
            *w = u32::from(ok);
        }
    }
    let history: Vec<usize> = (0..n_hist).collect();
    let current = spec.current().then_some(n_hist);
    // Cannot fail for the specs `new` built and the memories' sizes; a
    // failure here is a bug in this module, reported as such.
    let view = select::select_reference(spec, &flat_scores, &flat_valid, &history, current)
        .map_err(|e| EngineError::Config(format!("reference episode: read view: {e}")))?;
    Ok(view
        .into_iter()
        .map(|e| (e.slot as usize, e.position as usize))
        .collect())
}

/// `h ← ρ·h + (1 − ρ)·ā` in f32 (as `score.wgsl` computes it, scale 1) for
/// every `(block, slot)` entry `i` and layer `l`, `ā = abar[l][i]`.
fn ema(
    scores: &mut [Vec<f32>],
    entries: &[(usize, usize)],
    abar: &[Vec<f64>],
    rho: f32,
    positions: usize,
) {
    for (l, a) in abar.iter().enumerate() {
        debug_assert_eq!(a.len(), entries.len());
        for (&(b, slot), &a) in entries.iter().zip(a) {
            let h = &mut scores[b][l * positions + slot];
            *h = rho * *h + (1.0 - rho) * (a as f32);
        }
    }
}

/// Block indices (oldest first, `n` blocks after the store) to ages.
fn by_age(view: &[(usize, usize)], n: usize) -> Vec<(usize, usize)> {
    view.iter().map(|&(b, s)| (n - 1 - b, s)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::layout::SplitMix64;
    use crate::options::{Mode, PerConsumer};

    fn weights() -> HostWeights {
        let mut w = HostWeights::random(&ModelConfig::tiny(), 11).unwrap();
        w.perturb_adapter_heads(12, 1.0);
        w
    }

    fn uniform(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = SplitMix64::new(seed);
        (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
    }

    fn normal(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = SplitMix64::new(seed);
        (0..n).map(|_| rng.normal()).collect()
    }

    fn prompt(cfg: &ModelConfig) -> Vec<u32> {
        (0..5)
            .map(|i| ((i * 37 + 5) % cfg.vlm.vocab) as u32)
            .collect()
    }

    /// Call `k`'s inputs: distinct images, state and noise per call;
    /// camera 1 masked at calls 3 (slow) and 5 (fast).
    struct Obs {
        images: Vec<f32>,
        cams: Vec<bool>,
        state: Vec<f32>,
        noise: Vec<f32>,
    }

    impl Obs {
        fn new(cfg: &ModelConfig, k: u64) -> Self {
            let side = cfg.vision.image_size;
            let (c, h, d) = (cfg.cameras, cfg.action_horizon, cfg.action_dim);
            let mut cams = vec![true; c];
            if k == 3 || k == 5 {
                cams[1] = false;
            }
            Obs {
                images: uniform(1000 + k, c * 3 * side * side),
                cams,
                state: uniform(2000 + k, d),
                noise: normal(3000 + k, h * d),
            }
        }
        fn get(&self) -> RefObservation<'_> {
            RefObservation {
                images: &self.images,
                camera_available: &self.cams,
                state: &self.state,
                noise: &self.noise,
                prompt: None,
                executed: None,
            }
        }
    }

    fn run(w: &HostWeights, opts: &EngineOptions, calls: u64) -> Vec<RefStep> {
        let mut ep = RefEpisode::new(w, opts, &prompt(&w.config)).unwrap();
        (0..calls)
            .map(|k| ep.step(&Obs::new(&w.config, k).get()).unwrap())
            .collect()
    }

    fn ratio(r: f64) -> EngineOptions {
        EngineOptions {
            ratio: PerConsumer::all(r),
            ..Default::default()
        }
    }

    type ByAge = [Option<Vec<Vec<f32>>>];

    /// Call `k` stored one block (age 0) in the memory whose scores went from
    /// `before` to `after`: outside `view` (and the block's own slots `own`)
    /// every score is bit for bit the one a call earlier at one age younger,
    /// or 0 in the new block; inside, it moved (ā > 0 for every key).
    fn check_scores(
        k: usize,
        before: &ByAge,
        after: &ByAge,
        view: &[(usize, usize)],
        own: Option<&[bool]>,
    ) {
        for (age, a) in after.iter().enumerate() {
            let Some(a) = a else { continue };
            for s in 0..a[0].len() {
                let viewed = view.contains(&(age, s)) || (age == 0 && own.is_some_and(|v| v[s]));
                for (l, row) in a.iter().enumerate() {
                    let old = if age == 0 {
                        0.0
                    } else {
                        before[age - 1].as_ref().expect("the block existed before")[l][s]
                    };
                    if viewed {
                        assert_ne!(row[s], old, "call {k} age {age} layer {l} slot {s}");
                    } else {
                        assert_eq!(
                            row[s].to_bits(),
                            old.to_bits(),
                            "call {k} age {age} layer {l} slot {s} outside the view"
                        );
                    }
                }
            }
        }
    }

    const CALLS: u64 = 13;

    /// Validity of each stored slow block, by the call that stored it.
    fn slow_validity(cfg: &ModelConfig, k: u64) -> Vec<bool> {
        let o = Obs::new(cfg, k);
        let t = cfg.tokens_per_camera();
        let mut v: Vec<bool> = o
            .cams
            .iter()
            .flat_map(|&c| std::iter::repeat_n(c, t))
            .collect();
        v.extend((0..cfg.instruction_slots).map(|i| i < prompt(cfg).len()));
        v
    }

    fn complete(valid: &[bool], age: usize) -> Vec<(usize, usize)> {
        (0..valid.len())
            .filter(|&s| valid[s])
            .map(|s| (age, s))
            .collect()
    }

    /// SPEC §4 for one historical block, written out independently of the
    /// select module: per camera the `min(κ_c, valid)` valid slots of highest
    /// `u = max_l h[l]` (ties to the earlier slot), then the instruction, in
    /// slot order.
    fn selected(
        cfg: &ModelConfig,
        h: &[Vec<f32>],
        valid: &[bool],
        quotas: &[usize],
        age: usize,
    ) -> Vec<(usize, usize)> {
        let t = cfg.tokens_per_camera();
        let u = |s: usize| h.iter().map(|row| row[s]).fold(f32::NEG_INFINITY, f32::max);
        let mut keep = vec![false; valid.len()];
        for (c, &q) in quotas.iter().enumerate() {
            let mut cand: Vec<usize> = (c * t..(c + 1) * t).filter(|&s| valid[s]).collect();
            cand.sort_by(|&a, &b| u(b).partial_cmp(&u(a)).unwrap().then(a.cmp(&b)));
            for &s in cand.iter().take(q) {
                keep[s] = true;
            }
        }
        let n_vis = cfg.cameras * t;
        keep[n_vis..].copy_from_slice(&valid[n_vis..]);
        (0..valid.len())
            .filter(|&s| keep[s])
            .map(|s| (age, s))
            .collect()
    }

    /// Schedule, view shapes, quotas, eviction, score bounds and the rule that
    /// entries outside a view keep their score, over 13 calls at ratio 0.7
    /// (5 slow calls: more than N_slow = 4, so the oldest block is evicted).
    #[test]
    fn schedule_views_scores_and_eviction() {
        let w = weights();
        let cfg = &w.config;
        let (layers, p, t_cam) = (cfg.vlm.depth, cfg.block_len(), cfg.tokens_per_camera());
        let opts = EngineOptions::default();
        let r = opts.resolve(cfg).unwrap();
        assert_eq!((r.e, r.v, r.n_slow, r.n_fast), (8, 24, 4, 2));
        let steps = run(&w, &opts, CALLS);
        let shape = BlockShape {
            cameras: cfg.cameras,
            tokens: t_cam,
            instruction_slots: cfg.instruction_slots,
        };
        let quotas = select::camera_quotas(&shape, Budget::ratio(0.7)).unwrap();
        assert_eq!(quotas, vec![12, 11, 11]);

        // Which call stored the slow block of each age, after each call.
        let mut slow_calls: Vec<u64> = Vec::new();
        let mut fast_len = 0usize;
        let mut prev: Option<&RefStep> = None;
        for (k, st) in steps.iter().enumerate() {
            assert_eq!(st.t, 8 * k);
            let slow = k % 3 == 0;
            assert_eq!(
                st.kind,
                if slow { CallKind::Slow } else { CallKind::Fast },
                "call {k}"
            );
            assert_eq!(st.actions.len(), cfg.action_horizon * cfg.action_dim);
            assert!(st.actions.iter().all(|a| a.is_finite()));
            assert_eq!(
                (st.scores_p.len(), st.scores_s.len(), st.scores_f.len()),
                (4, 4, 2)
            );
            if slow {
                slow_calls.push(k as u64);
                if slow_calls.len() > 4 {
                    slow_calls.remove(0);
                }
                fast_len = 0;
                assert!(st.view_f.is_empty());
                let n = slow_calls.len();
                if k == 0 {
                    assert!(st.view_p.is_empty());
                }
                // view_p: history only (ages 1..n), oldest first, per-camera quotas.
                let mut expect_s = Vec::new();
                for age in (1..n).rev() {
                    let valid = slow_validity(cfg, slow_calls[n - 1 - age]);
                    for view in [&st.view_p, &st.view_s] {
                        let mine: Vec<usize> =
                            view.iter().filter(|e| e.0 == age).map(|e| e.1).collect();
                        assert!(mine.windows(2).all(|x| x[0] < x[1]));
                        assert!(mine.iter().all(|&s| valid[s]));
                        for c in 0..cfg.cameras {
                            let n_valid = valid[c * t_cam..(c + 1) * t_cam]
                                .iter()
                                .filter(|&&v| v)
                                .count();
                            let got = mine
                                .iter()
                                .filter(|&&s| s / t_cam == c && s < cfg.cameras * t_cam)
                                .count();
                            assert_eq!(
                                got,
                                quotas[c].min(n_valid),
                                "call {k} age {age} camera {c}"
                            );
                        }
                        let instr = mine.iter().filter(|&&s| s >= cfg.cameras * t_cam).count();
                        assert_eq!(instr, prompt(cfg).len());
                    }
                    expect_s.extend(st.view_s.iter().filter(|e| e.0 == age));
                }
                // Selection by the scores as they were before the call (the
                // previous call's, one age younger), each consumer its own.
                if let Some(pr) = prev {
                    let (mut want_p, mut want_s) = (Vec::new(), Vec::new());
                    for age in (1..n).rev() {
                        let valid = slow_validity(cfg, slow_calls[n - 1 - age]);
                        want_p.extend(selected(
                            cfg,
                            pr.scores_p[age - 1].as_ref().unwrap(),
                            &valid,
                            &quotas,
                            age,
                        ));
                        want_s.extend(selected(
                            cfg,
                            pr.scores_s[age - 1].as_ref().unwrap(),
                            &valid,
                            &quotas,
                            age,
                        ));
                    }
                    assert_eq!(st.view_p, want_p, "call {k}");
                    assert_eq!(st.view_s[..want_s.len()], want_s[..], "call {k}");
                    assert_ne!(
                        want_p,
                        want_s[..want_p.len().min(want_s.len())],
                        "p and s select differently"
                    );
                }
                assert!(st.view_p.iter().all(|e| e.0 >= 1 && e.0 < n));
                assert!(
                    st.view_p.windows(2).all(|x| x[0].0 >= x[1].0),
                    "oldest first"
                );
                expect_s.extend(complete(&slow_validity(cfg, k as u64), 0));
                assert_eq!(
                    st.view_s, expect_s,
                    "view_s = history then the current block complete"
                );
                assert!(
                    st.scores_f.iter().all(Option::is_none),
                    "the fast FIFO is cleared at a slow call"
                );
            } else {
                fast_len = (fast_len + 1).min(2);
                assert!(st.view_p.is_empty() && st.view_s.is_empty());
                let anchor = slow_validity(cfg, *slow_calls.last().unwrap());
                // The first fast call after a slow call has no fast history.
                let hist: Vec<(usize, usize)> =
                    st.view_f.iter().copied().filter(|e| e.0 == 1).collect();
                if fast_len == 1 {
                    assert!(hist.is_empty());
                } else {
                    let before = prev.unwrap().scores_f[0].as_ref().unwrap();
                    assert_eq!(hist, selected(cfg, before, &anchor, &quotas, 1), "call {k}");
                    let n_visual: usize = (0..cfg.cameras)
                        .filter(|&c| anchor[c * t_cam])
                        .map(|c| quotas[c])
                        .sum();
                    assert_eq!(hist.len(), n_visual + prompt(cfg).len());
                }
                assert_eq!(
                    st.view_f[hist.len()..],
                    complete(&anchor, 0)[..],
                    "Z̃_t complete, with the anchor's validity"
                );
            }
            let n_slow = slow_calls.len();
            for (age, sp) in st.scores_p.iter().enumerate() {
                assert_eq!(sp.is_some(), age < n_slow);
                assert_eq!(st.scores_s[age].is_some(), age < n_slow);
            }
            for (age, sf) in st.scores_f.iter().enumerate() {
                assert_eq!(sf.is_some(), age < fast_len, "call {k}");
            }
            for s in st
                .scores_p
                .iter()
                .chain(&st.scores_s)
                .chain(&st.scores_f)
                .flatten()
            {
                assert_eq!(s.len(), layers);
                assert!(s
                    .iter()
                    .flatten()
                    .all(|&h| h.is_finite() && (0.0..=1.0).contains(&h)));
                assert_eq!(s[0].len(), p);
            }

            // Scores outside the call's views are exactly the previous call's
            // (shifted by one age where the memory stored a block); inside,
            // they moved (ā > 0 for every key under a softmax).
            if let Some(pr) = prev {
                if slow {
                    let own = slow_validity(cfg, k as u64);
                    check_scores(k, &pr.scores_p, &st.scores_p, &st.view_p, Some(&own));
                    check_scores(k, &pr.scores_s, &st.scores_s, &st.view_s, None);
                } else {
                    assert_eq!(st.scores_p, pr.scores_p, "a fast call leaves h[p] alone");
                    assert_eq!(st.scores_s, pr.scores_s, "a fast call leaves h[s] alone");
                    let before = if pr.kind == CallKind::Slow {
                        vec![None, None]
                    } else {
                        pr.scores_f.clone()
                    };
                    check_scores(k, &before, &st.scores_f, &st.view_f, None);
                }
            }
            prev = Some(st);
        }
        // The 5th slow call evicted the first block: the oldest left is call 3's.
        assert_eq!(slow_calls, vec![3, 6, 9, 12]);
        // Camera 1 was masked in call 3's block: never viewed, its scores stay 0.
        let last = steps.last().unwrap();
        assert!(!last
            .view_p
            .iter()
            .chain(&last.view_s)
            .any(|&(age, s)| age == 3 && (t_cam..2 * t_cam).contains(&s)));
        let oldest = last.scores_p[3].as_ref().unwrap();
        assert!(oldest
            .iter()
            .all(|row| row[t_cam..2 * t_cam].iter().all(|&h| h == 0.0)));
        assert!(oldest
            .iter()
            .all(|row| row[..t_cam].iter().any(|&h| h > 0.0)));
    }

    /// The first two calls equal the reference model's blocks put together
    /// by hand: prefill with no history, solve on the complete block, scores
    /// `(1 − ρ)·ā`; then a refinement of that block at δ = E/V and a solve on
    /// the complete refined block.
    #[test]
    fn first_calls_equal_hand_built_calls() {
        let w = weights();
        let cfg = &w.config;
        let m = RefModel::new(&w);
        let (layers, p) = (cfg.vlm.depth, cfg.block_len());
        let steps = run(&w, &EngineOptions::default(), 2);
        let rho = 0.2f32;

        let o = Obs::new(cfg, 0);
        let x = m
            .block_embeddings(&m.siglip(&o.images).unwrap(), &prompt(cfg))
            .unwrap();
        let valid = m.block_validity(&o.cams, 5);
        let pre = m.prefill(&x, &valid, &[], &[]).unwrap();
        let blocks = [pre.block];
        let view = blocks[0].complete_view(0);
        let solved = m
            .solve(
                &o.noise,
                &o.state,
                &Condition {
                    blocks: &blocks,
                    view: &view,
                },
                10,
            )
            .unwrap();
        assert_eq!(steps[0].actions, solved.actions);
        assert_eq!(steps[0].view_s, view);
        let sp = steps[0].scores_p[0].as_ref().unwrap();
        let ss = steps[0].scores_s[0].as_ref().unwrap();
        for l in 0..layers {
            for s in 0..p {
                let want_p = if valid[s] {
                    (1.0 - rho) * pre.abar_block[l][s] as f32
                } else {
                    0.0
                };
                assert_eq!(sp[l][s], want_p);
            }
            for (i, &(_, s)) in view.iter().enumerate() {
                assert_eq!(ss[l][s], (1.0 - rho) * solved.abar[l][i] as f32);
            }
        }

        let o = Obs::new(cfg, 1);
        let z = m
            .refine(
                &blocks[0],
                &m.siglip(&o.images).unwrap(),
                &o.cams,
                8.0 / 24.0,
            )
            .unwrap();
        assert_ne!(z, blocks[0], "the perturbed adapter refines");
        let fast = [z];
        let solved = m
            .solve(
                &o.noise,
                &o.state,
                &Condition {
                    blocks: &fast,
                    view: &view,
                },
                10,
            )
            .unwrap();
        assert_eq!(steps[1].actions, solved.actions);
        assert_eq!(steps[1].view_f, view);
        assert_eq!(steps[1].scores_p, steps[0].scores_p);
        let sf = steps[1].scores_f[0].as_ref().unwrap();
        for (i, &(_, s)) in view.iter().enumerate() {
            assert_eq!(sf[0][s], (1.0 - rho) * solved.abar[0][i] as f32);
        }
    }

    /// Same inputs, same episode, bit for bit; different noise, different actions.
    #[test]
    fn episodes_are_deterministic() {
        let w = weights();
        let a = run(&w, &EngineOptions::default(), 7);
        let b = run(&w, &EngineOptions::default(), 7);
        assert_eq!(a, b);
        let mut ep = RefEpisode::new(&w, &EngineOptions::default(), &prompt(&w.config)).unwrap();
        let mut o = Obs::new(&w.config, 0);
        o.noise = normal(99, o.noise.len());
        assert_ne!(ep.step(&o.get()).unwrap().actions, a[0].actions);
    }

    /// Full-kv equals d2vla at ratio 1.0 without budgets (budgets set in the
    /// full-kv options are dropped), and its views are the uncompressed
    /// reads; ratio 0.3 views are shorter wherever there is history.
    #[test]
    fn full_kv_and_ratios() {
        let w = weights();
        let cfg = &w.config;
        let budgets = PerConsumer::all(Some(3));
        let full = run(
            &w,
            &EngineOptions {
                mode: Mode::FullKv,
                budget: budgets,
                ..ratio(0.3)
            },
            CALLS,
        );
        assert_eq!(full, run(&w, &ratio(1.0), CALLS));
        let small = run(&w, &ratio(0.3), CALLS);

        let mut slow_calls: Vec<u64> = Vec::new();
        let mut fast_len = 0;
        for (k, (f, s)) in full.iter().zip(&small).enumerate() {
            assert_eq!((f.kind, f.t), (s.kind, s.t));
            if f.kind == CallKind::Slow {
                slow_calls.push(k as u64);
                if slow_calls.len() > 4 {
                    slow_calls.remove(0);
                }
                fast_len = 0;
                let n = slow_calls.len();
                let mut uncompressed: Vec<(usize, usize)> = (1..n)
                    .rev()
                    .flat_map(|age| complete(&slow_validity(cfg, slow_calls[n - 1 - age]), age))
                    .collect();
                assert_eq!(f.view_p, uncompressed, "call {k}");
                uncompressed.extend(complete(&slow_validity(cfg, k as u64), 0));
                assert_eq!(f.view_s, uncompressed, "call {k}");
                if n > 1 {
                    assert!(
                        s.view_p.len() < f.view_p.len() && s.view_s.len() < f.view_s.len(),
                        "call {k}"
                    );
                } else {
                    assert_eq!(
                        (s.view_p.len(), s.view_s.len()),
                        (f.view_p.len(), f.view_s.len())
                    );
                }
            } else {
                fast_len += 1;
                let anchor = slow_validity(cfg, *slow_calls.last().unwrap());
                let hist = if fast_len > 1 {
                    complete(&anchor, 1)
                } else {
                    Vec::new()
                };
                assert_eq!(f.view_f, [hist, complete(&anchor, 0)].concat(), "call {k}");
                if fast_len > 1 {
                    assert!(s.view_f.len() < f.view_f.len());
                } else {
                    assert_eq!(s.view_f.len(), f.view_f.len());
                }
            }
        }
        assert_ne!(full.last().unwrap().actions, small.last().unwrap().actions);
    }

    /// Explicit budgets override the ratio: 3 visual tokens per block
    /// (one per camera, round-robin) plus the instruction.
    #[test]
    fn explicit_budgets() {
        let w = weights();
        let opts = EngineOptions {
            budget: PerConsumer {
                p: Some(3),
                s: Some(0),
                f: Some(7),
            },
            ..Default::default()
        };
        let steps = run(&w, &opts, 5);
        let t_cam = w.config.tokens_per_camera();
        let visual =
            |v: &[(usize, usize)]| v.iter().filter(|e| e.0 >= 1 && e.1 < 3 * t_cam).count();
        let s3 = &steps[3];
        assert_eq!((visual(&s3.view_p), visual(&s3.view_s)), (3, 0));
        assert_eq!(s3.view_p.len(), 3 + 5);
        assert_eq!(visual(&steps[2].view_f), 7);
    }

    /// Single-frame: every call slow, no history, each call equal to the
    /// first call of a fresh episode on the same observation.
    #[test]
    fn single_frame_forgets() {
        let w = weights();
        let cfg = &w.config;
        let opts = EngineOptions {
            mode: Mode::SingleFrame,
            ..ratio(0.3)
        };
        let steps = run(&w, &opts, 5);
        for (k, st) in steps.iter().enumerate() {
            assert_eq!((st.kind, st.t), (CallKind::Slow, 8 * k));
            assert!(st.view_p.is_empty() && st.view_f.is_empty());
            assert_eq!(st.view_s, complete(&slow_validity(cfg, k as u64), 0));
            assert_eq!((st.scores_p.len(), st.scores_f.len()), (1, 2));
            let mut fresh = RefEpisode::new(&w, &opts, &prompt(cfg)).unwrap();
            let first = fresh.step(&Obs::new(cfg, k as u64).get()).unwrap();
            assert_eq!(RefStep { t: st.t, ..first }, *st, "call {k}");
        }
    }

    /// A checkpoint without an adapter runs every call slow, memory kept.
    #[test]
    fn no_adapter_means_every_call_slow() {
        let mut cfg = ModelConfig::tiny();
        cfg.adapter = None;
        let w = HostWeights::random(&cfg, 11).unwrap();
        let steps = run(&w, &EngineOptions::default(), 3);
        assert!(steps.iter().all(|s| s.kind == CallKind::Slow));
        assert_eq!(steps[2].view_p.iter().map(|e| e.0).max(), Some(2));
    }

    /// Bad observations are input errors and change nothing: interleaved
    /// with good calls, the good calls equal an episode without them.
    #[test]
    fn bad_observations_leave_the_episode_usable() {
        let w = weights();
        let cfg = &w.config;
        let clean = run(&w, &EngineOptions::default(), 4);
        let mut ep = RefEpisode::new(&w, &EngineOptions::default(), &prompt(cfg)).unwrap();
        type Spoil = fn(&mut Obs);
        let spoils: [Spoil; 8] = [
            |o| o.cams.push(true),
            |o| {
                o.cams.pop();
            },
            |o| {
                o.images.pop();
            },
            |o| o.state.push(0.0),
            |o| {
                o.noise.pop();
            },
            |o| o.images[7] = f32::NAN,
            |o| o.state[0] = f32::INFINITY,
            |o| o.noise[3] = f32::NEG_INFINITY,
        ];
        for (k, want) in clean.iter().enumerate() {
            for spoil in &spoils {
                let mut o = Obs::new(cfg, k as u64);
                spoil(&mut o);
                let e = ep.step(&o.get()).unwrap_err();
                assert!(matches!(e, EngineError::Input(_)), "{e}");
                assert_eq!(ep.t(), 8 * k);
            }
            assert_eq!(
                ep.step(&Obs::new(cfg, k as u64).get()).unwrap(),
                *want,
                "call {k}"
            );
        }
    }

    #[test]
    fn bad_episodes_are_errors() {
        let w = weights();
        let cfg = &w.config;
        let bad_opts = EngineOptions {
            v: Some(12),
            ..Default::default()
        };
        assert!(matches!(
            RefEpisode::new(&w, &bad_opts, &[]),
            Err(EngineError::Config(_))
        ));
        let long = vec![1u32; cfg.instruction_slots + 1];
        assert!(matches!(
            RefEpisode::new(&w, &EngineOptions::default(), &long),
            Err(EngineError::Input(_))
        ));
        let oov = [1, cfg.vlm.vocab as u32];
        assert!(matches!(
            RefEpisode::new(&w, &EngineOptions::default(), &oov),
            Err(EngineError::Input(_))
        ));
        // An empty prompt is fine: blocks hold only visual slots.
        let mut ep = RefEpisode::new(&w, &EngineOptions::default(), &[]).unwrap();
        assert!(ep.step(&Obs::new(cfg, 0).get()).is_ok());
    }
}
