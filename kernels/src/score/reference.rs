//! CPU references of the score family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

/// [`ema`] on the host in f64: `scores` `[R, L, P]`, `a_sum` `[L, a_stride]`,
/// `view` the entries (ring slot, position) in order.
#[allow(clippy::too_many_arguments)]
pub fn ema_reference(
    scores: &mut [f32],
    layers: usize,
    positions: usize,
    a_sum: &[f32],
    a_stride: usize,
    view: &[(u32, u32)],
    rho: f32,
    scale: f32,
) {
    let (rho, scale) = (rho as f64, scale as f64);
    for (i, &(slot, pos)) in view.iter().enumerate() {
        for l in 0..layers {
            let at = (slot as usize * layers + l) * positions + pos as usize;
            let a = a_sum[l * a_stride + i] as f64 * scale;
            scores[at] = (rho * scores[at] as f64 + (1.0 - rho) * a) as f32;
        }
    }
}

/// [`ema_block`] on the host in f64: ring slot `slot`, valid positions only.
#[allow(clippy::too_many_arguments)]
pub fn ema_block_reference(
    scores: &mut [f32],
    layers: usize,
    positions: usize,
    a_sum: &[f32],
    a_stride: usize,
    a_offset: usize,
    validity: &[u32],
    slot: usize,
    rho: f32,
    scale: f32,
) {
    let (rho, scale) = (rho as f64, scale as f64);
    for j in (0..positions).filter(|&j| validity[slot * positions + j] != 0) {
        for l in 0..layers {
            let at = (slot * layers + l) * positions + j;
            let a = a_sum[l * a_stride + a_offset + j] as f64 * scale;
            scores[at] = (rho * scores[at] as f64 + (1.0 - rho) * a) as f32;
        }
    }
}
