//! The action expert's operations and their backward passes with respect to
//! the input only (weights and the time condition fixed), in f64: the
//! building blocks of the vector–Jacobian product of real-time chunking
//! (SPEC §10). Each `*_backward` takes the output's gradient and what the
//! forward kept, and returns the input's gradient.
//!
//! | op | forward | input gradient |
//! |---|---|---|
//! | Linear `[out, inp]` | `y = x·Wᵀ + b` | `dx = dy·W` |
//! | adaptive RMSNorm | `y = x·r·(1 + s) + shift`, `r = (mean(x²) + ε)^−½` | `dx = r·(g − x̂·mean(g ⊙ x̂))`, `g = dy ⊙ (1 + s)`, `x̂ = x·r` |
//! | RoPE (rotate-half) | rotation by `pos·θ^(−2i/dh)` | rotation by the negated angle |
//! | GeGLU | `a = gelu_tanh(p)·u` | `dp = da·u·gelu′(p)`, `du = da·gelu(p)` |
//! | gated residual | `h ← h + gate ⊙ f` | `df = dh ⊙ gate`, `dh` passes |
//! | attention | `o = softmax(q·kᵀ/√dh)·v` over fixed keys ⊕ own keys | `dq`, and `dk`, `dv` of the own keys only |

use d2vla_kernels::gemm::gelu_tanh;

/// `x·Wᵀ (+ b)` for `x` `[rows, inp]` and `w` `[out, inp]`.
pub fn linear(x: &[f64], w: &[f32], b: Option<&[f32]>, inp: usize, out: usize) -> Vec<f64> {
    let rows = x.len() / inp;
    let mut y = vec![0.0; rows * out];
    for r in 0..rows {
        let xr = &x[r * inp..(r + 1) * inp];
        for o in 0..out {
            let wr = &w[o * inp..(o + 1) * inp];
            let s: f64 = xr.iter().zip(wr).map(|(a, &b)| a * b as f64).sum();
            y[r * out + o] = s + b.map_or(0.0, |b| b[o] as f64);
        }
    }
    y
}

/// The input gradient of [`linear`]: `dx = dy·W`, `[rows, inp]`.
pub fn linear_backward(dy: &[f64], w: &[f32], inp: usize, out: usize) -> Vec<f64> {
    let rows = dy.len() / out;
    let mut dx = vec![0.0; rows * inp];
    for r in 0..rows {
        let dr = &mut dx[r * inp..(r + 1) * inp];
        for o in 0..out {
            let g = dy[r * out + o];
            if g == 0.0 {
                continue;
            }
            for (d, &wv) in dr.iter_mut().zip(&w[o * inp..(o + 1) * inp]) {
                *d += g * wv as f64;
            }
        }
    }
    dx
}

/// Adaptive RMSNorm of SPEC §1 with one modulation row `m = [scale | shift |
/// gate]` for every row; returns `y` and each row's `r`.
pub fn ada_rms_norm(x: &[f64], m: &[f64], width: usize, eps: f64) -> (Vec<f64>, Vec<f64>) {
    let mut y = Vec::with_capacity(x.len());
    let mut inv = Vec::with_capacity(x.len() / width);
    for row in x.chunks(width) {
        let r = 1.0 / (row.iter().map(|v| v * v).sum::<f64>() / width as f64 + eps).sqrt();
        inv.push(r);
        y.extend((0..width).map(|j| row[j] * r * (1.0 + m[j]) + m[width + j]));
    }
    (y, inv)
}

/// The input gradient of [`ada_rms_norm`] (the modulation fixed).
pub fn ada_rms_norm_backward(
    dy: &[f64],
    x: &[f64],
    inv: &[f64],
    m: &[f64],
    width: usize,
) -> Vec<f64> {
    let mut dx = Vec::with_capacity(x.len());
    for ((row, drow), &r) in x.chunks(width).zip(dy.chunks(width)).zip(inv) {
        let g: Vec<f64> = (0..width).map(|j| drow[j] * (1.0 + m[j])).collect();
        let mean_gx = (0..width).map(|j| g[j] * row[j] * r).sum::<f64>() / width as f64;
        dx.extend((0..width).map(|j| r * (g[j] - row[j] * r * mean_gx)));
    }
    dx
}

/// RoPE of one head vector at `pos` (rotate-half layout, SPEC §2); with
/// `inverse` the rotation by the negated angle: the transpose, so also the
/// backward of the forward rotation.
pub fn rope(x: &[f64], pos: usize, theta: f64, inverse: bool) -> Vec<f64> {
    let dh = x.len();
    let half = dh / 2;
    let mut out = vec![0.0; dh];
    for i in 0..half {
        let a = pos as f64 * theta.powf(-2.0 * i as f64 / dh as f64);
        let (s, c) = a.sin_cos();
        let s = if inverse { -s } else { s };
        out[i] = x[i] * c - x[i + half] * s;
        out[i + half] = x[i + half] * c + x[i] * s;
    }
    out
}

/// The derivative of `gelu_tanh`.
pub fn gelu_tanh_grad(v: f64) -> f64 {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    let u = c * (v + 0.044715 * v * v * v);
    let th = u.tanh();
    0.5 * (1.0 + th) + 0.5 * v * (1.0 - th * th) * c * (1.0 + 3.0 * 0.044715 * v * v)
}

/// GeGLU on `[rows, 2·mlp]` pre-activations laid out `[gate | up]` per row
/// (`gate_proj` then `up_proj`): `gelu_tanh(gate)·up`, `[rows, mlp]`.
pub fn geglu(pre: &[f64], mlp: usize) -> Vec<f64> {
    pre.chunks(2 * mlp)
        .flat_map(|r| (0..mlp).map(move |j| gelu_tanh(r[j]) * r[mlp + j]))
        .collect()
}

/// The input gradient of [`geglu`], `[rows, 2·mlp]` as `pre`.
pub fn geglu_backward(da: &[f64], pre: &[f64], mlp: usize) -> Vec<f64> {
    let mut d = Vec::with_capacity(pre.len());
    for (r, g) in pre.chunks(2 * mlp).zip(da.chunks(mlp)) {
        d.extend((0..mlp).map(|j| g[j] * r[mlp + j] * gelu_tanh_grad(r[j])));
        d.extend((0..mlp).map(|j| g[j] * gelu_tanh(r[j])));
    }
    d
}

/// Attention of the suffix's `n` queries over `fixed` keys (the prefix's,
/// RoPE applied, constant) and the suffix's own `n` keys (RoPE applied).
/// Layouts: `q` `[n, nh, dh]`; `k`, `v` `[n, nkv, dh]`; `fixed_k`, `fixed_v`
/// `[n_fixed, nkv, dh]`. `visible(i, j)` says whether query `i` sees own key
/// `j` (fixed keys are always visible).
pub struct Attention<'a> {
    pub q: &'a [f64],
    pub k: &'a [f64],
    pub v: &'a [f64],
    pub fixed_k: &'a [f64],
    pub fixed_v: &'a [f64],
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub visible: &'a dyn Fn(usize, usize) -> bool,
}

/// What the attention forward keeps: the output `[n, nh, dh]` and the
/// probabilities `[n, nh, n_fixed + n]` (0 where not visible).
pub struct AttentionOut {
    pub out: Vec<f64>,
    pub p: Vec<f64>,
}

impl Attention<'_> {
    fn dims(&self) -> (usize, usize, usize) {
        let n = self.q.len() / (self.heads * self.head_dim);
        let kv = self.kv_heads * self.head_dim;
        (n, self.fixed_k.len() / kv, n + self.fixed_k.len() / kv)
    }

    /// Key `j` of kv head `g`: the fixed keys first, then the own ones.
    fn key<'b>(&'b self, fixed: &'b [f64], own: &'b [f64], j: usize, g: usize) -> &'b [f64] {
        let (dh, nkv) = (self.head_dim, self.kv_heads);
        let n_fixed = fixed.len() / (nkv * dh);
        let (src, row) = if j < n_fixed {
            (fixed, j)
        } else {
            (own, j - n_fixed)
        };
        &src[(row * nkv + g) * dh..(row * nkv + g + 1) * dh]
    }

    pub fn forward(&self) -> AttentionOut {
        let (nh, dh) = (self.heads, self.head_dim);
        let (n, n_fixed, nk) = self.dims();
        let group = nh / self.kv_heads;
        let scale = 1.0 / (dh as f64).sqrt();
        let mut out = vec![0.0; n * nh * dh];
        let mut p = vec![0.0; n * nh * nk];
        for i in 0..n {
            for h in 0..nh {
                let g = h / group;
                let qv = &self.q[(i * nh + h) * dh..(i * nh + h + 1) * dh];
                let pr = &mut p[(i * nh + h) * nk..(i * nh + h + 1) * nk];
                let mut mx = f64::NEG_INFINITY;
                for (j, s) in pr.iter_mut().enumerate() {
                    if j >= n_fixed && !(self.visible)(i, j - n_fixed) {
                        *s = f64::NEG_INFINITY;
                        continue;
                    }
                    let kv = self.key(self.fixed_k, self.k, j, g);
                    *s = qv.iter().zip(kv).map(|(a, b)| a * b).sum::<f64>() * scale;
                    mx = mx.max(*s);
                }
                let mut l = 0.0;
                for s in pr.iter_mut() {
                    *s = (*s - mx).exp();
                    l += *s;
                }
                let o = &mut out[(i * nh + h) * dh..(i * nh + h + 1) * dh];
                for (j, s) in pr.iter_mut().enumerate() {
                    *s /= l;
                    let vv = self.key(self.fixed_v, self.v, j, g);
                    for (od, vd) in o.iter_mut().zip(vv) {
                        *od += *s * vd;
                    }
                }
            }
        }
        AttentionOut { out, p }
    }

    /// The input gradients `(dq, dk, dv)` of the queries and the own keys
    /// and values from the output's gradient `dout` `[n, nh, dh]`.
    pub fn backward(&self, fwd: &AttentionOut, dout: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (nh, dh) = (self.heads, self.head_dim);
        let (n, n_fixed, nk) = self.dims();
        let group = nh / self.kv_heads;
        let scale = 1.0 / (dh as f64).sqrt();
        let mut dq = vec![0.0; self.q.len()];
        let mut dk = vec![0.0; self.k.len()];
        let mut dv = vec![0.0; self.v.len()];
        for i in 0..n {
            for h in 0..nh {
                let g = h / group;
                let row = i * nh + h;
                let pr = &fwd.p[row * nk..(row + 1) * nk];
                let dor = &dout[row * dh..(row + 1) * dh];
                // dp_j = dO·v_j; ds_j = p_j (dp_j − Σ p·dp).
                let dp: Vec<f64> = (0..nk)
                    .map(|j| {
                        let vv = self.key(self.fixed_v, self.v, j, g);
                        dor.iter().zip(vv).map(|(a, b)| a * b).sum()
                    })
                    .collect();
                let mean: f64 = pr.iter().zip(&dp).map(|(a, b)| a * b).sum();
                let qv = &self.q[row * dh..(row + 1) * dh];
                for j in 0..nk {
                    if pr[j] == 0.0 {
                        continue;
                    }
                    let ds = pr[j] * (dp[j] - mean) * scale;
                    let kv = self.key(self.fixed_k, self.k, j, g);
                    for d in 0..dh {
                        dq[row * dh + d] += ds * kv[d];
                    }
                    if j >= n_fixed {
                        let base = ((j - n_fixed) * self.kv_heads + g) * dh;
                        for d in 0..dh {
                            dk[base + d] += ds * qv[d];
                            dv[base + d] += pr[j] * dor[d];
                        }
                    }
                }
            }
        }
        (dq, dk, dv)
    }
}

#[cfg(test)]
mod tests {
    //! Each op's backward against central differences of its forward in f64.
    use super::*;
    use crate::layout::SplitMix64;

    fn normal(seed: u64, n: usize) -> Vec<f64> {
        let mut rng = SplitMix64::new(seed);
        (0..n).map(|_| rng.normal() as f64).collect()
    }

    fn dot(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    /// `⟨r, f(x)⟩`'s gradient by central differences, coordinate by coordinate.
    fn numeric(f: &dyn Fn(&[f64]) -> Vec<f64>, x: &[f64], r: &[f64]) -> Vec<f64> {
        let eps = 1e-6;
        (0..x.len())
            .map(|i| {
                let (mut a, mut b) = (x.to_vec(), x.to_vec());
                a[i] += eps;
                b[i] -= eps;
                (dot(r, &f(&a)) - dot(r, &f(&b))) / (2.0 * eps)
            })
            .collect()
    }

    fn assert_close(got: &[f64], want: &[f64], what: &str) {
        let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= 1e-6 * scale, "{what} [{i}]: {g} vs {w}");
        }
    }

    #[test]
    fn linear_norm_rope_and_geglu_backward_match_differences() {
        let (inp, out, rows) = (5, 3, 2);
        let w: Vec<f32> = normal(1, out * inp).iter().map(|&v| v as f32).collect();
        let x = normal(2, rows * inp);
        let r = normal(3, rows * out);
        let f = |x: &[f64]| linear(x, &w, None, inp, out);
        assert_close(
            &linear_backward(&r, &w, inp, out),
            &numeric(&f, &x, &r),
            "linear",
        );

        let width = 6;
        let m: Vec<f64> = normal(4, 3 * width).iter().map(|v| 0.5 * v).collect();
        let x = normal(5, 3 * width);
        let r = normal(6, 3 * width);
        let f = |x: &[f64]| ada_rms_norm(x, &m, width, 1e-6).0;
        let (_, inv) = ada_rms_norm(&x, &m, width, 1e-6);
        let got = ada_rms_norm_backward(&r, &x, &inv, &m, width);
        assert_close(&got, &numeric(&f, &x, &r), "adaRMS");

        let x = normal(7, 8);
        let r = normal(8, 8);
        let f = |x: &[f64]| rope(x, 13, 10000.0, false);
        assert_close(&rope(&r, 13, 10000.0, true), &numeric(&f, &x, &r), "rope");

        let mlp = 4;
        let pre: Vec<f64> = normal(9, 2 * 2 * mlp).iter().map(|v| 2.0 * v).collect();
        let r = normal(10, 2 * mlp);
        let f = |x: &[f64]| geglu(x, mlp);
        assert_close(
            &geglu_backward(&r, &pre, mlp),
            &numeric(&f, &pre, &r),
            "geglu",
        );
    }

    #[test]
    fn attention_backward_matches_differences() {
        // GQA (4 heads over 2 kv heads), 3 fixed keys, 4 own tokens, the
        // first own token seeing only itself among own keys.
        let (nh, nkv, dh, n, nf) = (4, 2, 4, 4, 3);
        let q = normal(11, n * nh * dh);
        let k = normal(12, n * nkv * dh);
        let v = normal(13, n * nkv * dh);
        let fk = normal(14, nf * nkv * dh);
        let fv = normal(15, nf * nkv * dh);
        let r = normal(16, n * nh * dh);
        let visible = |i: usize, j: usize| !(i == 0 && j != 0);
        let run = |q: &[f64], k: &[f64], v: &[f64]| {
            Attention {
                q,
                k,
                v,
                fixed_k: &fk,
                fixed_v: &fv,
                heads: nh,
                kv_heads: nkv,
                head_dim: dh,
                visible: &visible,
            }
            .forward()
            .out
        };
        let att = Attention {
            q: &q,
            k: &k,
            v: &v,
            fixed_k: &fk,
            fixed_v: &fv,
            heads: nh,
            kv_heads: nkv,
            head_dim: dh,
            visible: &visible,
        };
        let fwd = att.forward();
        let (dq, dk, dv) = att.backward(&fwd, &r);
        assert_close(&dq, &numeric(&|x| run(x, &k, &v), &q, &r), "dq");
        assert_close(&dk, &numeric(&|x| run(&q, x, &v), &k, &r), "dk");
        assert_close(&dv, &numeric(&|x| run(&q, &k, x), &v, &r), "dv");
    }
}
