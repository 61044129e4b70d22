//! The fast pass (SPEC §5 fast step; `reference::episode` `fast_call`): no
//! VLM pass; the adapter refines the newest slow block (the anchor, stored
//! complete at `t_s`) with the current images into the fast FIFO.
//!
//! SigLIP → zero the new FIFO slot's `f` scores → adapter (anchor → FIFO
//! slot) → Read(f) over the FIFO's history ⊕ the refined block → Euler
//! solve → `f`-score EMA. After the submission the refined block joins the
//! FIFO (evicting the oldest).
//!
//! Recorded once when the episode starts; a call writes its inputs (images,
//! δ, camera availability, the anchor's validity, the slots, the view's
//! block list, the noise and state) and replays it. The `f` scores are kept
//! only where a later read uses them ([`crate::slow_pass::scores_read`]:
//! not in full-kv) or on request (traces).

use std::cell::Cell;

use d2vla_kernels::score::{self, Scale};
use d2vla_kernels::{select, Dispatch};

use crate::error::{EngineError, Result};
use crate::memory::{FastMemory, SlowMemory};
use crate::model::adapter::Adapter;
use crate::model::expert::ExpertSolve;
use crate::model::siglip::Siglip;
use crate::model::Model;
use crate::options::Resolved;
use crate::rtc::RtcPrefix;
use crate::rtc_pass::LazyGuided;

/// The fast pass's stages, each a recorded block or kernel.
pub(crate) struct FastPass {
    /// Zero the new FIFO slot's `f` scores.
    zero_scores: Dispatch,
    adapter: Adapter,
    /// Read(f): the solve's view of the FIFO's history ⊕ the refined block.
    read_f: Dispatch,
    solve: ExpertSolve,
    /// The guided solve of real-time chunking (SPEC §10): over the refined
    /// block's view, as the plain solve.
    guided: LazyGuided,
    update_f: Dispatch,
    /// Whether a later read uses the `f` scores.
    read: bool,
    /// Scores kept on request even where no read uses them (traces).
    forced: Cell<bool>,
}

/// A prepared fast call: its step, the refined block's FIFO slot and
/// validity (the anchor's).
pub(crate) struct FastCall {
    pub t: usize,
    slot: usize,
    valid: Vec<bool>,
    /// The call runs the guided solve.
    pub guided: bool,
}

impl FastPass {
    pub fn new(
        model: &Model,
        o: &Resolved,
        siglip: &Siglip,
        slow: &SlowMemory,
        fast: &FastMemory,
    ) -> Result<Self> {
        let (cfg, k) = (&model.config, &model.kernels);
        let (f, blocks) = (&fast.f, &fast.blocks);
        let adapter = Adapter::new(model, &siglip.tokens, &slow.blocks.ring, &blocks.ring)?;
        let read = crate::slow_pass::scores_read(
            cfg,
            o.select,
            crate::memory::budget(o.select, o.ratio.f, o.budget.f),
        )?;
        let solve = ExpertSolve::new(
            model,
            &blocks.ring,
            &f.view.entries,
            &f.view.count,
            f.capacity(),
            o.steps,
            read,
        )?;
        let by_solve = Scale::Fixed(score::mean_scale(
            cfg.expert.heads,
            cfg.suffix_len(),
            o.steps,
        )?);
        let guided = LazyGuided::new(
            o,
            &blocks.ring,
            (&f.view.entries, &f.view.count, f.capacity()),
        );
        Ok(FastPass {
            guided,
            zero_scores: score::zero_block(k, &f.scores, &f.view.blocks, 1)?,
            read_f: select::select(
                k,
                &f.spec,
                &f.scores,
                &blocks.validity,
                &f.view.blocks,
                &f.view.entries,
                &f.view.count,
            )?,
            update_f: score::ema(
                k,
                &f.scores,
                &solve.a_sum,
                &f.view.entries,
                &f.view.count,
                o.rho,
                by_solve,
            )?,
            adapter,
            solve,
            read,
            forced: Cell::new(false),
        })
    }

    /// Keeps the `f` scores in every call from now on, read or not
    /// (traces); `false` goes back to keeping them only where read.
    pub fn keep_scores(&self, on: bool) {
        self.forced.set(on);
    }

    fn kept(&self) -> bool {
        self.read || self.forced.get()
    }

    /// Writes the call's inputs (the images are SigLIP's, written by the
    /// episode): the anchor and FIFO slots, δ, the cameras available now,
    /// the anchor's validity (the refined block keeps it), the view's block
    /// list, the noise and the state. Changes no memory:
    /// [`FastPass::commit`] does, after the submission.
    #[allow(clippy::too_many_arguments)]
    pub fn prepare(
        &self,
        model: &Model,
        o: &Resolved,
        slow: &SlowMemory,
        fast: &FastMemory,
        (t, t_s): (usize, usize),
        camera_available: &[bool],
        noise: &[f32],
        state: &[f32],
        rtc: Option<&RtcPrefix<'_>>,
    ) -> Result<FastCall> {
        let gpu = model.gpu();
        // The anchor K_c(t_s): the newest slow block, stored complete at t_s.
        let anchor = slow.blocks.newest().ok_or_else(no_anchor)?;
        let (history, slot) = fast.blocks.next_slot();
        // δ = (t − t_s)/V, t_s the anchor's step (SPEC §5).
        let delta = ((t - t_s) as f64 / o.v as f64) as f32;
        let valid = slow.blocks.valid(anchor).to_vec();
        self.adapter
            .set_inputs(model, (anchor, slot), delta, camera_available, &valid)?;
        fast.blocks.write_validity(gpu, slot, &valid)?;
        fast.f.set_blocks(gpu, &history, Some(slot))?;
        self.solve.set_inputs(model, noise, state)?;
        let guided = match rtc {
            Some(prefix) => self.guided.prepare(model, &self.solve, prefix)?,
            None => false,
        };
        if self.kept() {
            self.solve.clear_stats(model)?;
        }
        Ok(FastCall {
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
        let f = self.kept();
        let kept = |d: &'a Dispatch| if f { vec![d] } else { Vec::new() };
        vec![
            ("scores f", kept(&self.zero_scores)),
            ("siglip", siglip.dispatches().collect()),
            ("adapter", self.adapter.dispatch_list().collect()),
            ("read view f", vec![&self.read_f]),
            (
                "expert solve",
                match (guided, self.guided.dispatches()) {
                    (true, Some(g)) => g,
                    _ => self.solve.dispatch_list(f).collect(),
                },
            ),
            ("scores f", kept(&self.update_f)),
        ]
    }

    /// After the submission: the refined block joins the FIFO. The actions
    /// come back through the episode's readout.
    pub fn commit(&self, fast: &mut FastMemory, call: FastCall) {
        fast.blocks.store(call.slot, call.valid);
    }

    /// The solve, whose Euler state holds the call's actions.
    pub fn solve(&self) -> &ExpertSolve {
        &self.solve
    }

    /// Dispatches recorded for the pass (SigLIP not included), the score
    /// work included whether a call replays it or not.
    pub fn recorded(&self) -> usize {
        1 + self.adapter.dispatches() + 1 + self.solve.dispatches(true) + 1
    }

    /// Device bytes of the pass's own buffers.
    pub fn bytes(&self) -> u64 {
        self.adapter.bytes() + self.solve.bytes() + self.guided.bytes()
    }
}

/// An invariant of the schedule, not an input: the first call of an
/// episode is slow, so a fast call always has an anchor.
fn no_anchor() -> EngineError {
    EngineError::Internal("a fast call needs a slow anchor".into())
}
