//! The episode's memories on the GPU (SPEC §3, §4): the slow memory — a
//! ring of `N_slow` complete blocks, read by the prefill (consumer `p`) and
//! the slow solve (`s`) — and the fast FIFO of `N_fast` refined blocks, read
//! by the fast solve (`f`).
//!
//! A memory holds its blocks' K/V ([`KvRing`]), their slot validity, which
//! slots hold blocks (oldest first), and its consumers: each with its scores
//! `[slots, L, P]`, its read-view spec and buffers, and a kept staging
//! buffer to read its scores back (traces) without creating any per call.
//! Eviction, insertion and clearing move slot indices only; stored blocks
//! are never copied or recomputed.

use std::collections::VecDeque;

use d2vla_kernels::select::{BlockShape, Budget, ViewBuffers, ViewSpec};
use d2vla_kernels::{DType, Gpu, Readback, Tensor};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::model::KvRing;

/// Blocks in a ring of slots: K/V, validity, and the slots in use, oldest
/// first.
pub(crate) struct Blocks {
    pub ring: KvRing,
    /// Slot validity u32 `[slots, P]`, as the selection kernels read it.
    pub validity: Tensor,
    order: VecDeque<usize>,
    valid_host: Vec<Vec<bool>>,
}

impl Blocks {
    fn new(gpu: &Gpu, cfg: &ModelConfig, slots: usize) -> Result<Self> {
        Ok(Blocks {
            ring: KvRing::new(gpu, cfg, slots)?,
            validity: Tensor::zeros(gpu, &[slots, cfg.block_len()], DType::U32)?,
            order: VecDeque::new(),
            valid_host: vec![vec![false; cfg.block_len()]; slots],
        })
    }

    /// Where the next block goes when at most `capacity − 1` of the newest
    /// stay: the history it joins (oldest first) and a free slot. Changes
    /// nothing: [`Blocks::store`] commits.
    pub fn next_slot(&self) -> (Vec<usize>, usize) {
        let keep = self.ring.slots - 1;
        let evict = self.order.len().saturating_sub(keep);
        let history: Vec<usize> = self.order.iter().skip(evict).copied().collect();
        let free = (0..self.ring.slots)
            .find(|s| !history.contains(s))
            .expect("a ring keeps a free slot");
        (history, free)
    }

    /// Writes a block's validity into `slot` on the GPU (before the pass
    /// that reads it).
    pub fn write_validity(&self, gpu: &Gpu, slot: usize, valid: &[bool]) -> Result<()> {
        let words: Vec<u32> = valid.iter().map(|&v| v as u32).collect();
        Ok(self
            .validity
            .write_u32_at(gpu, slot * valid.len(), &words)?)
    }

    /// After the pass: evicts down to `capacity − 1` blocks and stores the
    /// new one (written into `slot`) as the newest.
    pub fn store(&mut self, slot: usize, valid: Vec<bool>) {
        while self.order.len() >= self.ring.slots {
            self.order.pop_front();
        }
        self.order.push_back(slot);
        self.valid_host[slot] = valid;
    }

    pub fn clear(&mut self) {
        self.order.clear();
    }

    /// The newest block's slot.
    pub fn newest(&self) -> Option<usize> {
        self.order.back().copied()
    }

    /// A stored block's validity.
    pub fn valid(&self, slot: usize) -> &[bool] {
        &self.valid_host[slot]
    }

    /// Slots oldest first.
    pub fn order(&self) -> &VecDeque<usize> {
        &self.order
    }

    /// A view as (block age, slot) entries from its count and entries words
    /// (as the readout brought them back), ages from the blocks stored now.
    pub fn view(&self, count: &[u32], entries: &[u32]) -> Result<Vec<(usize, usize)>> {
        let n = count.first().copied().unwrap_or(0) as usize;
        if 2 * n > entries.len() {
            return Err(EngineError::Gpu(d2vla_kernels::Error::Readback(format!(
                "view count {n} exceeds the {} entries held",
                entries.len() / 2
            ))));
        }
        Ok(entries[..2 * n]
            .chunks(2)
            .map(|e| (self.age(e[0]), e[1] as usize))
            .collect())
    }

    /// Age of the block in `slot` (newest 0), or `usize::MAX` if none.
    fn age(&self, slot: u32) -> usize {
        self.order
            .iter()
            .rev()
            .position(|&s| s as u32 == slot)
            .unwrap_or(usize::MAX)
    }

    fn bytes(&self) -> u64 {
        self.ring.layers.iter().map(|t| t.bytes()).sum::<u64>() + self.validity.bytes()
    }
}

/// A consumer of a memory (`p`, `s` or `f`): its scores over the memory's
/// slots, its read view, and a kept staging buffer for its scores (the
/// view comes back with the call's actions: [`crate::readout`]).
pub(crate) struct Consumer {
    /// `[slots, L, P]` f32.
    pub scores: Tensor,
    pub spec: ViewSpec,
    pub view: ViewBuffers,
    scores_rb: Readback,
}

impl Consumer {
    /// `current`: whether the view ends with the call's own block (`s`, `f`).
    fn new(
        gpu: &Gpu,
        cfg: &ModelConfig,
        slots: usize,
        current: bool,
        budget: Budget,
    ) -> Result<Self> {
        let block = BlockShape {
            cameras: cfg.cameras,
            tokens: cfg.tokens_per_camera(),
            instruction_slots: cfg.instruction_slots,
        };
        let spec = ViewSpec::new(block, cfg.vlm.depth, slots, slots - 1, current, budget)?;
        let view = ViewBuffers::new(gpu, &spec)?;
        let scores = Tensor::zeros(gpu, &[slots, cfg.vlm.depth, cfg.block_len()], DType::F32)?;
        Ok(Consumer {
            scores_rb: Readback::new(gpu, &scores)?,
            scores,
            spec,
            view,
        })
    }

    /// Entries the view can hold.
    pub fn capacity(&self) -> usize {
        self.spec.max_len()
    }

    /// Tells the selection which blocks the next view reads: `history`
    /// (slots, oldest first) and the current block's slot.
    pub fn set_blocks(&self, gpu: &Gpu, history: &[usize], current: Option<usize>) -> Result<()> {
        Ok(self.view.set_blocks(gpu, &self.spec, history, current)?)
    }

    /// Scores by block age (newest first), each `[L][P]`.
    fn read_scores(&self, gpu: &Gpu, blocks: &Blocks) -> Result<Vec<Vec<Vec<f32>>>> {
        let all = self.scores.to_vec_with(gpu, &self.scores_rb)?;
        let [_, l, p] = self.scores.shape() else {
            return Err(EngineError::Internal("scores must be [slots, L, P]".into()));
        };
        let (l, p) = (*l, *p);
        Ok(blocks
            .order
            .iter()
            .rev()
            .map(|&slot| {
                (0..l)
                    .map(|li| all[(slot * l + li) * p..(slot * l + li + 1) * p].to_vec())
                    .collect()
            })
            .collect())
    }

    fn bytes(&self) -> u64 {
        self.view.blocks.bytes() + self.view.entries.bytes() + self.view.count.bytes()
    }
}

/// The read budget of a consumer: its ratio (or token budget), or the whole
/// memory where selection is off (full-kv, single-frame).
pub(crate) fn budget(select: bool, ratio: f64, tokens: Option<usize>) -> Budget {
    Budget {
        ratio: if select { ratio } else { 1.0 },
        tokens,
    }
}

/// The slow memory `Q_slow`: `N_slow` complete blocks, read by `p` and `s`.
pub(crate) struct SlowMemory {
    pub blocks: Blocks,
    pub p: Consumer,
    pub s: Consumer,
}

impl SlowMemory {
    pub fn new(gpu: &Gpu, cfg: &ModelConfig, slots: usize, p: Budget, s: Budget) -> Result<Self> {
        Ok(SlowMemory {
            blocks: Blocks::new(gpu, cfg, slots)?,
            p: Consumer::new(gpu, cfg, slots, false, p)?,
            s: Consumer::new(gpu, cfg, slots, true, s)?,
        })
    }

    /// `p` and `s` scores by age.
    pub fn read_scores(&self, gpu: &Gpu) -> Result<[Vec<Vec<Vec<f32>>>; 2]> {
        Ok([
            self.p.read_scores(gpu, &self.blocks)?,
            self.s.read_scores(gpu, &self.blocks)?,
        ])
    }

    /// K/V and validity; the views' buffers; the scores.
    pub fn bytes(&self) -> (u64, u64, u64) {
        (
            self.blocks.bytes(),
            self.p.bytes() + self.s.bytes(),
            self.p.scores.bytes() + self.s.scores.bytes(),
        )
    }
}

/// The fast FIFO `Q_fast`: `N_fast` refined blocks of the current anchor,
/// read by `f`. Cleared by every slow call.
pub(crate) struct FastMemory {
    pub blocks: Blocks,
    pub f: Consumer,
}

impl FastMemory {
    pub fn new(gpu: &Gpu, cfg: &ModelConfig, slots: usize, f: Budget) -> Result<Self> {
        Ok(FastMemory {
            blocks: Blocks::new(gpu, cfg, slots)?,
            f: Consumer::new(gpu, cfg, slots, true, f)?,
        })
    }

    pub fn read_scores(&self, gpu: &Gpu) -> Result<Vec<Vec<Vec<f32>>>> {
        self.f.read_scores(gpu, &self.blocks)
    }

    /// K/V and validity; the view's buffers; the scores.
    pub fn bytes(&self) -> (u64, u64, u64) {
        (self.blocks.bytes(), self.f.bytes(), self.f.scores.bytes())
    }
}
