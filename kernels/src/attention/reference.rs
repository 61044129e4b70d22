//! CPU references of the attention family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

use super::*;

/// Host copies of an attention call's inputs, for the reference.
pub struct RefInputs<'a> {
    /// `[nq, nh, dh]`
    pub q: &'a [f32],
    /// Ring K and V, `[slots, P, nkv, dh]` each.
    pub ring_k: &'a [f32],
    pub ring_v: &'a [f32],
    pub positions: usize,
    /// Own K and V, `[nq, nkv, dh]` each.
    pub own_k: &'a [f32],
    pub own_v: &'a [f32],
    pub own_valid: &'a [bool],
    /// `(slot, token)` entries in view order.
    pub view: &'a [(usize, usize)],
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub theta: f64,
    pub state_first: bool,
    /// Evaluate only these queries (the others' outputs stay 0 and their
    /// probabilities are left out of `a_sum`); all queries when `None`.
    pub only_queries: Option<&'a [usize]>,
}

/// What the reference computes: output `[nq, nh, dh]`, lse `[nq, nh]` and
/// the per-key probability sums (view entries, then own tokens).
pub struct RefOutput {
    pub out: Vec<f64>,
    pub lse: Vec<f64>,
    pub a_sum: Vec<f64>,
}

fn rope_f64(x: &[f32], pos: usize, theta: f64) -> Vec<f64> {
    let dh = x.len();
    let half = dh / 2;
    let mut out = vec![0.0; dh];
    for i in 0..half {
        let a = pos as f64 * theta.powf(-2.0 * i as f64 / dh as f64);
        let (s, c) = a.sin_cos();
        let (x1, x2) = (x[i] as f64, x[i + half] as f64);
        out[i] = x1 * c - x2 * s;
        out[i + half] = x2 * c + x1 * s;
    }
    out
}

/// Dense masked attention, built explicitly: every (query, key) score, the
/// visibility mask of SPEC §2, softmax over the visible keys.
pub fn reference(r: &RefInputs<'_>) -> RefOutput {
    let (nh, nkv, dh) = (r.heads, r.kv_heads, r.head_dim);
    let nq = r.own_valid.len();
    let g = nh / nkv;
    let n_view = r.view.len();
    let ranks = own_ranks(r.own_valid);
    // Keys: (is_own, index, position), valid only.
    let mut keys: Vec<(bool, usize, usize)> = r
        .view
        .iter()
        .enumerate()
        .map(|(i, _)| (false, i, i))
        .collect();
    for (j, &rank) in ranks.iter().enumerate().take(nq) {
        if rank != INVALID {
            keys.push((true, j, n_view + rank as usize));
        }
    }
    let kvec = |own: bool, idx: usize, kvh: usize, v: bool| -> &[f32] {
        let (base, src) = if own {
            ((idx * nkv + kvh) * dh, if v { r.own_v } else { r.own_k })
        } else {
            let (slot, tok) = r.view[idx];
            (
                ((slot * r.positions + tok) * nkv + kvh) * dh,
                if v { r.ring_v } else { r.ring_k },
            )
        };
        &src[base..base + dh]
    };
    let mut out = vec![0.0; nq * nh * dh];
    let mut lse = vec![f64::NEG_INFINITY; nq * nh];
    let mut a_sum = vec![0.0; n_view + nq];
    let scale = 1.0 / (dh as f64).sqrt();
    for qi in 0..nq {
        if ranks[qi] == INVALID || r.only_queries.is_some_and(|o| !o.contains(&qi)) {
            continue;
        }
        let qpos = n_view + ranks[qi] as usize;
        for h in 0..nh {
            let kvh = h / g;
            let qv = rope_f64(
                &r.q[(qi * nh + h) * dh..(qi * nh + h + 1) * dh],
                qpos,
                r.theta,
            );
            let mut scores = Vec::with_capacity(keys.len());
            for &(own, idx, pos) in &keys {
                // The state token (own 0 in D²-VLA mode) sees only itself among own tokens.
                let visible = !(own && r.state_first && qi == 0 && idx != 0);
                if !visible {
                    scores.push(None);
                    continue;
                }
                let kv = rope_f64(kvec(own, idx, kvh, false), pos, r.theta);
                let s: f64 = qv.iter().zip(&kv).map(|(a, b)| a * b).sum::<f64>() * scale;
                scores.push(Some(s));
            }
            let m = scores
                .iter()
                .flatten()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max);
            let l: f64 = scores.iter().flatten().map(|s| (s - m).exp()).sum();
            lse[qi * nh + h] = m + l.ln();
            for (&(own, idx, _), s) in keys.iter().zip(&scores) {
                if let Some(s) = s {
                    let p = (s - m).exp() / l;
                    a_sum[if own { n_view + idx } else { idx }] += p;
                    let v = kvec(own, idx, kvh, true);
                    for d in 0..dh {
                        out[(qi * nh + h) * dh + d] += p * v[d] as f64;
                    }
                }
            }
        }
    }
    RefOutput { out, lse, a_sum }
}
