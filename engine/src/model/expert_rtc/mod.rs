//! The guided solve of real-time chunking on the GPU (SPEC §10), recorded
//! once like [`super::expert::ExpertSolve`]: per Euler step at flow time
//! `t = 1 − k/N`,
//! 1. the expert's forward (the norms fused into the GEMMs after them where
//!    the kernels fuse norms, as the plain solve), keeping what the backward needs (per
//!    layer the residual stream before the layer and after its attention,
//!    Q, the own K/V, the attention output and its log-sum-exp, the MLP's
//!    pre-activation), and the velocity `v`;
//! 2. the weighted error `r = W ⊙ (Y − (x − t·v))` and the backward of every
//!    operation in reverse, `dx = (∂v/∂x)ᵀ r` (the prefix's K/V and the
//!    modulations fixed);
//! 3. `x ← x − (1/N)·v + (1/N)·w(t)·(r − t·dx)`.
//!
//! No allocation and no readback inside the solve: a call writes the noise,
//! the state, the prefix `Y` and its weights `W`, replays, reads the
//! actions. Activations are kept for one step (the backward of step `k`
//! runs before the forward of step `k + 1`). The Euler state has the plain
//! solve's layout (`junk` scratch rows, then `H` actions); the velocity,
//! the prefix and every `[rows, D]` tensor share it, with prefix weight 0 on
//! the junk rows.

use d2vla_kernels::attention::backward::{attention_backward, AttentionGrads};
use d2vla_kernels::attention::{self, rope_table, AttentionArgs};
use d2vla_kernels::elementwise::{self, backward as ew};
use d2vla_kernels::gemm::backward::{
    gemm_input_grad, gemm_input_grad_geglu, gemm_input_grad_members, gemm_input_grad_rows,
    gemm_input_grad_rtc_update, gemm_input_grad_scaled,
};
use d2vla_kernels::gemm::{self, Epilogue, OutSlice, RowNorm, SplitOut};
use d2vla_kernels::norm::backward::ada_rms_norm_backward;
use d2vla_kernels::norm::{self, Condition};
use d2vla_kernels::{run, Readback, Tensor};

use super::expert::{taus, TimeConditioning};
use super::gemma::{NormedInput, QkvWeights, ViewKeys};
use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};
use crate::rtc::{guidance_weight, RtcOptions, RtcPrefix};

mod weights;
use weights::Weights;

/// What a guided solve shares with the plain one.
pub struct Shared<'a> {
    pub x: &'a Tensor,
    pub state: &'a Tensor,
    pub a_sum: Option<&'a Tensor>,
}

/// One layer's saved activations.
struct LayerActs {
    /// The residual stream after the attention, `[s, W]`.
    h_mid: Tensor,
    q: Tensor,
    /// Own K then V, `[2·s·kv]`.
    own: Tensor,
    attn: Tensor,
    lse: Tensor,
    /// `gate_up`'s pre-activation, `[s, 2·mlp]` (interleaved gate, up).
    pre: Tensor,
}

/// The gradients' scratch, reused by every layer.
struct Grads {
    r: Tensor,
    dy: Tensor,
    dh: Tensor,
    /// The down projection's input gradient, where it is in parts (the
    /// activation's backward then a dispatch of its own).
    da: Option<Tensor>,
    dpre: Tensor,
    datt: Tensor,
    dq: Tensor,
    dk: Tensor,
    dv: Tensor,
    dx: Tensor,
}

/// A recorded guided solve against one condition view.
pub struct GuidedSolve {
    /// The Euler state `[junk + H, D]`.
    pub x: Tensor,
    /// `[1, D]` (D²-VLA mode).
    pub state: Tensor,
    /// `Y` in `x`'s layout, `[junk + H, D]`.
    pub prefix: Tensor,
    /// `W` per row of `x`, `[junk + H]`.
    pub weights: Tensor,
    pub steps: usize,
    pub junk: usize,
    pub options: RtcOptions,
    /// The statistics `ā` accumulate here, when shared.
    a_sum: Option<Tensor>,
    pass: Pass,
    time: TimeConditioning,
    /// The stream before each layer and the final norm's input, `L + 1` of `[s, W]`.
    h: Vec<Tensor>,
    layers: Vec<LayerActs>,
    /// `v`, `[s, D]`; the norms' output `[s, W]`; GeGLU's output `[s, mlp]`; the state token.
    v: Tensor,
    y: Tensor,
    a: Tensor,
    state_tok: Tensor,
    grads: Grads,
    /// RoPE table and own ranks of the attention.
    rope: Tensor,
    own_rank: Tensor,
    readback: Readback,
}

impl GuidedSolve {
    /// Records the guided solve attending to `view` (as
    /// [`super::expert::ExpertSolve::new`]) with the schedule and β of
    /// `options`, with buffers of its own.
    pub fn new(
        model: &Model,
        ring: &KvRing,
        view: &Tensor,
        view_len: &Tensor,
        view_capacity: usize,
        steps: usize,
        options: RtcOptions,
    ) -> Result<Self> {
        let cfg = &model.config;
        let x = model.f32(&[cfg.suffix_len(), cfg.action_dim])?;
        let state = model.f32(&[1, cfg.action_dim])?;
        let shared = Shared {
            x: &x,
            state: &state,
            a_sum: None,
        };
        Self::sharing(
            model,
            ring,
            (view, view_len, view_capacity),
            steps,
            options,
            shared,
        )
    }

    /// [`GuidedSolve::new`] over the plain solve's Euler state, robot state
    /// and statistics (`a_sum` `[L, view_capacity + suffix]`, accumulated
    /// over the steps where given): a guided call leaves its actions where
    /// the plain one does.
    pub fn sharing(
        model: &Model,
        ring: &KvRing,
        (view, view_len, view_capacity): (&Tensor, &Tensor, usize),
        steps: usize,
        options: RtcOptions,
        shared: Shared<'_>,
    ) -> Result<Self> {
        let cfg = &model.config;
        let e = &cfg.expert;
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
        let gpu = model.gpu();
        let (we, d, s) = (e.width, cfg.action_dim, cfg.suffix_len());
        let (nh, nkv, dh, kv) = (e.heads, e.kv_heads, e.head_dim, cfg.kv_width());
        let keys = view_capacity + s;
        let f = |shape: &[usize]| model.f32(shape);
        let layers = (0..e.depth)
            .map(|_| {
                Ok(LayerActs {
                    h_mid: f(&[s, we])?,
                    q: f(&[s, nh, dh])?,
                    own: f(&[2 * s * kv])?,
                    attn: f(&[s, nh * dh])?,
                    lse: f(&[s, nh])?,
                    pre: f(&[s, 2 * e.mlp])?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let down_in_parts = Weights::down_in_parts(model);
        let grads = Grads {
            r: f(&[s, d])?,
            dy: f(&[s, we])?,
            dh: f(&[s, we])?,
            da: match down_in_parts {
                true => Some(f(&[s, e.mlp])?),
                false => None,
            },
            dpre: f(&[s, 2 * e.mlp])?,
            datt: f(&[s, nh, dh])?,
            dq: f(&[s, nh, dh])?,
            dk: f(&[s, nkv, dh])?,
            dv: f(&[s, nkv, dh])?,
            dx: f(&[s, d])?,
        };
        if shared.x.shape() != [s, d] || shared.state.shape() != [1, d] {
            return Err(EngineError::Internal(format!(
                "the guided solve shares an Euler state [{s}, {d}] and a state [1, {d}], got {:?} and {:?}",
                shared.x.shape(),
                shared.state.shape()
            )));
        }
        let readback = Readback::new(gpu, shared.x)?;
        let mut solve = GuidedSolve {
            x: shared.x.clone(),
            state: shared.state.clone(),
            a_sum: shared.a_sum.cloned(),
            prefix: f(&[s, d])?,
            weights: f(&[s])?,
            steps,
            junk: usize::from(cfg.state_token),
            options,
            pass: Pass::default(),
            time: TimeConditioning::new(model, steps)?,
            h: (0..=e.depth).map(|_| f(&[s, we])).collect::<Result<_>>()?,
            layers,
            v: f(&[s, d])?,
            y: f(&[s, we])?,
            a: f(&[s, e.mlp])?,
            state_tok: f(&[1, we])?,
            grads,
            rope: Tensor::from_f32(gpu, &[keys, dh], &rope_table(cfg.vlm.rope_theta, dh, keys))?,
            own_rank: Tensor::from_u32(gpu, &[s], &(0..s as u32).collect::<Vec<_>>())?,
            readback,
        };
        let view = ViewKeys {
            ring: &ring.layers[0],
            layout: ring.layout(),
            entries: view,
            len: view_len,
            capacity: view_capacity,
        };
        solve.pass = solve.record(model, ring, view)?;
        Ok(solve)
    }

    fn record(&self, model: &Model, ring: &KvRing, view: ViewKeys<'_>) -> Result<Pass> {
        let w = Weights::load(model)?;
        let k = &model.kernels;
        let mut pass = Pass::default();
        if let Some(sp) = &w.state_proj {
            pass.extend(sp.record(k, &self.state, Epilogue::None, &self.state_tok)?);
        }
        for (step, &t) in taus(self.steps).iter().enumerate() {
            self.record_forward(model, &w, ring, view, step, &mut pass)?;
            self.record_backward(model, &w, ring, view, step, t, &mut pass)?;
            self.record_update(model, &w, t, &mut pass)?;
        }
        Ok(pass)
    }

    /// Adaptive norm `i`'s condition at `step`: scale at the row's start, the
    /// gate `2W` later.
    fn cond(&self, i: usize, step: usize) -> Condition<'_> {
        Condition {
            m: &self.time.tables[i],
            offset: step * 3 * self.h[0].shape()[1],
            row_stride: 0,
            rows_per_cond: 1,
        }
    }

    fn gate(&self, i: usize, step: usize) -> Epilogue<'_> {
        let we = self.h[0].shape()[1];
        Epilogue::GatedResidual {
            gate: &self.time.tables[i],
            offset: step * 3 * we + 2 * we,
            row_stride: 0,
        }
    }

    fn attention_args<'a>(
        &'a self,
        l: usize,
        view: ViewKeys<'a>,
        model: &Model,
    ) -> AttentionArgs<'a> {
        let cfg = &model.config;
        let e = &cfg.expert;
        let acts = &self.layers[l];
        AttentionArgs {
            q: &acts.q,
            ring: view.ring,
            ring_layout: view.layout,
            own: &acts.own,
            own_k_offset: 0.into(),
            own_v_offset: (cfg.suffix_len() * cfg.kv_width()).into(),
            view: view.entries,
            view_len: view.len,
            view_capacity: view.capacity,
            own_rank: &self.own_rank,
            rope: &self.rope,
            heads: e.heads,
            kv_heads: e.kv_heads,
            head_dim: e.head_dim,
            state_first: cfg.state_token,
            out: &acts.attn,
            lse: &acts.lse,
            scores: None,
        }
    }

    /// The forward of one step, keeping the activations; `v` at the end.
    fn record_forward(
        &self,
        model: &Model,
        w: &Weights,
        ring: &KvRing,
        view: ViewKeys<'_>,
        step: usize,
        pass: &mut Pass,
    ) -> Result<()> {
        let k = &model.kernels;
        let action_in = match w.state_proj {
            Some(_) => Epilogue::FirstRowFrom {
                row: &self.state_tok,
                offset: 0,
            },
            None => Epilogue::None,
        };
        pass.extend(w.action_in.record(k, &self.x, action_in, &self.h[0])?);
        for l in 0..self.layers.len() {
            let view = ViewKeys {
                ring: &ring.layers[l],
                ..view
            };
            self.record_forward_layer(model, w, l, view, step, pass)?;
        }
        let depth = self.layers.len();
        let v = OutSlice {
            tensor: &self.v,
            offset: 0.into(),
            stride: self.v.row_words(),
        };
        match self.input(model, w, &self.h[depth], 2 * depth, step, pass)? {
            // The fused norm's bias holds action_out_proj's.
            h @ NormedInput::Fused { .. } => {
                pass.extend(h.gemm_into(k, &w.action_out.weight, Epilogue::None, v)?)
            }
            NormedInput::Normed(y) => {
                pass.extend(w.action_out.record(k, y, Epilogue::None, &self.v)?)
            }
        }
        Ok(())
    }

    /// Adaptive norm `i` of `x` at `step` as the GEMM after it reads it:
    /// fused into that GEMM where the kernels fuse norms (the backward reads
    /// the norms' inputs, never their outputs) and the expert's Q/K/V are
    /// one weight (the shift's `through` tables are computed for it), else
    /// a norm kernel into `y`.
    fn input<'a>(
        &'a self,
        model: &Model,
        w: &Weights,
        x: &'a Tensor,
        i: usize,
        step: usize,
        pass: &mut Pass,
    ) -> Result<NormedInput<'a>> {
        let joined = w.qkv.iter().all(|q| matches!(q, QkvWeights::Joined(_)));
        if let (Some(through), true) = (self.time.through.as_ref(), joined) {
            let n = through[i].shape().last().copied().unwrap_or(0);
            let norm = RowNorm {
                gain: &self.time.tables[i],
                gain_offset: step * 3 * self.h[0].shape()[1],
                eps: model.eps(),
                bias: Some((&through[i], step * n)),
            };
            return Ok(NormedInput::Fused { x, norm });
        }
        let cond = self.cond(i, step);
        pass.push(norm::ada_rms_norm(
            &model.kernels,
            x,
            cond,
            model.eps(),
            &self.y,
        )?);
        Ok(NormedInput::Normed(&self.y))
    }

    /// The norm's output through `q_proj | k_proj | v_proj`: Q and the own K/V of layer `l`.
    fn record_qkv(
        &self,
        model: &Model,
        w: &Weights,
        l: usize,
        h: NormedInput<'_>,
        pass: &mut Pass,
    ) -> Result<()> {
        let (k, cfg) = (&model.kernels, &model.config);
        let (s, kv) = (cfg.suffix_len(), cfg.kv_width());
        let qw = cfg.expert.heads * cfg.expert.head_dim;
        let acts = &self.layers[l];
        let q_out = OutSlice {
            tensor: &acts.q,
            offset: 0.into(),
            stride: qw,
        };
        let split = SplitOut {
            q_cols: qw,
            q: Some(q_out),
            kv_tensor: &acts.own,
            kv,
            k_offset: 0.into(),
            v_offset: (s * kv).into(),
        };
        match &w.qkv[l] {
            QkvWeights::Joined(wq) => pass.extend(h.gemm_split(k, wq, split)?),
            QkvWeights::Apart { q, kv: wkv } => {
                let kv_only = SplitOut {
                    q_cols: 0,
                    q: None,
                    ..split
                };
                pass.extend(h.gemm_split(k, wkv, kv_only)?);
                pass.extend(h.gemm_into(k, q, Epilogue::None, q_out)?);
            }
        }
        Ok(())
    }

    /// One layer of the forward, its activations kept.
    fn record_forward_layer(
        &self,
        model: &Model,
        w: &Weights,
        l: usize,
        view: ViewKeys<'_>,
        step: usize,
        pass: &mut Pass,
    ) -> Result<()> {
        let (k, cfg) = (&model.kernels, &model.config);
        let acts = &self.layers[l];
        let n = self.h[l].len();
        let h1 = self.input(model, w, &self.h[l], 2 * l, step, pass)?;
        self.record_qkv(model, w, l, h1, pass)?;
        pass.push(attention::attention(
            k,
            &self.attention_args(l, view, model),
        )?);
        if let Some(a_sum) = &self.a_sum {
            let keys = view.capacity + cfg.suffix_len();
            let args = self.attention_args(l, view, model);
            pass.push(attention::attention_stats(k, &args, a_sum, l * keys)?);
        }
        pass.push(elementwise::copy(k, &self.h[l], 0, &acts.h_mid, 0, n)?);
        let o = gemm::gemm(
            k,
            &acts.attn,
            &w.o_proj[l],
            None,
            self.gate(2 * l, step),
            &acts.h_mid,
        )?;
        pass.extend(o);
        let h2 = self.input(model, w, &acts.h_mid, 2 * l + 1, step, pass)?;
        let pre = OutSlice {
            tensor: &acts.pre,
            offset: 0.into(),
            stride: acts.pre.row_words(),
        };
        pass.extend(h2.gemm_into(k, &w.gate_up[l], Epilogue::None, pre)?);
        let hidden = OutSlice {
            tensor: &self.a,
            offset: 0.into(),
            stride: self.a.row_words(),
        };
        pass.extend(h2.gemm_into(k, &w.gate_up[l], Epilogue::GeGlu, hidden)?);
        pass.push(elementwise::copy(k, &acts.h_mid, 0, &self.h[l + 1], 0, n)?);
        let down = gemm::gemm(
            k,
            &self.a,
            &w.down[l],
            None,
            self.gate(2 * l + 1, step),
            &self.h[l + 1],
        )?;
        pass.extend(down);
        Ok(())
    }

    /// The backward of one step: `r`, then `dx = (∂v/∂x)ᵀ r`.
    #[allow(clippy::too_many_arguments)]
    fn record_backward(
        &self,
        model: &Model,
        w: &Weights,
        ring: &KvRing,
        view: ViewKeys<'_>,
        step: usize,
        t: f32,
        pass: &mut Pass,
    ) -> Result<()> {
        let (k, eps) = (&model.kernels, model.eps());
        let g = &self.grads;
        let depth = self.layers.len();
        pass.push(ew::rtc_error(
            k,
            &self.x,
            &self.v,
            &self.prefix,
            &self.weights,
            t,
            &g.r,
        )?);
        pass.extend(gemm_input_grad(
            k,
            &g.r,
            &w.action_out.weight,
            &g.dy,
            false,
        )?);
        let last = self.cond(2 * depth, step);
        pass.push(ada_rms_norm_backward(
            k,
            &self.h[depth],
            &g.dy,
            last,
            eps,
            &g.dh,
            false,
        )?);
        for l in (0..self.layers.len()).rev() {
            let view = ViewKeys {
                ring: &ring.layers[l],
                ..view
            };
            self.record_backward_layer(model, w, l, view, step, pass)?;
        }
        Ok(())
    }

    /// `dx` through `action_in_proj`, then the update `x ← x − dt·v +
    /// dt·w(t)·(r − t·dx)`: one dispatch where the weight is in one part.
    fn record_update(&self, model: &Model, w: &Weights, t: f32, pass: &mut Pass) -> Result<()> {
        let k = &model.kernels;
        let g = &self.grads;
        let dt = 1.0 / self.steps as f32;
        let wg = guidance_weight(f64::from(t), self.options.max_guidance) as f32;
        let w_in = &w.action_in.weight;
        let vr = (&self.v, &g.r);
        match gemm_input_grad_rtc_update(k, &g.dh, w_in, vr, (t, dt, wg), &self.x)? {
            Some(fused) => pass.extend(fused),
            None => {
                pass.extend(gemm_input_grad(k, &g.dh, w_in, &g.dx, false)?);
                pass.push(ew::rtc_update(k, &self.v, &g.r, &g.dx, t, dt, wg, &self.x)?);
            }
        }
        Ok(())
    }

    /// One layer of the backward: `dh` in, `dh` out (the layer's input's).
    fn record_backward_layer(
        &self,
        model: &Model,
        w: &Weights,
        l: usize,
        view: ViewKeys<'_>,
        step: usize,
        pass: &mut Pass,
    ) -> Result<()> {
        let (k, cfg, eps) = (&model.kernels, &model.config, model.eps());
        let e = &cfg.expert;
        let (we, kv) = (e.width, cfg.kv_width());
        let qw = e.heads * e.head_dim;
        let g = &self.grads;
        let acts = &self.layers[l];
        let gate = |i: usize| (step * 3 * we + 2 * we, i);
        // The gated residuals' gates fold into their GEMMs' input gradients.
        let (off, i) = gate(2 * l + 1);
        let down_gate = (&self.time.tables[i], off);
        match gemm_input_grad_geglu(k, &g.dh, down_gate, &w.down[l], &acts.pre, &g.dpre)? {
            Some(fused) => pass.extend(fused),
            None => {
                let da = g.da.as_ref().ok_or_else(|| {
                    EngineError::Internal("no scratch for a down projection in parts".into())
                })?;
                pass.extend(gemm_input_grad_scaled(
                    k, &g.dh, down_gate, &w.down[l], da, false,
                )?);
                pass.push(ew::geglu_backward(k, &acts.pre, da, &g.dpre)?);
            }
        }
        pass.extend(gemm_input_grad(k, &g.dpre, &w.gate_up[l], &g.dy, false)?);
        let c2 = self.cond(2 * l + 1, step);
        pass.push(ada_rms_norm_backward(
            k,
            &acts.h_mid,
            &g.dy,
            c2,
            eps,
            &g.dh,
            true,
        )?);
        let (off, i) = gate(2 * l);
        let o_gate = (&self.time.tables[i], off);
        pass.extend(gemm_input_grad_scaled(
            k,
            &g.dh,
            o_gate,
            &w.o_proj[l],
            &g.datt,
            false,
        )?);
        let grads = AttentionGrads {
            dout: &g.datt,
            dq: &g.dq,
            dk: &g.dk,
            dv: &g.dv,
        };
        pass.extend(attention_backward(
            k,
            &self.attention_args(l, view, model),
            &grads,
        )?);
        let (dq, dk, dv) = (&g.dq, &g.dk, &g.dv);
        match &w.qkv[l] {
            QkvWeights::Joined(j) => {
                let members = [(dq, 0..qw), (dk, qw..qw + kv), (dv, qw + kv..qw + 2 * kv)];
                pass.extend(gemm_input_grad_members(k, &members, j, &g.dy, false)?);
            }
            QkvWeights::Apart { q, kv: j } => {
                pass.extend(gemm_input_grad_rows(k, dq, q, 0..qw, &g.dy, false)?);
                let members = [(dk, 0..kv), (dv, kv..2 * kv)];
                pass.extend(gemm_input_grad_members(k, &members, j, &g.dy, true)?);
            }
        }
        let c1 = self.cond(2 * l, step);
        pass.push(ada_rms_norm_backward(
            k, &self.h[l], &g.dy, c1, eps, &g.dh, true,
        )?);
        Ok(())
    }

    /// Writes the noise `X₀` `[H, D]`, the state `[D]` and the prefix (its
    /// actions and, from its delay and end, the weights `W`).
    pub fn set_inputs(
        &self,
        model: &Model,
        noise: &[f32],
        state: &[f32],
        prefix: &RtcPrefix<'_>,
    ) -> Result<()> {
        let cfg = &model.config;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        if noise.len() != h * d || state.len() != d {
            return Err(EngineError::Input(format!(
                "noise must be [{h}, {d}] and state [{d}], got {} and {} values",
                noise.len(),
                state.len()
            )));
        }
        // Checked before anything is written: a bad prefix leaves the inputs.
        prefix.check(h, d)?;
        let gpu = model.gpu();
        self.x.write_f32_at(gpu, self.junk * d, noise)?;
        self.state.write_f32(gpu, state)?;
        self.set_prefix(model, prefix)
    }

    /// Writes the prefix alone (its actions and weights `W`), for a solve
    /// sharing the plain one's inputs (written by its `set_inputs`).
    pub fn set_prefix(&self, model: &Model, prefix: &RtcPrefix<'_>) -> Result<()> {
        let cfg = &model.config;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        prefix.check(h, d)?;
        let gpu = model.gpu();
        self.prefix
            .write_f32_at(gpu, self.junk * d, prefix.actions)?;
        let mut wts = vec![0.0f32; self.junk];
        wts.extend(
            prefix
                .weights(h, self.options.schedule)
                .iter()
                .map(|&v| v as f32),
        );
        self.weights.write_f32(gpu, &wts)?;
        Ok(())
    }

    /// The recorded dispatches.
    pub fn dispatch_list(&self) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.pass.dispatches.iter()
    }

    /// Runs the whole guided solve.
    pub fn run(&self, model: &Model) -> Result<()> {
        Ok(run(model.gpu(), &self.pass.refs())?)
    }

    /// The actions `[H, D]`.
    pub fn actions(&self, model: &Model) -> Result<Vec<f32>> {
        let all = self.x.to_vec_with(model.gpu(), &self.readback)?;
        Ok(all[self.junk * model.config.action_dim..].to_vec())
    }

    /// Dispatches per guided solve.
    pub fn dispatches(&self) -> usize {
        self.pass.len()
    }

    /// Device bytes of the saved activations (what the backward reads), and
    /// of the gradients' scratch.
    pub fn saved_bytes(&self) -> (u64, u64) {
        let acts: u64 = self.h.iter().map(Tensor::bytes).sum::<u64>()
            + self.v.bytes()
            + self
                .layers
                .iter()
                .map(|a| {
                    a.h_mid.bytes()
                        + a.q.bytes()
                        + a.own.bytes()
                        + a.attn.bytes()
                        + a.lse.bytes()
                        + a.pre.bytes()
                })
                .sum::<u64>();
        let g = &self.grads;
        let grads = [
            &g.r, &g.dy, &g.dh, &g.dpre, &g.datt, &g.dq, &g.dk, &g.dv, &g.dx,
        ]
        .iter()
        .chain(&g.da.as_ref())
        .map(|t| t.bytes())
        .sum();
        (acts, grads)
    }

    /// Device bytes of the block's own buffers.
    pub fn bytes(&self) -> u64 {
        let (a, g) = self.saved_bytes();
        a + g
            + [
                &self.x,
                &self.state,
                &self.prefix,
                &self.weights,
                &self.y,
                &self.a,
                &self.state_tok,
                &self.rope,
                &self.own_rank,
            ]
            .iter()
            .map(|t| t.bytes())
            .sum::<u64>()
            + self.time.bytes()
    }
}
