//! CPU references of the mha family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// Host copies of a call's inputs, laid out as [`MhaArgs`] says.
pub struct RefArgs<'a> {
    pub q: &'a [f32],
    pub q_offset: usize,
    pub q_stride: usize,
    pub k: &'a [f32],
    pub k_offset: usize,
    pub k_stride: usize,
    pub v: &'a [f32],
    pub v_offset: usize,
    pub v_stride: usize,
    pub key_valid: Option<&'a [u32]>,
    pub segments: usize,
    pub nq: usize,
    pub nk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub scale: f32,
}

/// [`mha`] in f64, every score explicit: a dense `[segments·nq, heads·head_dim]`
/// output (zero rows for queries without a valid key).
pub fn reference<'a>(a: &RefArgs<'a>) -> Vec<f64> {
    let (dh, width) = (a.head_dim, a.heads * a.head_dim);
    let mut out = vec![0.0; a.segments * a.nq * width];
    for s in 0..a.segments {
        let valid: Vec<usize> = (0..a.nk)
            .filter(|&j| a.key_valid.is_none_or(|m| m[s * a.nk + j] != 0))
            .collect();
        for i in 0..a.nq {
            let row = s * a.nq + i;
            for h in 0..a.heads {
                let q = &a.q[a.q_offset + row * a.q_stride + h * dh..][..dh];
                let key = |t: &'a [f32], off: usize, stride: usize, j: usize| {
                    &t[off + (s * a.nk + j) * stride + h * dh..][..dh]
                };
                let z: Vec<f64> = valid
                    .iter()
                    .map(|&j| {
                        let kj = key(a.k, a.k_offset, a.k_stride, j);
                        a.scale as f64
                            * q.iter()
                                .zip(kj)
                                .map(|(&x, &y)| x as f64 * y as f64)
                                .sum::<f64>()
                    })
                    .collect();
                let max = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let sum: f64 = z.iter().map(|&x| (x - max).exp()).sum();
                let o = &mut out[row * width + h * dh..][..dh];
                for (&j, &zj) in valid.iter().zip(&z) {
                    let p = (zj - max).exp() / sum;
                    for (od, &vd) in o.iter_mut().zip(key(a.v, a.v_offset, a.v_stride, j)) {
                        *od += p * vd as f64;
                    }
                }
            }
        }
    }
    out
}
