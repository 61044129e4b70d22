//! A ring of stored observation blocks on the GPU: per layer, raw (pre-RoPE)
//! keys and values of `slots` complete blocks (SPEC §2). The slow memory and
//! the fast FIFO are each one ring; the engine moves ring indices, the
//! blocks themselves never move.
//!
//! Layer `l`'s tensor holds `K [slots, P, nkv, dh]` then `V` in the same
//! layout, so a block's K (or V) of one layer is one contiguous `[P, kv]`
//! range: the prefill's K/V projections write there directly, the adapter's
//! fused residual reads an anchor and writes a refined block there.

use d2vla_kernels::attention::RingLayout;
use d2vla_kernels::{DType, Gpu, Offset, SlotOffset, Tensor};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};

/// One `Vec` per layer (a block's K or V).
pub type LayerRows = Vec<Vec<f32>>;

#[derive(Clone)]
pub struct KvRing {
    pub layers: Vec<Tensor>,
    pub slots: usize,
    /// Positions per block, `P`.
    pub positions: usize,
    /// `nkv·dh`.
    pub kv: usize,
}

impl KvRing {
    pub fn new(gpu: &Gpu, cfg: &ModelConfig, slots: usize) -> Result<Self> {
        if slots == 0 {
            return Err(EngineError::Config(
                "a KV ring needs at least one slot".into(),
            ));
        }
        let (positions, kv) = (cfg.block_len(), cfg.kv_width());
        let layers = (0..cfg.vlm.depth)
            .map(|_| Tensor::zeros(gpu, &[2 * slots * positions * kv], DType::F32))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(KvRing {
            layers,
            slots,
            positions,
            kv,
        })
    }

    /// Bytes one ring of `slots` takes for `cfg`.
    pub fn planned_bytes(cfg: &ModelConfig, slots: usize) -> u64 {
        (cfg.vlm.depth * 2 * slots * cfg.block_len() * cfg.kv_width() * 4) as u64
    }

    pub fn layout(&self) -> RingLayout {
        RingLayout {
            slots: self.slots,
            positions: self.positions,
            k_offset: 0,
            v_offset: self.v_base(),
        }
    }

    fn v_base(&self) -> usize {
        self.slots * self.positions * self.kv
    }

    /// Elements of one block's K (or V) in one layer: `P·kv`.
    pub fn block(&self) -> usize {
        self.positions * self.kv
    }

    fn check_slot(&self, slot: usize) -> Result<()> {
        if slot >= self.slots {
            return Err(EngineError::Input(format!(
                "ring slot {slot} out of range (the ring has {})",
                self.slots
            )));
        }
        Ok(())
    }

    /// Element offset of slot `slot`'s keys in every layer's tensor.
    pub fn k_offset(&self, slot: usize) -> usize {
        slot * self.block()
    }

    /// Element offset of slot `slot`'s values.
    pub fn v_offset(&self, slot: usize) -> usize {
        self.v_base() + slot * self.block()
    }

    /// The keys of the slot named by `table[word]`, read when the dispatch
    /// runs: one recording serves every slot.
    pub fn k_at<'a>(&self, table: &'a Tensor, word: u32) -> Offset<'a> {
        self.slot_at(table, word, self.k_offset(0))
    }

    /// The values of the slot named by `table[word]`.
    pub fn v_at<'a>(&self, table: &'a Tensor, word: u32) -> Offset<'a> {
        self.slot_at(table, word, self.v_offset(0))
    }

    fn slot_at<'a>(&self, table: &'a Tensor, word: u32, base: usize) -> Offset<'a> {
        Offset::Slot(SlotOffset {
            table,
            word,
            stride: self.block(),
            base,
            slots: self.slots,
        })
    }

    /// Writes a block's per-layer K and V (`[L][P·kv]` each) into `slot`.
    pub fn write_slot(&self, gpu: &Gpu, slot: usize, k: &[Vec<f32>], v: &[Vec<f32>]) -> Result<()> {
        self.check_slot(slot)?;
        if k.len() != self.layers.len() || v.len() != self.layers.len() {
            return Err(EngineError::Input(format!(
                "a block has {} layers of K/V, got {} and {}",
                self.layers.len(),
                k.len(),
                v.len()
            )));
        }
        for (l, t) in self.layers.iter().enumerate() {
            if k[l].len() != self.block() || v[l].len() != self.block() {
                return Err(EngineError::Input(format!(
                    "layer {l}: K/V must hold P·kv = {} values",
                    self.block()
                )));
            }
            t.write_f32_at(gpu, self.k_offset(slot), &k[l])?;
            t.write_f32_at(gpu, self.v_offset(slot), &v[l])?;
        }
        Ok(())
    }

    /// Reads slot `slot`'s per-layer K and V back (tests, traces).
    pub fn read_slot(&self, gpu: &Gpu, slot: usize) -> Result<(LayerRows, LayerRows)> {
        self.check_slot(slot)?;
        let (mut ks, mut vs) = (Vec::new(), Vec::new());
        for t in &self.layers {
            let all = t.to_vec(gpu)?;
            let (k, v) = (self.k_offset(slot), self.v_offset(slot));
            ks.push(all[k..k + self.block()].to_vec());
            vs.push(all[v..v + self.block()].to_vec());
        }
        Ok((ks, vs))
    }
}
