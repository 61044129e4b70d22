//! CPU references of the kv_residual family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// The unfused reference: the linear layer in f64, then the residual.
/// Returns `(K_ref, V_ref)`, each `[P, kv]`.
#[allow(clippy::too_many_arguments)]
pub fn reference(
    hidden: &[f32],
    fc2: &[f32],
    fc2_bias: Option<&[f32]>,
    anchor_k: &[f32],
    anchor_v: &[f32],
    valid: &[bool],
    gate_k: f32,
    gate_v: f32,
) -> (Vec<f64>, Vec<f64>) {
    let p = valid.len();
    let kv = anchor_k.len() / p.max(1);
    let m_a = hidden.len() / p.max(1);
    let (tk, tv) = ((gate_k as f64).tanh(), (gate_v as f64).tanh());
    let mut k_ref = vec![0.0; p * kv];
    let mut v_ref = vec![0.0; p * kv];
    for s in 0..p {
        let h = &hidden[s * m_a..(s + 1) * m_a];
        let delta = |n: usize| -> f64 {
            let w = &fc2[n * m_a..(n + 1) * m_a];
            h.iter()
                .zip(w)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum::<f64>()
                + fc2_bias.map_or(0.0, |b| b[n] as f64)
        };
        for n in 0..kv {
            let i = s * kv + n;
            let (dk, dv) = if valid[s] {
                (tk * delta(n), tv * delta(kv + n))
            } else {
                (0.0, 0.0)
            };
            k_ref[i] = anchor_k[i] as f64 + dk;
            v_ref[i] = anchor_v[i] as f64 + dv;
        }
    }
    (k_ref, v_ref)
}
