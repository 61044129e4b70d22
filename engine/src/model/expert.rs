//! The action expert and its flow solve (SPEC §1, §2, §5): the suffix
//! `[state token (D²-VLA) or none (π0.5), H action tokens]` through the
//! Gemma-300M layers with adaptive-RMSNorm time conditioning, attending to a
//! fixed read view (the condition), and the `N`-step Euler solve
//! `X ← X − (1/N)·v(X, τ = 1 − k/N)`, all recorded as one pass.
//!
//! The time conditioning depends only on τ, and the schedule is fixed, so
//! every adaptive norm's `[scale | shift | gate]` for every step is computed
//! once on the GPU when the solve is built. The Euler update is fused into
//! `action_out_proj` as a gated residual with gate `−1/N`. Each adaptive
//! norm runs inside the GEMM after it (Q/K/V, gate_up, `action_out_proj`;
//! `D2VLA_KERNELS=norm_fusion=…`): that GEMM scales X by `1 + scale` and each row by
//! its `1/rms`, and takes `shift·Wᵀ (+ b)`, computed per step at build, as
//! its bias.
//!
//! With a state token the Euler state lives in rows `1..=H` of a
//! `[1 + H, D]` tensor whose row 0 is scratch: `action_in_proj` then maps all
//! `1 + H` rows onto the suffix in one GEMM, whose epilogue
//! ([`Epilogue::FirstRowFrom`]) stores the state token in row 0 instead.

use d2vla_kernels::attention::rope_table;
use d2vla_kernels::gemm::{self, Epilogue, OutSlice};
use d2vla_kernels::{elementwise, run, time, Readback, Tensor};

use super::gemma::{
    GemmaAttention, GemmaLayer, GemmaMlp, GemmaNorm, GemmaScratch, OwnKv, ViewKeys,
};
use super::parts::{Linear, Recorded};
use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};
use crate::layout::EXPERT;

/// A recorded Euler solve against one condition view.
pub struct ExpertSolve {
    /// The Euler state `[junk + H, D]` (see the module doc); the noise is
    /// written into rows `junk..`, the actions are read back from them.
    pub x: Tensor,
    /// The normalized, padded robot state `[1, D]` (D²-VLA mode).
    pub state: Tensor,
    /// `Σ p` per key, per layer, over heads, suffix queries and steps:
    /// `[L, view_capacity + suffix]`, view entries first.
    pub a_sum: Tensor,
    pub view_capacity: usize,
    pub steps: usize,
    /// Rows of `x` before the actions (1 with a state token, else 0).
    pub junk: usize,
    pass: Recorded,
    zeros: Vec<f32>,
    readback: Readback,
    time: TimeConditioning,
    scratch: SolveScratch,
}

/// `τ_k = 1 − k/N`, in f64 then rounded once.
pub fn taus(steps: usize) -> Vec<f32> {
    (0..steps)
        .map(|k| (1.0 - k as f64 / steps as f64) as f32)
        .collect()
}

/// The adaptive norms' `[steps, 3W]` (scale | shift | gate) tables, computed
/// once on the GPU from `c = silu(time_mlp_out(silu(time_mlp_in(sin(τ)))))`:
/// per layer the input and post-attention norms, then the final norm.
pub(super) struct TimeConditioning {
    /// `[2·L + 1]` tables, in the order above.
    pub(super) tables: Vec<Tensor>,
    /// Where the kernels fuse the norms into the GEMMs after them: per
    /// table, `shift·Wᵀ (+ b)` of that GEMM (Q/K/V, gate_up,
    /// `action_out_proj`) for every step, `[steps, N]`, the fused GEMM's bias.
    pub(super) through: Option<Vec<Tensor>>,
    /// τ, the frequency table and the MLP's activations (kept: the tables
    /// were computed from them, and the memory report counts them).
    inputs: Vec<Tensor>,
}

impl TimeConditioning {
    pub(super) fn new(model: &Model, steps: usize) -> Result<Self> {
        let (k, gpu, we) = (&model.kernels, model.gpu(), model.config.expert.width);
        let tau = Tensor::from_f32(gpu, &[steps], &taus(steps))?;
        let freqs = time::frequency_table(gpu, we, time::MIN_PERIOD, time::MAX_PERIOD)?;
        let sin = model.f32(&[steps, we])?;
        let t1 = model.f32(&[steps, we])?;
        let c = model.f32(&[steps, we])?;
        let mut setup = Pass::default();
        setup.push(time::sinusoid(k, &tau, &freqs, &sin)?);
        setup.extend(Linear::load(model, "time_mlp_in")?.record(k, &sin, Epilogue::Silu, &t1)?);
        setup.extend(Linear::load(model, "time_mlp_out")?.record(k, &t1, Epilogue::Silu, &c)?);
        let names = (0..model.config.expert.depth)
            .flat_map(|l| {
                [
                    format!("{EXPERT}.layers.{l}.input_layernorm.dense"),
                    format!("{EXPERT}.layers.{l}.post_attention_layernorm.dense"),
                ]
            })
            .chain([format!("{EXPERT}.norm.dense")]);
        let mut tables = Vec::new();
        for name in names {
            let table = model.f32(&[steps, 3 * we])?;
            setup.extend(Linear::load(model, &name)?.record(k, &c, Epilogue::None, &table)?);
            tables.push(table);
        }
        setup.run(gpu)?;
        let through = if k.variants().fuse_norms {
            Some(Self::through(model, &tables, steps)?)
        } else {
            None
        };
        Ok(TimeConditioning {
            tables,
            through,
            inputs: vec![tau, freqs, sin, t1, c],
        })
    }

    /// Each table's shift through the GEMM after its norm, for every step.
    fn through(model: &Model, tables: &[Tensor], steps: usize) -> Result<Vec<Tensor>> {
        let (k, we) = (&model.kernels, model.config.expert.width);
        let next = (0..model.config.expert.depth)
            .flat_map(|l| {
                let pre = format!("{EXPERT}.layers.{l}");
                [
                    (format!("{pre}.self_attn.qkv.weight"), None),
                    (format!("{pre}.mlp.gate_up"), None),
                ]
            })
            .chain([(
                "action_out_proj.weight".to_string(),
                Some("action_out_proj.bias"),
            )]);
        let shift = model.f32(&[steps, we])?;
        let mut out = Vec::new();
        for (table, (w, b)) in tables.iter().zip(next) {
            let (w, b) = (model.w(&w)?, b.map(|b| model.w(b)).transpose()?);
            let through = model.f32(&[steps, w.shape()[0]])?;
            let mut setup = Pass::default();
            for step in 0..steps {
                let row = step * 3 * we;
                setup.push(elementwise::copy(
                    k,
                    table,
                    row + we,
                    &shift,
                    step * we,
                    we,
                )?);
            }
            setup.extend(gemm::gemm(k, &shift, w, b, Epilogue::None, &through)?);
            setup.run(model.gpu())?;
            out.push(through);
        }
        Ok(out)
    }

    /// Adaptive norm `i` (with its shift through the GEMM after it where
    /// norms are fused).
    fn norm(&self, i: usize, width: usize) -> GemmaNorm {
        GemmaNorm::Ada {
            table: self.tables[i].clone(),
            width,
            through: self.through.as_ref().map(|t| t[i].clone()),
        }
    }

    pub(super) fn bytes(&self) -> u64 {
        self.tables
            .iter()
            .chain(self.through.iter().flatten())
            .chain(&self.inputs)
            .map(|t| t.bytes())
            .sum()
    }
}

/// The solve's buffers besides its inputs and outputs.
struct SolveScratch {
    /// The state token `[1, W]` (D²-VLA mode).
    state_tok: Tensor,
    /// The suffix's residual stream `[1 + H or H, W]`.
    suffix: Tensor,
    /// The suffix's own K then V, `[2·suffix·kv]`.
    own: Tensor,
    layer: GemmaScratch,
    /// `−1/N` per action dim: the Euler update's gate.
    neg_inv_n: Tensor,
}

impl SolveScratch {
    fn bytes(&self) -> u64 {
        self.state_tok.bytes()
            + self.suffix.bytes()
            + self.own.bytes()
            + self.layer.bytes()
            + self.neg_inv_n.bytes()
    }
}

impl ExpertSolve {
    /// Records the solve attending to `view` (u32 `[capacity, 2]` of (slot,
    /// token) into `ring`, length at `view_len[0]`). `store_scores`: as
    /// for [`super::prefill::Prefill::new`].
    pub fn new(
        model: &Model,
        ring: &KvRing,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        steps: usize,
        store_scores: bool,
    ) -> Result<Self> {
        let cfg = &model.config;
        let (gpu, e) = (model.gpu(), &cfg.expert);
        if steps == 0 {
            return Err(EngineError::Config(
                "the flow solve needs at least one Euler step".into(),
            ));
        }
        if ring.layers.len() != e.depth || ring.kv != cfg.kv_width() {
            return Err(EngineError::Input(
                "the condition ring was built for another model".into(),
            ));
        }
        let (we, d, h_len) = (e.width, cfg.action_dim, cfg.action_horizon);
        let junk = usize::from(cfg.state_token);
        let s_len = cfg.suffix_len();
        let keys = view_capacity + s_len;
        let time = TimeConditioning::new(model, steps)?;
        let x = model.f32(&[junk + h_len, d])?;
        let state = model.f32(&[1, d])?;
        let a_sum = model.f32(&[e.depth, keys])?;
        let scratch = SolveScratch {
            state_tok: model.f32(&[1, we])?,
            suffix: model.f32(&[s_len, we])?,
            own: model.f32(&[2 * s_len * cfg.kv_width()])?,
            layer: GemmaScratch {
                h: model.f32(&[s_len, we])?,
                q: model.f32(&[s_len, e.heads, e.head_dim])?,
                attn: model.f32(&[s_len, e.heads * e.head_dim])?,
                lse: model.f32(&[s_len, e.heads])?,
                mlp: model.f32(&[s_len, e.mlp])?,
                rope: Tensor::from_f32(
                    gpu,
                    &[keys, e.head_dim],
                    &rope_table(cfg.vlm.rope_theta, e.head_dim, keys),
                )?,
                own_rank: Tensor::from_u32(gpu, &[s_len], &(0..s_len as u32).collect::<Vec<_>>())?,
                scores: GemmaScratch::scores_for(
                    model,
                    store_scores,
                    s_len,
                    (e.heads, e.kv_heads, e.head_dim),
                    view_capacity,
                )?,
            },
            neg_inv_n: Tensor::from_f32(gpu, &[d], &vec![-1.0 / steps as f32; d])?,
        };
        let view = ViewKeys {
            ring: &ring.layers[0],
            layout: ring.layout(),
            entries: view,
            len: view_len,
            capacity: view_capacity,
        };
        let pass = Self::record(
            model, ring, view, &time, &scratch, &x, &state, &a_sum, steps,
        )?;
        let readback = Readback::new(gpu, &x)?;
        Ok(ExpertSolve {
            readback,
            x,
            state,
            zeros: vec![0.0; a_sum.len()],
            a_sum,
            view_capacity,
            steps,
            junk,
            pass,
            time,
            scratch,
        })
    }

    /// The whole solve: the state token once, then per Euler step
    /// `action_in_proj`, the layers, the final norm and `action_out_proj`
    /// fused with the update `X ← X − (1/N)·v`.
    #[allow(clippy::too_many_arguments)]
    fn record(
        model: &Model,
        ring: &KvRing,
        view: ViewKeys<'_>,
        time: &TimeConditioning,
        s: &SolveScratch,
        x: &Tensor,
        state: &Tensor,
        a_sum: &Tensor,
        steps: usize,
    ) -> Result<Recorded> {
        let (cfg, k) = (&model.config, &model.kernels);
        let e = &cfg.expert;
        let (we, s_len, kv) = (e.width, cfg.suffix_len(), cfg.kv_width());
        let keys = view.capacity + s_len;
        let layers = (0..e.depth)
            .map(|l| {
                let pre = format!("{EXPERT}.layers.{l}");
                Ok(GemmaLayer {
                    input_layernorm: time.norm(2 * l, we),
                    self_attn: GemmaAttention::load(model, &pre, e.heads, e.kv_heads, e.head_dim)?,
                    post_attention_layernorm: time.norm(2 * l + 1, we),
                    mlp: GemmaMlp::load(model, &pre)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let action_in_proj = Linear::load(model, "action_in_proj")?;
        let action_out_proj = Linear::load(model, "action_out_proj")?;
        let final_norm = time.norm(2 * e.depth, we);
        let own = OwnKv {
            tensor: &s.own,
            k_offset: 0.into(),
            v_offset: (s_len * kv).into(),
        };

        let mut pass = Recorded::default();
        if cfg.state_token {
            pass.extend(
                Linear::load(model, "state_proj")?.record(
                    k,
                    state,
                    Epilogue::None,
                    &s.state_tok,
                )?,
                false,
            );
        }
        // With a state token, action_in_proj's GEMM writes it over row 0.
        let action_in = if cfg.state_token {
            Epilogue::FirstRowFrom {
                row: &s.state_tok,
                offset: 0,
            }
        } else {
            Epilogue::None
        };
        for step in 0..steps {
            pass.extend(action_in_proj.record(k, x, action_in, &s.suffix)?, false);
            for (l, layer) in layers.iter().enumerate() {
                let view = ViewKeys {
                    ring: &ring.layers[l],
                    ..view
                };
                let stats = (a_sum, l * keys);
                pass.append(layer.record(
                    model,
                    &s.suffix,
                    step,
                    &s.layer,
                    own,
                    view,
                    cfg.state_token,
                    stats,
                    false,
                )?);
            }
            let euler = Epilogue::GatedResidual {
                gate: &s.neg_inv_n,
                offset: 0,
                row_stride: 0,
            };
            if k.variants().fuse_norms {
                // The fused norm's bias holds action_out_proj's.
                let h = final_norm.fused(&s.suffix, step, model.eps())?;
                let out = OutSlice {
                    tensor: x,
                    offset: 0.into(),
                    stride: x.row_words(),
                };
                pass.extend(h.gemm_into(k, &action_out_proj.weight, euler, out)?, false);
            } else {
                pass.push(
                    final_norm.record(k, &s.suffix, step, model.eps(), &s.layer.h)?,
                    false,
                );
                pass.extend(action_out_proj.record(k, &s.layer.h, euler, x)?, false);
            }
        }
        Ok(pass)
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.x.bytes()
            + self.state.bytes()
            + self.a_sum.bytes()
            + self.time.bytes()
            + self.scratch.bytes()
    }
    /// Writes the noise `X₀` `[H, D]` and the state `[D]` (ignored in π0.5 mode).
    pub fn set_inputs(&self, model: &Model, noise: &[f32], state: &[f32]) -> Result<()> {
        let cfg = &model.config;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        if noise.len() != h * d {
            return Err(EngineError::Input(format!(
                "noise must be [{h}, {d}], got {} values",
                noise.len()
            )));
        }
        if state.len() != d {
            return Err(EngineError::Input(format!(
                "state must have {d} values, got {}",
                state.len()
            )));
        }
        self.x.write_f32_at(model.gpu(), self.junk * d, noise)?;
        self.state.write_f32(model.gpu(), state)?;
        Ok(())
    }

    /// Zeroes the statistics (before a pass that contains the solve).
    pub fn clear_stats(&self, model: &Model) -> Result<()> {
        Ok(self.a_sum.write_f32(model.gpu(), &self.zeros)?)
    }

    /// The recorded dispatches, for a larger pass; the statistics `ā` only
    /// `with_stats`.
    pub fn dispatch_list(
        &self,
        with_stats: bool,
    ) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.pass.list(with_stats)
    }

    /// Zeroes the statistics and runs the whole solve, with them.
    pub fn run(&self, model: &Model) -> Result<()> {
        self.a_sum.write_f32(model.gpu(), &self.zeros)?;
        let refs: Vec<_> = self.dispatch_list(true).collect();
        Ok(run(model.gpu(), &refs)?)
    }

    /// The actions `A = X_N` `[H, D]` (normalized, padded).
    pub fn actions(&self, model: &Model) -> Result<Vec<f32>> {
        let all = self.x.to_vec_with(model.gpu(), &self.readback)?;
        Ok(all[self.junk * model.config.action_dim..].to_vec())
    }

    /// Dispatches per solve, with or without the statistics.
    pub fn dispatches(&self, with_stats: bool) -> usize {
        self.pass.len(with_stats)
    }
}
