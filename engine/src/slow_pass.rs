//! The slow pass (SPEC §5 slow step; `reference::episode` `slow_call`): a
//! full VLM pass that stores a complete block in the slow memory.
//!
//! SigLIP → zero the new slot's `p`/`s` scores → Read(p) over the kept
//! history → VLM prefill of the current block into the new slot (attending
//! to the view) → `p`-score EMA (the view's entries, then the new block from
//! its own `ā`) → Read(s) over the history ⊕ the new block → Euler solve →
//! `s`-score EMA. After the submission the block joins the slow memory
//! (evicting the oldest) and the fast FIFO is cleared.
//!
//! Recorded once when the episode starts; a call writes its inputs (images,
//! the block's validity and prompt, the slot, the views' block lists, the
//! noise and state) and replays it.
//!
//! Scores are kept only where a later read uses them ([`scores_read`]):
//! otherwise (full-kv, single-frame) a call replays
//! neither the consumer's statistics `ā` nor its score EMA and zeroing,
//! unless the episode asks for them ([`SlowPass::keep_scores`]: traces).

use std::cell::Cell;

use d2vla_kernels::score::{self, Scale};
use d2vla_kernels::select::{self, BlockShape, Budget};
use d2vla_kernels::{Dispatch, Tensor};

use crate::config::ModelConfig;
use crate::error::Result;
use crate::memory::{budget, FastMemory, SlowMemory};
use crate::model::expert::ExpertSolve;
use crate::model::prefill::Prefill;
use crate::model::siglip::Siglip;
use crate::model::Model;
use crate::options::Resolved;
use crate::rtc::RtcPrefix;
use crate::rtc_pass::LazyGuided;

/// The slow pass's stages, each a recorded block or kernel.
pub(crate) struct SlowPass {
    /// Zero the new slot's `p` and `s` scores (a new block's start at 0).
    zero_scores: [Dispatch; 2],
    /// Read(p): the prefill's view of the kept history.
    read_p: Dispatch,
    prefill: Prefill,
    /// `1 / (heads × valid tokens)`: the prefill's `ā` mean, per call.
    prefill_scale: Tensor,
    /// The `p` EMA of the view's entries, then of the new block.
    update_p: [Dispatch; 2],
    /// Read(s): the solve's view of the history ⊕ the new block.
    read_s: Dispatch,
    solve: ExpertSolve,
    /// The guided solve of real-time chunking (SPEC §10).
    guided: LazyGuided,
    update_s: Dispatch,
    /// Whether a later read uses the `p` and the `s` scores.
    read: [bool; 2],
    /// Scores kept on request even where no read uses them (traces).
    forced: Cell<bool>,
}

/// Whether a consumer's scores are ever read again. Only its own selection
/// in a later call reads them, and it reads nothing of them where selection
/// is off (single-frame) or the budget covers every visual slot (SPEC §4:
/// ratio 1.0 keeps every valid slot whatever the scores — full-kv).
pub(crate) fn scores_read(cfg: &ModelConfig, select: bool, budget: Budget) -> Result<bool> {
    let shape = BlockShape {
        cameras: cfg.cameras,
        tokens: cfg.tokens_per_camera(),
        instruction_slots: cfg.instruction_slots,
    };
    Ok(select && select::block_budget(&shape, budget)? < shape.visual())
}

/// A prepared slow call: its step, the new block's slot and validity.
pub(crate) struct SlowCall {
    pub t: usize,
    slot: usize,
    valid: Vec<bool>,
    /// The call runs the guided solve.
    pub guided: bool,
}

impl SlowPass {
    pub fn new(model: &Model, o: &Resolved, siglip: &Siglip, slow: &SlowMemory) -> Result<Self> {
        let (cfg, k) = (&model.config, &model.kernels);
        let (p, s, blocks) = (&slow.p, &slow.s, &slow.blocks);
        let read = [
            scores_read(cfg, o.select, budget(o.select, o.ratio.p, o.budget.p))?,
            scores_read(cfg, o.select, budget(o.select, o.ratio.s, o.budget.s))?,
        ];
        let prefill = Prefill::new(
            model,
            &blocks.ring,
            &p.view.entries,
            &p.view.count,
            p.capacity(),
            Some(&siglip.tokens),
            read[0],
        )?;
        let solve = ExpertSolve::new(
            model,
            &blocks.ring,
            &s.view.entries,
            &s.view.count,
            s.capacity(),
            o.steps,
            read[1],
        )?;
        let prefill_scale = model.f32(&[1])?;
        let by_prefill = Scale::Tensor {
            values: &prefill_scale,
            index: 0,
        };
        let by_solve = Scale::Fixed(score::mean_scale(
            cfg.expert.heads,
            cfg.suffix_len(),
            o.steps,
        )?);
        let select_view = |c: &crate::memory::Consumer| {
            select::select(
                k,
                &c.spec,
                &c.scores,
                &blocks.validity,
                &c.view.blocks,
                &c.view.entries,
                &c.view.count,
            )
        };
        let update_p = [
            score::ema(
                k,
                &p.scores,
                &prefill.a_sum,
                &p.view.entries,
                &p.view.count,
                o.rho,
                by_prefill,
            )?,
            score::ema_block(
                k,
                &p.scores,
                &prefill.a_sum,
                prefill.view_capacity,
                &blocks.validity,
                &p.view.blocks,
                1,
                o.rho,
                by_prefill,
            )?,
        ];
        Ok(SlowPass {
            zero_scores: [
                score::zero_block(k, &p.scores, &p.view.blocks, 1)?,
                score::zero_block(k, &s.scores, &s.view.blocks, 1)?,
            ],
            read_p: select_view(p)?,
            update_p,
            read_s: select_view(s)?,
            update_s: score::ema(
                k,
                &s.scores,
                &solve.a_sum,
                &s.view.entries,
                &s.view.count,
                o.rho,
                by_solve,
            )?,
            prefill,
            prefill_scale,
            guided: LazyGuided::new(
                o,
                &blocks.ring,
                (&s.view.entries, &s.view.count, s.capacity()),
            ),
            solve,
            read,
            forced: Cell::new(false),
        })
    }

    /// Keeps the `p` and `s` scores (their statistics, EMA and zeroing) in
    /// every call from now on, read or not (traces report them, SPEC §9);
    /// `false` goes back to keeping them only where read.
    pub fn keep_scores(&self, on: bool) {
        self.forced.set(on);
    }

    /// Whether the calls keep the `p` and the `s` scores.
    fn kept(&self) -> [bool; 2] {
        self.read.map(|r| r || self.forced.get())
    }

    /// Writes the call's inputs (the images are SigLIP's, written by the
    /// episode): the new block's slot, validity and prompt, the views'
    /// block lists, the prefill's `ā` scale, the noise and the state.
    /// Changes no memory: [`SlowPass::commit`] does, after the submission.
    #[allow(clippy::too_many_arguments)]
    pub fn prepare(
        &self,
        model: &Model,
        slow: &SlowMemory,
        t: usize,
        camera_available: &[bool],
        prompt: &[u32],
        noise: &[f32],
        state: &[f32],
        rtc: Option<&RtcPrefix<'_>>,
    ) -> Result<SlowCall> {
        let (cfg, gpu) = (&model.config, model.gpu());
        let (history, slot) = slow.blocks.next_slot();
        let tokens = cfg.tokens_per_camera();
        let mut valid: Vec<bool> = camera_available
            .iter()
            .flat_map(|&c| std::iter::repeat_n(c, tokens))
            .collect();
        valid.extend((0..cfg.instruction_slots).map(|i| i < prompt.len()));
        let n_valid = valid.iter().filter(|&&v| v).count();
        self.prefill.set_block(model, slot, &valid, prompt)?;
        slow.blocks.write_validity(gpu, slot, &valid)?;
        slow.p.set_blocks(gpu, &history, Some(slot))?;
        slow.s.set_blocks(gpu, &history, Some(slot))?;
        self.solve.set_inputs(model, noise, state)?;
        let guided = match rtc {
            Some(prefix) => self.guided.prepare(model, &self.solve, prefix)?,
            None => false,
        };
        let [p, s] = self.kept();
        if p {
            self.prefill_scale
                .write_f32(gpu, &[score::mean_scale(cfg.vlm.heads, n_valid, 1)?])?;
            self.prefill.clear_stats(model)?;
        }
        if s {
            self.solve.clear_stats(model)?;
        }
        Ok(SlowCall {
            t,
            slot,
            valid,
            guided,
        })
    }

    /// The call's dispatches by stage, in order.
    pub fn stages<'a>(
        &'a self,
        siglip: &'a Siglip,
        guided: bool,
    ) -> Vec<(&'static str, Vec<&'a Dispatch>)> {
        let [p, s] = self.kept();
        let zero = [p, s].into_iter().zip(&self.zero_scores);
        let kept = |on: bool, ds: &'a [Dispatch]| ds.iter().filter(move |_| on);
        vec![
            (
                "scores and read view p",
                zero.filter(|(on, _)| *on)
                    .map(|(_, d)| d)
                    .chain([&self.read_p])
                    .collect(),
            ),
            ("siglip", siglip.dispatches().collect()),
            ("vlm prefill", self.prefill.dispatch_list(p).collect()),
            (
                "scores p, read view s",
                kept(p, &self.update_p).chain([&self.read_s]).collect(),
            ),
            (
                "expert solve",
                match (guided, self.guided.dispatches()) {
                    (true, Some(g)) => g,
                    _ => self.solve.dispatch_list(s).collect(),
                },
            ),
            (
                "scores s",
                kept(s, std::slice::from_ref(&self.update_s)).collect(),
            ),
        ]
    }

    /// After the submission: the block joins the slow memory, the fast FIFO
    /// (refinements of the previous anchor) is cleared. The actions come
    /// back through the episode's readout.
    pub fn commit(&self, slow: &mut SlowMemory, fast: &mut FastMemory, call: SlowCall) {
        slow.blocks.store(call.slot, call.valid);
        fast.blocks.clear();
    }

    /// The solve, whose Euler state holds the call's actions.
    pub fn solve(&self) -> &ExpertSolve {
        &self.solve
    }

    /// Dispatches recorded for the pass (SigLIP not included), the score
    /// work included whether a call replays it or not.
    pub fn recorded(&self) -> usize {
        2 + 1 + self.prefill.dispatches(true) + 2 + 1 + self.solve.dispatches(true) + 1
    }

    /// Device bytes of the pass's own buffers.
    pub fn bytes(&self) -> u64 {
        self.prefill.bytes() + self.solve.bytes() + self.prefill_scale.bytes() + self.guided.bytes()
    }
}
