//! The action expert and its flow solve (SPEC §1, §2, §5): the suffix
//! `[state token (D²-VLA) or none (π0.5), H action tokens]` through the
//! Gemma-300M layers with adaptive-RMSNorm time conditioning, attending to a
//! fixed read view (the condition), and the `N`-step Euler solve
//! `X ← X − (1/N)·v(X, τ = 1 − k/N)`, all recorded as one pass.
//!
//! The time conditioning depends only on τ, and the schedule is fixed, so
//! every adaptive norm's `[scale | shift | gate]` for every step is computed
//! once on the GPU when the solve is built. The Euler update is fused into
//! `action_out_proj` as a gated residual with gate `−1/N`.
//!
//! With a state token the Euler state lives in rows `1..=H` of a
//! `[1 + H, D]` tensor whose row 0 is scratch: `action_in_proj` then maps all
//! `1 + H` rows onto the suffix in one GEMM, and the state token is copied
//! over row 0 before the layers.

use d2vla_kernels::attention::{self, rope_table, AttentionArgs};
use d2vla_kernels::gemm::{self, Epilogue, OutSlice};
use d2vla_kernels::norm::{self, Condition};
use d2vla_kernels::{elementwise, run, time, Readback, Tensor};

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
    pass: Pass,
    zeros: Vec<f32>,
    readback: Readback,
    _scratch: Vec<Tensor>,
}

/// `τ_k = 1 − k/N`, in f64 then rounded once.
pub fn taus(steps: usize) -> Vec<f32> {
    (0..steps)
        .map(|k| (1.0 - k as f64 / steps as f64) as f32)
        .collect()
}

impl ExpertSolve {
    /// Records the solve attending to `view` (u32 `[capacity, 2]` of (slot,
    /// token) into `ring`, length at `view_len[0]`).
    pub fn new(
        model: &Model,
        ring: &KvRing,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        steps: usize,
    ) -> Result<Self> {
        let cfg = &model.config;
        let k = &model.kernels;
        let gpu = model.gpu();
        let e = &cfg.expert;
        if steps == 0 {
            return Err(EngineError::Input(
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
        let kv = cfg.kv_width();

        // Time conditioning for every step, once.
        let cond_names: Vec<String> = (0..e.depth)
            .flat_map(|l| {
                [
                    format!("{EXPERT}.layers.{l}.input_layernorm.dense"),
                    format!("{EXPERT}.layers.{l}.post_attention_layernorm.dense"),
                ]
            })
            .chain([format!("{EXPERT}.norm.dense")])
            .collect();
        let tau = Tensor::from_f32(gpu, &[steps], &taus(steps))?;
        let freqs = time::frequency_table(gpu, we, time::MIN_PERIOD, time::MAX_PERIOD)?;
        let sin = model.f32(&[steps, we])?;
        let t1 = model.f32(&[steps, we])?;
        let c = model.f32(&[steps, we])?;
        let mut setup = Pass::default();
        setup.push(time::sinusoid(k, &tau, &freqs, &sin)?);
        setup.extend(gemm::gemm(
            k,
            &sin,
            model.w("time_mlp_in.weight")?,
            Some(model.w("time_mlp_in.bias")?),
            Epilogue::Silu,
            &t1,
        )?);
        setup.extend(gemm::gemm(
            k,
            &t1,
            model.w("time_mlp_out.weight")?,
            Some(model.w("time_mlp_out.bias")?),
            Epilogue::Silu,
            &c,
        )?);
        let mut conds = Vec::with_capacity(cond_names.len());
        for name in &cond_names {
            let m = model.f32(&[steps, 3 * we])?;
            let (wt, b) = (
                model.w(&format!("{name}.weight"))?,
                model.w(&format!("{name}.bias"))?,
            );
            setup.extend(gemm::gemm(k, &c, wt, Some(b), Epilogue::None, &m)?);
            conds.push(m);
        }
        setup.run(gpu)?;
        drop(setup);

        let x = model.f32(&[junk + h_len, d])?;
        let state = model.f32(&[1, d])?;
        let state_tok = model.f32(&[1, we])?;
        let suffix = model.f32(&[s_len, we])?;
        let hn = model.f32(&[s_len, we])?;
        let q = model.f32(&[s_len, e.heads, e.head_dim])?;
        let own = model.f32(&[2 * s_len * kv])?;
        let attn = model.f32(&[s_len, e.heads * e.head_dim])?;
        let lse = model.f32(&[s_len, e.heads])?;
        let mlp = model.f32(&[s_len, e.mlp])?;
        let own_rank = Tensor::from_u32(gpu, &[s_len], &(0..s_len as u32).collect::<Vec<_>>())?;
        let keys = view_capacity + s_len;
        let a_sum = model.f32(&[e.depth, keys])?;
        let rope = Tensor::from_f32(
            gpu,
            &[keys, e.head_dim],
            &rope_table(cfg.vlm.rope_theta, e.head_dim, keys),
        )?;
        let neg_inv_n = Tensor::from_f32(gpu, &[d], &vec![-1.0 / steps as f32; d])?;

        let mut pass = Pass::default();
        if cfg.state_token {
            pass.extend(gemm::gemm(
                k,
                &state,
                model.w("state_proj.weight")?,
                Some(model.w("state_proj.bias")?),
                Epilogue::None,
                &state_tok,
            )?);
        }
        fn ada(m: &Tensor, step: usize, we: usize) -> Condition<'_> {
            Condition {
                m,
                offset: step * 3 * we,
                row_stride: 0,
                rows_per_cond: 1,
            }
        }
        fn gate(m: &Tensor, step: usize, we: usize) -> Epilogue<'_> {
            Epilogue::GatedResidual {
                gate: m,
                offset: step * 3 * we + 2 * we,
                row_stride: 0,
            }
        }
        for step in 0..steps {
            pass.extend(gemm::gemm(
                k,
                &x,
                model.w("action_in_proj.weight")?,
                Some(model.w("action_in_proj.bias")?),
                Epilogue::None,
                &suffix,
            )?);
            if cfg.state_token {
                pass.push(elementwise::copy(k, &state_tok, 0, &suffix, 0, we)?);
            }
            for l in 0..e.depth {
                let pre = format!("{EXPERT}.layers.{l}");
                let (c_in, c_post) = (&conds[2 * l], &conds[2 * l + 1]);
                pass.push(norm::ada_rms_norm(
                    k,
                    &suffix,
                    ada(c_in, step, we),
                    model.eps(),
                    &hn,
                )?);
                let qw = model.w(&format!("{pre}.self_attn.q_proj.weight"))?;
                pass.extend(gemm::gemm_into(
                    k,
                    &hn,
                    qw,
                    None,
                    Epilogue::None,
                    OutSlice {
                        tensor: &q,
                        offset: 0.into(),
                        stride: e.heads * e.head_dim,
                    },
                )?);
                for (proj, offset) in [("k_proj", 0), ("v_proj", s_len * kv)] {
                    let wt = model.w(&format!("{pre}.self_attn.{proj}.weight"))?;
                    pass.extend(gemm::gemm_into(
                        k,
                        &hn,
                        wt,
                        None,
                        Epilogue::None,
                        OutSlice {
                            tensor: &own,
                            offset: offset.into(),
                            stride: kv,
                        },
                    )?);
                }
                let args = AttentionArgs {
                    q: &q,
                    ring: &ring.layers[l],
                    ring_layout: ring.layout(),
                    own: &own,
                    own_k_offset: 0.into(),
                    own_v_offset: (s_len * kv).into(),
                    view,
                    view_len,
                    view_capacity,
                    own_rank: &own_rank,
                    rope: &rope,
                    heads: e.heads,
                    kv_heads: e.kv_heads,
                    head_dim: e.head_dim,
                    state_first: cfg.state_token,
                    out: &attn,
                    lse: &lse,
                };
                pass.push(attention::attention(k, &args)?);
                pass.push(attention::attention_stats(k, &args, &a_sum, l * keys)?);
                let ow = model.w(&format!("{pre}.self_attn.o_proj.weight"))?;
                pass.extend(gemm::gemm(
                    k,
                    &attn,
                    ow,
                    None,
                    gate(c_in, step, we),
                    &suffix,
                )?);
                pass.push(norm::ada_rms_norm(
                    k,
                    &suffix,
                    ada(c_post, step, we),
                    model.eps(),
                    &hn,
                )?);
                pass.extend(super::gemma_mlp(
                    model,
                    &pre,
                    &hn,
                    &mlp,
                    gate(c_post, step, we),
                    &suffix,
                )?);
            }
            let c_final = &conds[2 * e.depth];
            pass.push(norm::ada_rms_norm(
                k,
                &suffix,
                ada(c_final, step, we),
                model.eps(),
                &hn,
            )?);
            let euler = Epilogue::GatedResidual {
                gate: &neg_inv_n,
                offset: 0,
                row_stride: 0,
            };
            pass.extend(gemm::gemm(
                k,
                &hn,
                model.w("action_out_proj.weight")?,
                Some(model.w("action_out_proj.bias")?),
                euler,
                &x,
            )?);
        }
        let mut scratch = vec![
            tau, freqs, sin, t1, c, state_tok, suffix, hn, q, own, attn, lse, mlp, own_rank, rope,
            neg_inv_n,
        ];
        scratch.extend(conds);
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
            _scratch: scratch,
        })
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.x.bytes()
            + self.state.bytes()
            + self.a_sum.bytes()
            + self._scratch.iter().map(|t| t.bytes()).sum::<u64>()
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

    /// The recorded dispatches, for a larger pass.
    pub fn dispatch_list(&self) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.pass.dispatches.iter()
    }

    /// Zeroes the statistics and runs the whole solve.
    pub fn run(&self, model: &Model) -> Result<()> {
        self.a_sum.write_f32(model.gpu(), &self.zeros)?;
        Ok(run(model.gpu(), &self.pass.refs())?)
    }

    /// The actions `A = X_N` `[H, D]` (normalized, padded).
    pub fn actions(&self, model: &Model) -> Result<Vec<f32>> {
        let all = self.x.to_vec_with(model.gpu(), &self.readback)?;
        Ok(all[self.junk * model.config.action_dim..].to_vec())
    }

    /// Dispatches per solve.
    pub fn dispatches(&self) -> usize {
        self.pass.len()
    }
}
