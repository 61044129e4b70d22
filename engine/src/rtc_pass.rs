//! A pass's guided solve (real-time chunking, SPEC §10), shared by the slow
//! and the fast pass: recorded once, at the first call of the episode that
//! brings a prefix (episodes that never do pay neither its pipelines nor its
//! memory), over the pass's plain solve's Euler state, robot state and
//! statistics, so a guided call leaves its actions, and its `ā`, where a
//! plain call does. A prefix whose weights are all 0 runs the plain solve.

use std::cell::OnceCell;

use d2vla_kernels::{Dispatch, Tensor};

use crate::error::{EngineError, Result};
use crate::model::expert::ExpertSolve;
use crate::model::expert_rtc::{GuidedSolve, Shared};
use crate::model::{KvRing, Model};
use crate::options::Resolved;
use crate::rtc::{RtcOptions, RtcPrefix};

pub(crate) struct LazyGuided {
    guided: OnceCell<GuidedSolve>,
    ring: KvRing,
    entries: Tensor,
    count: Tensor,
    capacity: usize,
    steps: usize,
    options: RtcOptions,
}

impl LazyGuided {
    /// The guided solve of a pass whose plain solve reads `ring` through the
    /// view `(entries, count, capacity)`.
    pub fn new(
        o: &Resolved,
        ring: &KvRing,
        (entries, count, capacity): (&Tensor, &Tensor, usize),
    ) -> Self {
        LazyGuided {
            guided: OnceCell::new(),
            ring: ring.clone(),
            entries: entries.clone(),
            count: count.clone(),
            capacity,
            steps: o.steps,
            options: o.rtc,
        }
    }

    /// Writes the call's prefix (recording the guided solve first, once);
    /// whether the call runs it (`false`: every weight is 0, the plain solve).
    pub fn prepare(
        &self,
        model: &Model,
        solve: &ExpertSolve,
        prefix: &RtcPrefix<'_>,
    ) -> Result<bool> {
        let cfg = &model.config;
        prefix.check(cfg.action_horizon, cfg.action_dim)?;
        let weights = prefix.weights(cfg.action_horizon, self.options.schedule);
        if weights.iter().all(|&w| w == 0.0) {
            return Ok(false);
        }
        if self.guided.get().is_none() {
            let shared = Shared {
                x: &solve.x,
                state: &solve.state,
                a_sum: Some(&solve.a_sum),
            };
            let view = (&self.entries, &self.count, self.capacity);
            let g =
                GuidedSolve::sharing(model, &self.ring, view, self.steps, self.options, shared)?;
            let _ = self.guided.set(g);
        }
        let g = self
            .guided
            .get()
            .ok_or_else(|| EngineError::Internal("the guided solve was not recorded".into()))?;
        g.set_prefix(model, prefix)?;
        Ok(true)
    }

    /// The guided solve's dispatches, once recorded.
    pub fn dispatches(&self) -> Option<Vec<&Dispatch>> {
        self.guided.get().map(|g| g.dispatch_list().collect())
    }

    /// Device bytes, once recorded.
    pub fn bytes(&self) -> u64 {
        self.guided.get().map_or(0, GuidedSolve::bytes)
    }
}
