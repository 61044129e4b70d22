//! The model's plan without a device: every buffer the blocks allocate, its
//! size, and whether it must fit one storage binding, checked against an
//! adapter's limits; and the analytical FLOPs of each block (SPEC §8). This is
//! how the `pi05` preset is sized and checked on a machine that cannot run it.
//!
//! The shapes here are the ones `siglip.rs`, `prefill.rs`, `expert.rs`,
//! `adapter.rs` and `kv.rs` allocate (one instance of each block), plus the
//! read views a caller gives the prefill and the expert.

use d2vla_kernels::DType;

use super::weights;
use crate::config::ModelConfig;
use crate::error::{EngineError, Result};

/// The sizes a plan is made for.
#[derive(Clone, Copy, Debug)]
pub struct PlanOptions {
    pub matmul_dtype: DType,
    /// Slow-memory blocks (`N_slow`) and fast FIFO blocks (`N_fast`).
    pub slow_slots: usize,
    pub fast_slots: usize,
    pub steps: usize,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            matmul_dtype: DType::BF16,
            slow_slots: 4,
            fast_slots: 2,
            steps: 10,
        }
    }
}

/// One device buffer of the plan.
#[derive(Clone, Debug)]
pub struct PlannedBuffer {
    pub block: &'static str,
    pub name: String,
    pub bytes: u64,
    /// Tensors that may be split into parts (weights) only need each row
    /// to fit a binding; every other buffer is bound whole.
    pub splittable: bool,
}

#[derive(Clone, Debug)]
pub struct Plan {
    pub buffers: Vec<PlannedBuffer>,
}

fn f32_bytes(shape: &[usize]) -> u64 {
    // Tensors round their buffers up to 16 bytes.
    ((shape.iter().product::<usize>() * 4) as u64)
        .max(16)
        .next_multiple_of(16)
}

/// A block's buffers as (name, shape).
type Buffers = Vec<(String, Vec<usize>)>;

fn named(list: Vec<(&str, Vec<usize>)>) -> Buffers {
    list.into_iter().map(|(n, s)| (n.to_string(), s)).collect()
}

fn siglip_buffers(cfg: &ModelConfig) -> Buffers {
    let (v, m) = (&cfg.vision, cfg.cameras * cfg.tokens_per_camera());
    named(vec![
        ("images", vec![cfg.cameras, 3, v.image_size, v.image_size]),
        ("patches", vec![m, 3 * v.patch_size * v.patch_size]),
        ("position embedding per camera", vec![m, v.width]),
        ("x", vec![m, v.width]),
        ("h", vec![m, v.width]),
        ("q|k|v", vec![m, 3 * v.width]),
        ("attn", vec![m, v.width]),
        ("mlp", vec![m, v.mlp]),
        ("tokens", vec![m, cfg.vlm.width]),
    ])
}

fn prefill_buffers(cfg: &ModelConfig, opts: &PlanOptions) -> Buffers {
    let (g, p) = (&cfg.vlm, cfg.block_len());
    let cap_p = (opts.slow_slots - 1) * p;
    let keys = cap_p + p;
    named(vec![
        ("x", vec![p, g.width]),
        ("h", vec![p, g.width]),
        ("q", vec![p, g.heads * g.head_dim]),
        ("attn", vec![p, g.heads * g.head_dim]),
        ("lse", vec![p, g.heads]),
        ("mlp", vec![p, g.mlp]),
        ("ids", vec![cfg.instruction_slots]),
        ("prompt rows", vec![cfg.instruction_slots, g.width]),
        ("own_rank", vec![p]),
        ("a_sum", vec![g.depth, keys]),
        ("rope", vec![keys, g.head_dim]),
        ("view", vec![cap_p.max(1), 2]),
    ])
}

fn expert_buffers(cfg: &ModelConfig, opts: &PlanOptions) -> Buffers {
    let (e, s_len, kv) = (&cfg.expert, cfg.suffix_len(), cfg.kv_width());
    let (we, steps) = (e.width, opts.steps);
    let cap_e = opts.slow_slots.max(opts.fast_slots) * cfg.block_len();
    let keys_e = cap_e + s_len;
    let mut list = named(vec![
        ("tau", vec![steps]),
        ("freqs", vec![we / 2]),
        ("sinusoid", vec![steps, we]),
        ("time hidden", vec![steps, we]),
        ("time condition", vec![steps, we]),
        ("x", vec![s_len, cfg.action_dim]),
        ("state", vec![1, cfg.action_dim]),
        ("state token", vec![1, we]),
        ("suffix", vec![s_len, we]),
        ("h", vec![s_len, we]),
        ("q", vec![s_len, e.heads * e.head_dim]),
        ("own K/V", vec![2 * s_len * kv]),
        ("attn", vec![s_len, e.heads * e.head_dim]),
        ("lse", vec![s_len, e.heads]),
        ("mlp", vec![s_len, e.mlp]),
        ("own_rank", vec![s_len]),
        ("a_sum", vec![e.depth, keys_e]),
        ("rope", vec![keys_e, e.head_dim]),
        ("-1/N", vec![cfg.action_dim]),
        ("view", vec![cap_e, 2]),
    ]);
    for i in 0..(2 * e.depth + 1) {
        list.push((format!("adaptive norm {i} conditions"), vec![steps, 3 * we]));
    }
    list
}

fn adapter_buffers(cfg: &ModelConfig) -> Buffers {
    let Some(a) = &cfg.adapter else {
        return Vec::new();
    };
    let (p, kv, m) = (
        cfg.block_len(),
        cfg.kv_width(),
        cfg.cameras * cfg.tokens_per_camera(),
    );
    let (da, nq, n_ctx) = (a.width, a.queries, m + 1);
    named(vec![
        ("camera rows", vec![m, da]),
        ("delta bias", vec![da]),
        ("delta", vec![1, 4]),
        ("delta fc1 (padded)", vec![da, 4]),
        ("context validity", vec![n_ctx]),
        ("anchor validity", vec![p]),
        ("context", vec![n_ctx, da]),
        ("h", vec![n_ctx, da]),
        ("q|k|v", vec![n_ctx, 3 * da]),
        ("attn", vec![n_ctx, da]),
        ("mlp", vec![n_ctx, a.mlp]),
        ("delta hidden", vec![1, da]),
        ("pool q", vec![nq, da]),
        ("pool q_proj(queries)", vec![nq, da]),
        ("pool attn", vec![nq, da]),
        ("Z", vec![nq, da]),
        ("Z norm", vec![nq, da]),
        ("Z mlp", vec![nq, a.mlp]),
        ("anchor K", vec![p, kv]),
        ("anchor K norm", vec![p, kv]),
        ("K~", vec![p, da]),
        ("V~", vec![p, da]),
        ("R", vec![nq, da]),
        ("Dl", vec![p, da]),
        ("head norm", vec![p, da]),
        ("head hidden", vec![p, a.mlp]),
    ])
}

impl PlannedBuffer {
    fn f32(block: &'static str, name: String, shape: &[usize]) -> Self {
        PlannedBuffer {
            block,
            name,
            bytes: f32_bytes(shape),
            splittable: false,
        }
    }
}

impl Plan {
    pub fn new(cfg: &ModelConfig, opts: &PlanOptions) -> Result<Plan> {
        cfg.validate()?;
        if opts.slow_slots == 0 || opts.fast_slots == 0 || opts.steps == 0 {
            return Err(EngineError::Config(
                "a plan needs at least one slow slot, one fast slot and one step".into(),
            ));
        }
        let mut b = Vec::new();
        let blocks = [
            ("siglip", siglip_buffers(cfg)),
            ("prefill", prefill_buffers(cfg, opts)),
            ("expert", expert_buffers(cfg, opts)),
            ("adapter", adapter_buffers(cfg)),
        ];
        let (p, kv) = (cfg.block_len(), cfg.kv_width());
        let memories = [
            ("slow memory", opts.slow_slots),
            ("fast memory", opts.fast_slots),
        ];
        for (block, slots) in memories {
            for l in 0..cfg.vlm.depth {
                b.push(PlannedBuffer::f32(
                    block,
                    format!("layer {l} K/V"),
                    &[2 * slots * p * kv],
                ));
            }
        }
        for (block, buffers) in blocks {
            for (name, shape) in buffers {
                b.push(PlannedBuffer::f32(block, name, &shape));
            }
        }
        b.push(PlannedBuffer {
            block: "weights",
            name: "all weights".into(),
            bytes: weights::planned_bytes(cfg, opts.matmul_dtype),
            splittable: true,
        });
        Ok(Plan { buffers: b })
    }

    /// Every whole-bound buffer within the binding limit, and the total
    /// within the device's buffer limit. The error names the buffer.
    pub fn check(
        &self,
        cfg: &ModelConfig,
        opts: &PlanOptions,
        limits: &wgpu::Limits,
    ) -> Result<()> {
        let bind = limits.max_storage_buffer_binding_size;
        for buf in self.buffers.iter().filter(|b| !b.splittable) {
            if buf.bytes > bind {
                return Err(EngineError::Config(format!(
                    "{} buffer {} needs {} bytes in one binding, above the adapter's limit of {bind}",
                    buf.block, buf.name, buf.bytes
                )));
            }
            if buf.bytes > limits.max_buffer_size {
                return Err(EngineError::Config(format!(
                    "{} buffer {} needs {} bytes, above the adapter's buffer size limit {}",
                    buf.block, buf.name, buf.bytes, limits.max_buffer_size
                )));
            }
        }
        // Weights split by rows: the widest row must fit one binding.
        let widest = crate::layout::tensor_specs(cfg)
            .iter()
            .map(|s| {
                let rows = s.shape.first().copied().unwrap_or(1).max(1);
                (opts.matmul_dtype.words(s.numel() / rows) * 4) as u64
            })
            .max()
            .unwrap_or(0);
        if widest > bind {
            return Err(EngineError::Config(format!(
                "a weight row of {widest} bytes exceeds the binding limit {bind}"
            )));
        }
        Ok(())
    }

    pub fn total_bytes(&self) -> u64 {
        self.buffers.iter().map(|b| b.bytes).sum()
    }

    /// Bytes per block, in plan order.
    pub fn bytes_by_block(&self) -> Vec<(&'static str, u64)> {
        let mut out: Vec<(&'static str, u64)> = Vec::new();
        for b in &self.buffers {
            match out.iter_mut().find(|(n, _)| *n == b.block) {
                Some((_, total)) => *total += b.bytes,
                None => out.push((b.block, b.bytes)),
            }
        }
        out
    }

    /// The largest whole-bound buffer.
    pub fn largest_binding(&self) -> Option<&PlannedBuffer> {
        self.buffers
            .iter()
            .filter(|b| !b.splittable)
            .max_by_key(|b| b.bytes)
    }
}

/// Analytical FLOPs (multiply and add counted apart) of each block (SPEC §8).
pub mod flops {
    use crate::config::ModelConfig;

    fn mm(m: usize, n: usize, k: usize) -> f64 {
        2.0 * m as f64 * n as f64 * k as f64
    }
    fn att(nq: usize, heads: usize, dh: usize, keys: usize) -> f64 {
        4.0 * nq as f64 * heads as f64 * dh as f64 * keys as f64
    }

    /// SigLIP + projector over all cameras.
    pub fn siglip(cfg: &ModelConfig) -> f64 {
        let v = &cfg.vision;
        let (m, t, w) = (
            cfg.cameras * cfg.tokens_per_camera(),
            cfg.tokens_per_camera(),
            v.width,
        );
        let patch = mm(m, w, 3 * v.patch_size * v.patch_size);
        let layer = 4.0 * mm(m, w, w) + att(m, v.heads, w / v.heads, t) + 2.0 * mm(m, v.mlp, w);
        patch + v.depth as f64 * layer + mm(m, cfg.vlm.width, w)
    }

    /// VLM prefill of one block over `view` history entries (the last
    /// layer's output projection and MLP are skipped).
    pub fn prefill(cfg: &ModelConfig, view: usize) -> f64 {
        let g = &cfg.vlm;
        let (p, w, qd, kv) = (
            cfg.block_len(),
            g.width,
            g.heads * g.head_dim,
            cfg.kv_width(),
        );
        let proj = mm(p, qd, w) + 2.0 * mm(p, kv, w);
        let attn = att(p, g.heads, g.head_dim, view + p);
        let rest = mm(p, w, qd) + mm(p, 2 * g.mlp, w) + mm(p, w, g.mlp);
        g.depth as f64 * (proj + attn) + (g.depth - 1) as f64 * rest
    }

    /// One expert velocity over `view` condition entries.
    pub fn velocity(cfg: &ModelConfig, view: usize) -> f64 {
        let e = &cfg.expert;
        let (s, w, qd, kv) = (
            cfg.suffix_len(),
            e.width,
            e.heads * e.head_dim,
            cfg.kv_width(),
        );
        let layer = mm(s, qd, w)
            + 2.0 * mm(s, kv, w)
            + att(s, e.heads, e.head_dim, view + s)
            + mm(s, w, qd)
            + mm(s, 2 * e.mlp, w)
            + mm(s, w, e.mlp);
        e.depth as f64 * layer + mm(s, w, cfg.action_dim) * 2.0
    }

    /// The adapter's refinement of one block.
    pub fn adapter(cfg: &ModelConfig) -> f64 {
        let Some(a) = &cfg.adapter else { return 0.0 };
        let (p, kv, da) = (cfg.block_len(), cfg.kv_width(), a.width);
        let n = cfg.cameras * cfg.tokens_per_camera() + 1;
        let enc = mm(n - 1, da, cfg.vlm.width) + mm(1, da, da);
        let ctx = a.context_layers as f64
            * (4.0 * mm(n, da, da) + att(n, a.heads, da / a.heads, n) + 2.0 * mm(n, a.mlp, da));
        let pool = 4.0 * mm(a.queries, da, da)
            + 2.0 * mm(n, da, da)
            + att(a.queries, a.heads, da / a.heads, n)
            + 2.0 * mm(a.queries, a.mlp, da);
        let editor = mm(a.queries, da, da)
            + 2.0 * mm(p, da, kv)
            + att(a.queries, 1, da, p)
            + att(p, 1, da, a.queries)
            + mm(p, a.mlp, da)
            + mm(p, 2 * kv, a.mlp);
        enc + ctx + pool + cfg.vlm.depth as f64 * editor
    }
}
