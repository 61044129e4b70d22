//! The action expert in f64 with a tape, and its vector–Jacobian product
//! `(∂v/∂X)ᵀ·r` (SPEC §10): the yardstick of the GPU's backward pass.
//!
//! [`RefModel::expert_tape`] runs the velocity of [`RefModel::velocity`] in
//! f64 without any rounding between operations (the weights are the f32
//! checkpoint values, the time condition and the adaRMS modulations are the
//! f32 reference's, fixed: `t` does not depend on `X`), keeping what the
//! backward needs; [`RefModel::expert_vjp`] runs the backward of each
//! operation ([`super::backward`]) in reverse. Only `X` is differentiated:
//! the prefix's keys and values, the state token's projection, the weights
//! and the modulations are constants. The prefix's keys enter with RoPE at
//! their view positions `0..len(view)`, the suffix's at `len(view) + j`.

use super::backward::{self as op, Attention, AttentionOut};
use super::{check_len, check_view, input_err, Condition, RefModel};
use crate::error::Result;
use crate::layout::EXPERT;

/// One layer's saved activations.
struct LayerTape {
    h_in: Vec<f64>,
    inv1: Vec<f64>,
    m1: Vec<f64>,
    q: Vec<f64>,
    k: Vec<f64>,
    v: Vec<f64>,
    fixed_k: Vec<f64>,
    fixed_v: Vec<f64>,
    att: AttentionOut,
    h_mid: Vec<f64>,
    inv2: Vec<f64>,
    m2: Vec<f64>,
    /// `[n, 2·mlp]`: `gate_proj` then `up_proj` per row.
    pre: Vec<f64>,
}

/// What [`RefModel::expert_tape`] keeps, and the velocity it computed.
pub struct ExpertTape {
    /// `v(X, t)` in f64, `[H, D]`.
    pub v: Vec<f64>,
    layers: Vec<LayerTape>,
    h_final: Vec<f64>,
    inv_final: Vec<f64>,
    m_final: Vec<f64>,
}

impl RefModel<'_> {
    fn modulation(&self, name: &str, c: &[f32]) -> Result<Vec<f64>> {
        let we = self.cfg.expert.width;
        let m = self.linear(name, c, 1, we, 3 * we, true, super::Act::None)?;
        Ok(m.into_iter().map(f64::from).collect())
    }

    fn f64_linear(
        &self,
        prefix: &str,
        x: &[f64],
        inp: usize,
        out: usize,
        bias: bool,
    ) -> Result<Vec<f64>> {
        let (w, b) = self.linear_weights(prefix, inp, out, bias)?;
        Ok(op::linear(x, w, b, inp, out))
    }

    fn linear_back(&self, prefix: &str, dy: &[f64], inp: usize, out: usize) -> Result<Vec<f64>> {
        let w = self.tensor(&format!("{prefix}.weight"), &[out, inp])?;
        Ok(op::linear_backward(dy, w, inp, out))
    }

    /// The prefix's keys (RoPE at their view positions) and values of layer `l`.
    fn fixed_kv(&self, cond: &Condition<'_>, l: usize) -> (Vec<f64>, Vec<f64>) {
        let cfg = self.cfg;
        let (nkv, dh, kvw) = (cfg.vlm.kv_heads, cfg.vlm.head_dim, cfg.kv_width());
        let (mut k, mut v) = (Vec::new(), Vec::new());
        for (pos, &(b, s)) in cond.view.iter().enumerate() {
            let block = &cond.blocks[b];
            let kr = &block.k[l][s * kvw..(s + 1) * kvw];
            for g in 0..nkv {
                let head: Vec<f64> = kr[g * dh..(g + 1) * dh].iter().map(|&x| x as f64).collect();
                k.extend(op::rope(&head, pos, cfg.vlm.rope_theta, false));
            }
            v.extend(block.v[l][s * kvw..(s + 1) * kvw].iter().map(|&x| x as f64));
        }
        (k, v)
    }

    /// RoPE (or its inverse) of every head of `x` `[n, heads, dh]`, token `i`
    /// at position `first + i`.
    fn rope_rows(&self, x: &[f64], heads: usize, first: usize, inverse: bool) -> Vec<f64> {
        let dh = self.cfg.expert.head_dim;
        x.chunks(dh)
            .enumerate()
            .flat_map(|(r, head)| {
                op::rope(head, first + r / heads, self.cfg.vlm.rope_theta, inverse)
            })
            .collect()
    }

    /// The velocity `v(X, t)` in f64 with its tape, for `x` `[H, D]`.
    pub fn expert_tape(
        &self,
        x: &[f64],
        tau: f32,
        state: &[f32],
        cond: &Condition<'_>,
    ) -> Result<ExpertTape> {
        let cfg = self.cfg;
        let e = &cfg.expert;
        let (hz, d, we, kvw, n) = (
            cfg.action_horizon,
            cfg.action_dim,
            e.width,
            cfg.kv_width(),
            cfg.suffix_len(),
        );
        let qw = e.heads * e.head_dim;
        check_len(&format!("actions X ([H = {hz}, D = {d}])"), x.len(), hz * d)?;
        if cfg.state_token {
            check_len(&format!("state ([D = {d}])"), state.len(), d)?;
        }
        if !tau.is_finite() {
            return Err(input_err(format!("flow time τ = {tau} is not finite")));
        }
        check_view(cfg, "condition", cond.blocks, cond.view)?;
        let c = self.time_condition(tau)?;
        let mut h = Vec::with_capacity(n * we);
        if cfg.state_token {
            let s: Vec<f64> = state.iter().map(|&v| v as f64).collect();
            h.extend(self.f64_linear("state_proj", &s, d, we, true)?);
        }
        h.extend(self.f64_linear("action_in_proj", x, d, we, true)?);
        let n_view = cond.view.len();
        let state_first = cfg.state_token;
        let visible = move |i: usize, j: usize| !(state_first && i == 0 && j != 0);
        let mut layers = Vec::with_capacity(e.depth);
        for l in 0..e.depth {
            let pre = format!("{EXPERT}.layers.{l}");
            let m1 = self.modulation(&format!("{pre}.input_layernorm.dense"), &c)?;
            let (y, inv1) = op::ada_rms_norm(&h, &m1, we, cfg.norm_eps);
            let q = self.f64_linear(&format!("{pre}.self_attn.q_proj"), &y, we, qw, false)?;
            let k = self.f64_linear(&format!("{pre}.self_attn.k_proj"), &y, we, kvw, false)?;
            let v = self.f64_linear(&format!("{pre}.self_attn.v_proj"), &y, we, kvw, false)?;
            let q = self.rope_rows(&q, e.heads, n_view, false);
            let k = self.rope_rows(&k, e.kv_heads, n_view, false);
            let (fixed_k, fixed_v) = self.fixed_kv(cond, l);
            let att = Attention {
                q: &q,
                k: &k,
                v: &v,
                fixed_k: &fixed_k,
                fixed_v: &fixed_v,
                heads: e.heads,
                kv_heads: e.kv_heads,
                head_dim: e.head_dim,
                visible: &visible,
            }
            .forward();
            let o = self.f64_linear(&format!("{pre}.self_attn.o_proj"), &att.out, qw, we, false)?;
            let h_mid = gated_add(&h, &o, &m1[2 * we..]);
            let m2 = self.modulation(&format!("{pre}.post_attention_layernorm.dense"), &c)?;
            let (y2, inv2) = op::ada_rms_norm(&h_mid, &m2, we, cfg.norm_eps);
            let g = self.f64_linear(&format!("{pre}.mlp.gate_proj"), &y2, we, e.mlp, false)?;
            let u = self.f64_linear(&format!("{pre}.mlp.up_proj"), &y2, we, e.mlp, false)?;
            let pre_act: Vec<f64> = g
                .chunks(e.mlp)
                .zip(u.chunks(e.mlp))
                .flat_map(|(a, b)| a.iter().chain(b).copied())
                .collect();
            let a = op::geglu(&pre_act, e.mlp);
            let down = self.f64_linear(&format!("{pre}.mlp.down_proj"), &a, e.mlp, we, false)?;
            let h_out = gated_add(&h_mid, &down, &m2[2 * we..]);
            layers.push(LayerTape {
                h_in: std::mem::replace(&mut h, h_out),
                inv1,
                m1,
                q,
                k,
                v,
                fixed_k,
                fixed_v,
                att,
                h_mid,
                inv2,
                m2,
                pre: pre_act,
            });
        }
        let m_final = self.modulation(&format!("{EXPERT}.norm.dense"), &c)?;
        let (y, inv_final) = op::ada_rms_norm(&h, &m_final, we, cfg.norm_eps);
        let actions = &y[usize::from(cfg.state_token) * we..];
        let v = self.f64_linear("action_out_proj", actions, we, d, true)?;
        Ok(ExpertTape {
            v,
            layers,
            h_final: h,
            inv_final,
            m_final,
        })
    }

    /// `(∂v/∂X)ᵀ·r` at the tape's `X`, `[H, D]`, for `r` `[H, D]`.
    pub fn expert_vjp(&self, tape: &ExpertTape, r: &[f64]) -> Result<Vec<f64>> {
        let cfg = self.cfg;
        let e = &cfg.expert;
        let (d, we, kvw, n) = (cfg.action_dim, e.width, cfg.kv_width(), cfg.suffix_len());
        let qw = e.heads * e.head_dim;
        check_len(
            "the VJP's cotangent ([H, D])",
            r.len(),
            cfg.action_horizon * d,
        )?;
        let first = usize::from(cfg.state_token) * we;
        let mut dy = vec![0.0; n * we];
        dy[first..].copy_from_slice(&self.linear_back("action_out_proj", r, we, d)?);
        let mut dh =
            op::ada_rms_norm_backward(&dy, &tape.h_final, &tape.inv_final, &tape.m_final, we);
        let n_view = tape.layers.first().map_or(0, |t| t.fixed_k.len() / kvw);
        let state_first = cfg.state_token;
        let visible = move |i: usize, j: usize| !(state_first && i == 0 && j != 0);
        for (l, t) in tape.layers.iter().enumerate().rev() {
            let pre = format!("{EXPERT}.layers.{l}");
            // h_out = h_mid + gate2 ⊙ down(geglu(pre)).
            let dd = gated(&dh, &t.m2[2 * we..]);
            let da = self.linear_back(&format!("{pre}.mlp.down_proj"), &dd, e.mlp, we)?;
            let dpre = op::geglu_backward(&da, &t.pre, e.mlp);
            let (dg, du): (Vec<f64>, Vec<f64>) = split_rows(&dpre, e.mlp);
            let mut dy2 = self.linear_back(&format!("{pre}.mlp.gate_proj"), &dg, we, e.mlp)?;
            add(
                &mut dy2,
                &self.linear_back(&format!("{pre}.mlp.up_proj"), &du, we, e.mlp)?,
            );
            add(
                &mut dh,
                &op::ada_rms_norm_backward(&dy2, &t.h_mid, &t.inv2, &t.m2, we),
            );
            // h_mid = h_in + gate1 ⊙ o_proj(attention(rope(q), rope(k), v)).
            let dout = gated(&dh, &t.m1[2 * we..]);
            let datt = self.linear_back(&format!("{pre}.self_attn.o_proj"), &dout, qw, we)?;
            let att = Attention {
                q: &t.q,
                k: &t.k,
                v: &t.v,
                fixed_k: &t.fixed_k,
                fixed_v: &t.fixed_v,
                heads: e.heads,
                kv_heads: e.kv_heads,
                head_dim: e.head_dim,
                visible: &visible,
            };
            let (dq, dk, dv) = att.backward(&t.att, &datt);
            let dq = self.rope_rows(&dq, e.heads, n_view, true);
            let dk = self.rope_rows(&dk, e.kv_heads, n_view, true);
            let mut dy = self.linear_back(&format!("{pre}.self_attn.q_proj"), &dq, we, qw)?;
            add(
                &mut dy,
                &self.linear_back(&format!("{pre}.self_attn.k_proj"), &dk, we, kvw)?,
            );
            add(
                &mut dy,
                &self.linear_back(&format!("{pre}.self_attn.v_proj"), &dv, we, kvw)?,
            );
            add(
                &mut dh,
                &op::ada_rms_norm_backward(&dy, &t.h_in, &t.inv1, &t.m1, we),
            );
        }
        self.linear_back("action_in_proj", &dh[first..], d, we)
    }
}

/// `h + gate ⊙ f`, one gate row for every row.
fn gated_add(h: &[f64], f: &[f64], gate: &[f64]) -> Vec<f64> {
    let w = gate.len();
    h.iter()
        .zip(f)
        .enumerate()
        .map(|(i, (a, b))| a + gate[i % w] * b)
        .collect()
}

/// `dh ⊙ gate`, one gate row for every row.
fn gated(dh: &[f64], gate: &[f64]) -> Vec<f64> {
    let w = gate.len();
    dh.iter()
        .enumerate()
        .map(|(i, a)| a * gate[i % w])
        .collect()
}

fn add(acc: &mut [f64], x: &[f64]) {
    for (a, b) in acc.iter_mut().zip(x) {
        *a += b;
    }
}

/// `[rows, 2·w]` → the first and second halves of every row.
fn split_rows(x: &[f64], w: usize) -> (Vec<f64>, Vec<f64>) {
    let a = x
        .chunks(2 * w)
        .flat_map(|r| r[..w].iter().copied())
        .collect();
    let b = x
        .chunks(2 * w)
        .flat_map(|r| r[w..].iter().copied())
        .collect();
    (a, b)
}
