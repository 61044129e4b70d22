//! The backward kernels of real-time chunking's vector–Jacobian product
//! (SPEC §10) against their f64 CPU references on every backend: the GEMM's
//! input gradient (f32, bf16, int8 and int4 weights, accumulating or not), the adaptive
//! RMSNorm's, GeGLU's and the gated residual's. Shapes are small and odd so
//! they hit every tile edge (columns past a workgroup of 64, rows past a
//! block of 4) at a handful of pipelines a backend.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::elementwise::backward as ew;
use d2vla::kernels::gemm::backward::{
    gemm_input_grad, gemm_input_grad_geglu, gemm_input_grad_members, gemm_input_grad_reference,
    gemm_input_grad_rows, gemm_input_grad_rtc_update, gemm_input_grad_scaled,
};
use d2vla::kernels::norm::backward::{ada_rms_norm_backward, ada_rms_norm_backward_reference};
use d2vla::kernels::norm::Condition;
use d2vla::kernels::tensor::round_bf16;
use d2vla::kernels::{run, DType, Tensor};

// f32 sums of at most a few hundred products of O(1) values: 1e-5 relative
// to the row's scale is ~50× the rounding, far below any indexing bug.
const ATOL: f64 = 2e-5;
const RTOL: f64 = 2e-5;

/// The GEMM input gradient's versions to check on a backend: the one it
/// runs, and the portable one where that is the subgroup version.
fn backward_versions(b: &common::Backend) -> Vec<(String, d2vla::kernels::Kernels)> {
    let own = b.kernels.on_gpu(b.gpu()).unwrap();
    let mut all = vec![(b.name.clone(), own)];
    if b.kernels.choice().gemm_backward_sg {
        let k = b.kernels.on_gpu(b.gpu()).unwrap();
        let k = k.with_choice("gemm_backward=portable").unwrap();
        all.push((format!("{} [gemm_backward=portable]", b.name), k));
    }
    all
}

#[test]
fn gemm_input_grad_matches_reference() {
    for b in backends() {
        for (name, k) in backward_versions(b) {
            input_grad_cases(&name, &k, b.gpu());
        }
    }
}

fn input_grad_cases(name: &str, k: &d2vla::kernels::Kernels, gpu: &d2vla::kernels::Gpu) {
    // (M, N, K): one value; odd sizes (K not a multiple of an invocation's
    // 4 columns); the expert's solve (H = 10, W = 32 → D = 32); columns past
    // one workgroup (32 on a CPU adapter) and M in two and three row blocks
    // (20 → 2 × 10, 33 → 3 × 11: the block sizes of M = 10 and 11, so no
    // pipelines of their own).
    let shapes = [
        (1, 1, 1),
        (3, 5, 7),
        (10, 32, 64),
        (11, 130, 65),
        (5, 9, 129),
        (20, 6, 70),
        (33, 3, 31),
    ];
    for (i, &(m, n, kk)) in shapes.iter().enumerate() {
        let mut rng = Rng::new(40 + i as u64);
        let dy = rng.vec(m * n, 1.0);
        let w = rng.vec(n * kk, 0.5);
        let prior = rng.vec(m * kk, 1.0);
        for dtype in [DType::F32, DType::BF16] {
            for accumulate in [false, true] {
                let wt = Tensor::weight(gpu, [n, kk], dtype, &w).unwrap();
                let dyt = Tensor::from_f32(gpu, &[m, n], &dy).unwrap();
                let dxt = Tensor::from_f32(gpu, &[m, kk], &prior).unwrap();
                let d = gemm_input_grad(k, &dyt, &wt, &dxt, accumulate).unwrap();
                run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                let wr: Vec<f32> = match dtype {
                    DType::BF16 => w.iter().map(|&v| round_bf16(v)).collect(),
                    _ => w.clone(),
                };
                let want =
                    gemm_input_grad_reference(&dy, &wr, m, n, kk, accumulate.then_some(&prior));
                assert_close(
                    &format!(
                        "{} dX [{m}, {n}]·[{n}, {kk}] {dtype} accumulate {accumulate}",
                        name
                    ),
                    &dxt.to_vec(gpu).unwrap(),
                    &want,
                    ATOL,
                    RTOL,
                );
            }
        }
    }
    // A row range of a joined weight (rows 2..5 of 7), accumulating, and
    // dY of rank 3 (an attention's [nq, heads, dh] gradient).
    let mut rng = Rng::new(49);
    let (m, kk) = (6, 9);
    let w = rng.vec(7 * kk, 0.5);
    let dy = rng.vec(m * 3, 1.0);
    let prior = rng.vec(m * kk, 1.0);
    let wt = Tensor::weight(gpu, [7, kk], DType::F32, &w).unwrap();
    let dyt = Tensor::from_f32(gpu, &[m, 1, 3], &dy).unwrap();
    let dxt = Tensor::from_f32(gpu, &[m, kk], &prior).unwrap();
    let d = gemm_input_grad_rows(k, &dyt, &wt, 2..5, &dxt, true).unwrap();
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let want = gemm_input_grad_reference(&dy, &w[2 * kk..5 * kk], m, 3, kk, Some(&prior));
    assert_close(
        &format!("{} dX through rows 2..5", name),
        &dxt.to_vec(gpu).unwrap(),
        &want,
        ATOL,
        RTOL,
    );
    // The gate folded in: dX = (dY ⊙ c)·W with c from offset 2 of a row.
    let c = rng.vec(2 + 7, 1.0);
    let ct = Tensor::from_f32(gpu, &[9], &c).unwrap();
    let dy = rng.vec(m * 7, 1.0);
    let dyt = Tensor::from_f32(gpu, &[m, 7], &dy).unwrap();
    let d = gemm_input_grad_scaled(k, &dyt, (&ct, 2), &wt, &dxt, false).unwrap();
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let gated: Vec<f32> = dy
        .iter()
        .enumerate()
        .map(|(i, v)| v * c[2 + i % 7])
        .collect();
    let want = gemm_input_grad_reference(&gated, &w, m, 7, kk, None);
    assert_close(
        &format!("{} dX with a gate", name),
        &dxt.to_vec(gpu).unwrap(),
        &want,
        ATOL,
        RTOL,
    );
    // Three members of a joined weight (rows 1..3, 3..4, 4..7) in one
    // dispatch, accumulating onto dX: Σᵢ dYᵢ·W[rowsᵢ] + dX.
    let ranges = [1..3, 3..4, 4..7];
    let dys: Vec<Vec<f32>> = ranges.iter().map(|r| rng.vec(m * r.len(), 1.0)).collect();
    let dyts: Vec<Tensor> = ranges
        .iter()
        .zip(&dys)
        .map(|(r, v)| Tensor::from_f32(gpu, &[m, r.len()], v).unwrap())
        .collect();
    let members: Vec<(&Tensor, std::ops::Range<usize>)> =
        dyts.iter().zip(ranges.iter().cloned()).collect();
    let prior = rng.vec(m * kk, 1.0);
    let dxt = Tensor::from_f32(gpu, &[m, kk], &prior).unwrap();
    let d = gemm_input_grad_members(k, &members, &wt, &dxt, true).unwrap();
    assert_eq!(d.len(), 1, "one dispatch for the members of one part");
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let mut want: Vec<f64> = prior.iter().map(|&v| v as f64).collect();
    for (r, dy) in ranges.iter().zip(&dys) {
        let w_r = &w[r.start * kk..r.end * kk];
        let part = gemm_input_grad_reference(dy, w_r, m, r.len(), kk, None);
        want.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
    assert_close(
        &format!("{} dX of three members", name),
        &dxt.to_vec(gpu).unwrap(),
        &want,
        ATOL,
        RTOL,
    );
    let e = gemm_input_grad_members(k, &[(&dyts[0], 1..3), (&dyts[2], 4..7)], &wt, &dxt, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("consecutive"), "{e}");
    // The down projection with its gate and GeGLU's backward in one
    // dispatch: dpre from da = (dY ⊙ c)·W and pre [M, 2K] (gelu saturating
    // at pre 12), as geglu_backward after gemm_input_grad_scaled.
    let mut pre = rng.vec(m * 2 * kk, 4.0);
    pre[0] = 12.0;
    let pt = Tensor::from_f32(gpu, &[m, 2 * kk], &pre).unwrap();
    let dpre = Tensor::from_f32(gpu, &[m, 2 * kk], &vec![f32::NAN; m * 2 * kk]).unwrap();
    let d = gemm_input_grad_geglu(k, &dyt, (&ct, 2), &wt, &pt, &dpre)
        .unwrap()
        .expect("a weight in one part");
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let da: Vec<f32> = gemm_input_grad_reference(&gated, &w, m, 7, kk, None)
        .iter()
        .map(|&v| v as f32)
        .collect();
    assert_close(
        &format!("{} dpre through the gated down projection", name),
        &dpre.to_vec(gpu).unwrap(),
        &ew::geglu_backward_reference(&pre, &da),
        ATOL,
        RTOL,
    );
    let e = gemm_input_grad_geglu(k, &dyt, (&ct, 2), &wt, &pt, &pt)
        .unwrap_err()
        .to_string();
    assert!(e.contains("dpre must be"), "{e}");
    // The guided solve's Euler step after the gradient through W, in one
    // dispatch: x ← (x − dt·v) + dt·wg·(r − t·dY·W).
    let (t, dt, wg) = (0.7f32, 0.1f32, 3.5f32);
    let (xs, vs, rs) = (
        rng.vec(m * kk, 1.0),
        rng.vec(m * kk, 1.0),
        rng.vec(m * kk, 1.0),
    );
    let xt = Tensor::from_f32(gpu, &[m, kk], &xs).unwrap();
    let vt = Tensor::from_f32(gpu, &[m, kk], &vs).unwrap();
    let rt = Tensor::from_f32(gpu, &[m, kk], &rs).unwrap();
    let d = gemm_input_grad_rtc_update(k, &dyt, &wt, (&vt, &rt), (t, dt, wg), &xt)
        .unwrap()
        .expect("a weight in one part");
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let grad = gemm_input_grad_reference(&dy, &w, m, 7, kk, None);
    let (t, dt, wg) = (t as f64, dt as f64, wg as f64);
    let want: Vec<f64> = (0..m * kk)
        .map(|i| {
            let (x, v, r) = (xs[i] as f64, vs[i] as f64, rs[i] as f64);
            x - dt * v + dt * wg * (r - t * grad[i])
        })
        .collect();
    assert_close(
        &format!("{} the Euler step through W", name),
        &xt.to_vec(gpu).unwrap(),
        &want,
        ATOL,
        RTOL,
    );
    let e = gemm_input_grad_rtc_update(k, &dyt, &wt, (&xt, &rt), (t as f32, 0.1, 1.0), &xt)
        .unwrap_err()
        .to_string();
    assert!(e.contains("other than v"), "{e}");
    // Bad shapes are errors naming them.
    let dy = Tensor::from_f32(gpu, &[2, 3], &[0.0; 6]).unwrap();
    let w = Tensor::weight(gpu, [4, 5], DType::F32, &[0.0; 20]).unwrap();
    let dx = Tensor::from_f32(gpu, &[2, 5], &[0.0; 10]).unwrap();
    let e = gemm_input_grad(k, &dy, &w, &dx, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[4, 5]") && e.contains("gemm_input_grad"), "{e}");
    let sq = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
    let w4 = Tensor::weight(gpu, [4, 4], DType::F32, &[0.0; 16]).unwrap();
    let e = gemm_input_grad(k, &sq, &w4, &sq, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("different"), "{e}");
}

/// The GEMM's input gradient through int8 and int4 weights (SPEC §11)
/// against the reference on their values `q · scale`: odd K (a last group
/// shorter than G; an odd K for int4's two values a byte), odd N, M of 1 and
/// of the expert's 26 rows, an all-zero group (scale 0) and each group's
/// extreme (±127, −8/7: quantizing puts one there), accumulating or not;
/// each backend's own version (sg on lavapipe, portable on GL: between them
/// both; gemm_input_grad_matches_reference runs both on lavapipe).
#[test]
fn gemm_input_grad_quantized_matches_reference() {
    use d2vla::kernels::gemm::quant::{quant_weight, QuantRows, Scheme};
    let shapes = [(1, 5, 45), (26, 9, 37), (11, 70, 65)];
    for b in backends() {
        let (name, k, gpu) = (&b.name, &b.kernels, b.gpu());
        for (scheme, group) in [(Scheme::Int8, 16), (Scheme::Int4, 32)] {
            for (i, &(m, n, kk)) in shapes.iter().enumerate() {
                let mut rng = Rng::new(60 + i as u64);
                let mut w = rng.vec(n * kk, 0.5);
                // Row 1's first group is all zero: its scale is 0.
                w[kk..kk + group.min(kk)].iter_mut().for_each(|v| *v = 0.0);
                let q = QuantRows::quantize(&w, n, kk, scheme, group as u32).unwrap();
                let wt = quant_weight(gpu, &q).unwrap();
                let wr = q.dequantize();
                let dy = rng.vec(m * n, 1.0);
                let prior = rng.vec(m * kk, 1.0);
                for accumulate in [false, true] {
                    let dyt = Tensor::from_f32(gpu, &[m, n], &dy).unwrap();
                    let dxt = Tensor::from_f32(gpu, &[m, kk], &prior).unwrap();
                    let d = gemm_input_grad(k, &dyt, &wt, &dxt, accumulate).unwrap();
                    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                    let want =
                        gemm_input_grad_reference(&dy, &wr, m, n, kk, accumulate.then_some(&prior));
                    assert_close(
                        &format!(
                            "{} dX [{m}, {n}]·[{n}, {kk}] {} accumulate {accumulate}",
                            name,
                            wt.dtype()
                        ),
                        &dxt.to_vec(gpu).unwrap(),
                        &want,
                        ATOL,
                        RTOL,
                    );
                }
            }
        }
    }
}

#[test]
fn ada_rms_norm_backward_matches_reference() {
    // (rows, width, rows per condition row, broadcast): a single value, odd
    // widths, 65 rows (past one workgroup), two robots' condition rows.
    let cases = [
        (1, 1, 1, true),
        (3, 7, 3, true),
        (65, 33, 65, true),
        (6, 32, 3, false),
    ];
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, width, per, broadcast)) in cases.iter().enumerate() {
            let mut rng = Rng::new(60 + i as u64);
            let mut x = rng.vec(rows * width, 2.0);
            if rows > 2 {
                x[..width].iter_mut().for_each(|v| *v = 0.0); // r = ε^−½, no NaN
            }
            let dy = rng.vec(rows * width, 1.0);
            let conds = if broadcast { 1 } else { rows / per };
            let m = rng.vec(conds * 3 * width, 0.5);
            let prior = rng.vec(rows * width, 1.0);
            let stride = if broadcast { 0 } else { 3 * width };
            for accumulate in [false, true] {
                let xt = Tensor::from_f32(gpu, &[rows, width], &x).unwrap();
                let dyt = Tensor::from_f32(gpu, &[rows, width], &dy).unwrap();
                let mt = Tensor::from_f32(gpu, &[conds, 3 * width], &m).unwrap();
                let dxt = Tensor::from_f32(gpu, &[rows, width], &prior).unwrap();
                let cond = Condition {
                    m: &mt,
                    offset: 0,
                    row_stride: stride,
                    rows_per_cond: per,
                };
                let d = ada_rms_norm_backward(k, &xt, &dyt, cond, 1e-6, &dxt, accumulate).unwrap();
                run(gpu, &[&d]).unwrap();
                let want = ada_rms_norm_backward_reference(
                    &x,
                    &dy,
                    &m,
                    0,
                    stride,
                    per,
                    width,
                    1e-6,
                    accumulate.then_some(&prior),
                );
                // The zero row's gradient is r·g with r = 1000: scale the tolerance.
                assert_close(
                    &format!(
                        "{} adaRMS backward [{rows}, {width}] accumulate {accumulate}",
                        b.name
                    ),
                    &dxt.to_vec(gpu).unwrap(),
                    &want,
                    ATOL * 1e3,
                    RTOL,
                );
            }
        }
        let x = Tensor::from_f32(gpu, &[2, 4], &[1.0; 8]).unwrap();
        let m = Tensor::from_f32(gpu, &[1, 4], &[0.0; 4]).unwrap();
        let dx = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
        let e = ada_rms_norm_backward(k, &x, &x, Condition::rows(&m, 2), 1e-6, &x, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("other than"), "{e}");
        let short = Condition {
            m: &m,
            offset: 1,
            row_stride: 0,
            rows_per_cond: 2,
        };
        let e = ada_rms_norm_backward(k, &x, &x, short, 1e-6, &dx, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("condition of 4 values"), "{e}");
    }
}

#[test]
fn geglu_and_gate_backward_match_reference() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(rows, f)) in [(1, 1), (3, 5), (11, 70)].iter().enumerate() {
            let mut rng = Rng::new(80 + i as u64);
            // Pre-activations up to ±12: gelu's tanh saturates, no overflow.
            let pre = rng.vec(rows * 2 * f, 4.0);
            let mut pre = pre;
            pre[0] = 12.0;
            let da = rng.vec(rows * f, 1.0);
            let pt = Tensor::from_f32(gpu, &[rows, 2 * f], &pre).unwrap();
            let dat = Tensor::from_f32(gpu, &[rows, f], &da).unwrap();
            let out = Tensor::zeros(gpu, &[rows, 2 * f], DType::F32).unwrap();
            run(gpu, &[&ew::geglu_backward(k, &pt, &dat, &out).unwrap()]).unwrap();
            assert_close(
                &format!("{} geglu backward [{rows}, {f}]", b.name),
                &out.to_vec(gpu).unwrap(),
                &ew::geglu_backward_reference(&pre, &da),
                ATOL,
                RTOL,
            );

            // The gate: the third of a [conds, 3W] modulation, per 2 rows.
            let w = 2 * f + 1;
            let dh = rng.vec(rows * w, 1.0);
            let conds = rows.div_ceil(2);
            let m = rng.vec(conds * 3 * w, 1.0);
            let dht = Tensor::from_f32(gpu, &[rows, w], &dh).unwrap();
            let mt = Tensor::from_f32(gpu, &[conds, 3 * w], &m).unwrap();
            let df = Tensor::zeros(gpu, &[rows, w], DType::F32).unwrap();
            run(
                gpu,
                &[&ew::gate_rows(k, &dht, &mt, 2 * w, 3 * w, 2, &df).unwrap()],
            )
            .unwrap();
            assert_close(
                &format!("{} gate rows [{rows}, {w}]", b.name),
                &df.to_vec(gpu).unwrap(),
                &ew::gate_rows_reference(&dh, &m, 2 * w, 3 * w, 2, w),
                0.0,
                1e-7,
            );
        }
        let a = Tensor::from_f32(gpu, &[2, 4], &[0.0; 8]).unwrap();
        let da = Tensor::from_f32(gpu, &[2, 3], &[0.0; 6]).unwrap();
        let e = ew::geglu_backward(k, &a, &da, &a).unwrap_err().to_string();
        assert!(e.contains("[R, 2F]"), "{e}");
        let m = Tensor::from_f32(gpu, &[1, 8], &[0.0; 8]).unwrap();
        let e = ew::gate_rows(k, &a, &m, 6, 0, 1, &a)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot give a gate"), "{e}");
    }
}

mod attention_backward {
    use super::*;
    use d2vla::kernels::attention::backward::{
        attention_backward_reference, attention_backward_with, AttentionGrads, DqVersion,
    };
    use d2vla::kernels::attention::{self, AttentionArgs, RefInputs, RingLayout};

    const THETA: f64 = 10000.0;

    /// A view over two ring blocks with holes, own tokens (one invalid in
    /// the prefill-like case), GQA.
    struct Scene {
        nh: usize,
        nkv: usize,
        dh: usize,
        positions: usize,
        ring_k: Vec<f32>,
        ring_v: Vec<f32>,
        q: Vec<f32>,
        own_k: Vec<f32>,
        own_v: Vec<f32>,
        own_valid: Vec<bool>,
        view: Vec<(usize, usize)>,
        state_first: bool,
        dout: Vec<f32>,
    }

    fn scene(seed: u64, nh: usize, nkv: usize, dh: usize, nq: usize, state_first: bool) -> Scene {
        scene_view(seed, (nh, nkv, dh, nq, state_first), false)
    }

    /// A scene whose view is `long`: 68 entries with holes over two blocks
    /// of 40 (with the own tokens, more than a tile of 64 keys).
    fn scene_view(
        seed: u64,
        (nh, nkv, dh, nq, state_first): (usize, usize, usize, usize, bool),
        long: bool,
    ) -> Scene {
        let mut rng = Rng::new(seed);
        let (slots, positions) = (2, if long { 40 } else { 7 });
        let ring = slots * positions * nkv * dh;
        let view = match long {
            false => [(0, 1), (0, 2), (0, 5), (1, 0), (1, 3), (1, 6)].to_vec(),
            true => (0..slots)
                .flat_map(|s| (0..positions).filter(|t| t % 7 != 3).map(move |t| (s, t)))
                .collect(),
        };
        let mut own_valid = vec![true; nq];
        if !state_first && nq > 2 {
            own_valid[1] = false;
        }
        Scene {
            nh,
            nkv,
            dh,
            positions,
            ring_k: rng.vec(ring, 1.0),
            ring_v: rng.vec(ring, 1.0),
            q: rng.vec(nq * nh * dh, 1.0),
            own_k: rng.vec(nq * nkv * dh, 1.0),
            own_v: rng.vec(nq * nkv * dh, 1.0),
            own_valid,
            view,
            state_first,
            dout: rng.vec(nq * nh * dh, 1.0),
        }
    }

    impl Scene {
        fn inputs(&self) -> RefInputs<'_> {
            RefInputs {
                q: &self.q,
                ring_k: &self.ring_k,
                ring_v: &self.ring_v,
                positions: self.positions,
                own_k: &self.own_k,
                own_v: &self.own_v,
                own_valid: &self.own_valid,
                view: &self.view,
                heads: self.nh,
                kv_heads: self.nkv,
                head_dim: self.dh,
                theta: THETA,
                state_first: self.state_first,
                only_queries: None,
            }
        }

        /// The backward on the GPU from the reference forward's out and lse:
        /// (dQ, dK, dV).
        fn gpu(&self, k: &d2vla::kernels::Kernels) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
            self.gpu_with(k, DqVersion::choose(k.gpu(), self.dh))
                .unwrap()
        }

        /// [`Scene::gpu`] with dQ by `version`.
        fn gpu_with(
            &self,
            k: &d2vla::kernels::Kernels,
            version: DqVersion,
        ) -> d2vla::kernels::error::Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
            let gpu = k.gpu();
            let nq = self.own_valid.len();
            let (nh, nkv, dh) = (self.nh, self.nkv, self.dh);
            let ring: Vec<f32> = self.ring_k.iter().chain(&self.ring_v).copied().collect();
            let own: Vec<f32> = self.own_k.iter().chain(&self.own_v).copied().collect();
            let ring_t = Tensor::from_f32(gpu, &[ring.len()], &ring).unwrap();
            let own_t = Tensor::from_f32(gpu, &[own.len()], &own).unwrap();
            let q_t = Tensor::from_f32(gpu, &[nq, nh, dh], &self.q).unwrap();
            let cap = self.view.len() + 2;
            let mut pairs: Vec<u32> = self
                .view
                .iter()
                .flat_map(|&(s, t)| [s as u32, t as u32])
                .collect();
            pairs.resize(2 * cap, 0);
            let view_t = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
            let len_t = Tensor::from_u32(gpu, &[1], &[self.view.len() as u32]).unwrap();
            let ranks = attention::own_ranks(&self.own_valid);
            let rank_t = Tensor::from_u32(gpu, &[nq], &ranks).unwrap();
            let rows = cap + nq;
            let rope = attention::rope_table(THETA, dh, rows);
            let rope_t = Tensor::from_f32(gpu, &[rows, dh], &rope).unwrap();
            // The forward's out and lse from the reference (its GPU versions
            // are attention.rs's to check): no forward pipeline per head dim.
            let fwd = attention::reference(&self.inputs());
            let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let out_t = Tensor::from_f32(gpu, &[nq, nh, dh], &f32s(&fwd.out)).unwrap();
            let lse_t = Tensor::from_f32(gpu, &[nq, nh], &f32s(&fwd.lse)).unwrap();
            let args = AttentionArgs {
                q: &q_t,
                ring: &ring_t,
                ring_layout: RingLayout {
                    slots: 2,
                    positions: self.positions,
                    k_offset: 0,
                    v_offset: self.ring_k.len(),
                },
                own: &own_t,
                own_k_offset: 0.into(),
                own_v_offset: self.own_k.len().into(),
                view: &view_t,
                view_len: &len_t,
                view_capacity: cap,
                own_rank: &rank_t,
                rope: &rope_t,
                heads: nh,
                kv_heads: nkv,
                head_dim: dh,
                state_first: self.state_first,
                out: &out_t,
                lse: &lse_t,
                scores: None,
            };
            let dout_t = Tensor::from_f32(gpu, &[nq, nh, dh], &self.dout).unwrap();
            let dq_t = Tensor::from_f32(gpu, &[nq, nh, dh], &vec![f32::NAN; nq * nh * dh]).unwrap();
            let nan = vec![f32::NAN; nq * nkv * dh];
            let dk_t = Tensor::from_f32(gpu, &[nq, nkv, dh], &nan).unwrap();
            let dv_t = Tensor::from_f32(gpu, &[nq, nkv, dh], &nan).unwrap();
            let grads = AttentionGrads {
                dout: &dout_t,
                dq: &dq_t,
                dk: &dk_t,
                dv: &dv_t,
            };
            let d = attention_backward_with(k, &args, &grads, version)?;
            run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
            Ok((
                dq_t.to_vec(gpu).unwrap(),
                dk_t.to_vec(gpu).unwrap(),
                dv_t.to_vec(gpu).unwrap(),
            ))
        }
    }

    /// The reference against central differences of the forward reference
    /// (f64 sums of f32 inputs perturbed by ±1e-2: O(1e-4) relative error).
    #[test]
    fn attention_backward_reference_matches_differences() {
        let s = scene(90, 4, 2, 8, 4, true);
        let (dq, dk, dv) = attention_backward_reference(&s.inputs(), &s.dout);
        let f = |s: &Scene| -> f64 {
            let out = attention::reference(&s.inputs()).out;
            out.iter().zip(&s.dout).map(|(a, &b)| a * b as f64).sum()
        };
        let eps = 1e-2f32;
        for (which, grad) in [(0, &dq), (1, &dk), (2, &dv)] {
            for i in [0, 5, grad.len() - 1] {
                let bump = |d: f32| {
                    let mut t = Scene {
                        ..scene(90, 4, 2, 8, 4, true)
                    };
                    let v = match which {
                        0 => &mut t.q,
                        1 => &mut t.own_k,
                        _ => &mut t.own_v,
                    };
                    v[i] += d;
                    f(&t)
                };
                let numeric = (bump(eps) - bump(-eps)) / (2.0 * eps as f64);
                let err = (numeric - grad[i]).abs();
                assert!(
                    err <= 2e-3 * numeric.abs().max(1.0),
                    "{which} [{i}]: {numeric} vs {}",
                    grad[i]
                );
            }
        }
    }

    #[test]
    fn attention_backward_matches_reference() {
        // (nh, nkv, dh, nq, state_first), one head dim (one forward
        // pipeline), 16: two vec4 chunks a half head, so a mixed-up chunk
        // index shows. The expert in D²-VLA mode (GQA), π0.5 mode (MQA),
        // one query past a workgroup of 64 rows (nq·nh = 68); then a view
        // of 68 keys (two key tiles) at both, rows past a tile of 8.
        let cases = [
            (4, 2, 16, 5, true, false),
            (2, 1, 16, 11, false, false),
            (4, 1, 16, 17, false, false),
            (4, 2, 16, 9, true, true),
            (8, 1, 16, 7, false, true),
        ];
        for b in backends() {
            for (i, &(nh, nkv, dh, nq, sf, long)) in cases.iter().enumerate() {
                let s = scene_view(100 + i as u64, (nh, nkv, dh, nq, sf), long);
                let (dq, dk, dv) = s.gpu(&b.kernels);
                let (rq, rk, rv) = attention_backward_reference(&s.inputs(), &s.dout);
                let what = format!(
                    "{} attention backward nh {nh} nkv {nkv} dh {dh} nq {nq} long {long}",
                    b.name
                );
                assert_close(&format!("{what} dQ"), &dq, &rq, 1e-4, 1e-4);
                assert_close(&format!("{what} dK"), &dk, &rk, 1e-4, 1e-4);
                assert_close(&format!("{what} dV"), &dv, &rv, 1e-4, 1e-4);
            }
        }
    }

    /// One dQ version at head dims `dims`, with a long view, GQA and an
    /// invalid query (the subgroup version on the backends that have 8-lane
    /// subgroups, at least one).
    fn version_at(version: DqVersion, dims: &[usize]) {
        let mut ran = 0;
        for b in backends() {
            if version == DqVersion::SgLane && b.gpu().subgroup_size() != Some(8) {
                eprintln!("{}: no 8-lane subgroups, no {version:?}", b.name);
                continue;
            }
            ran += 1;
            for (i, &dh) in dims.iter().enumerate() {
                let s = scene_view(120 + i as u64, (4, 2, dh, 9, false), true);
                let (dq, dk, dv) = s.gpu_with(&b.kernels, version).unwrap();
                let (rq, rk, rv) = attention_backward_reference(&s.inputs(), &s.dout);
                let what = format!("{} attention backward {version:?} dh {dh}", b.name);
                assert_close(&format!("{what} dQ"), &dq, &rq, 1e-4, 1e-4);
                assert_close(&format!("{what} dK"), &dk, &rk, 1e-4, 1e-4);
                assert_close(&format!("{what} dV"), &dv, &rv, 1e-4, 1e-4);
            }
        }
        assert!(ran > 0, "{version:?} ran on no backend");
    }

    /// The lane version (the default without 8-lane subgroups) at 1 and 4
    /// vec4s a half head (2, dh 16: attention_backward_matches_reference,
    /// where it is the default).
    #[test]
    fn attention_backward_lane_head_dims() {
        version_at(DqVersion::Lane, &[8, 32]);
    }

    /// The subgroup lane version at 1 vec4 a half head (2, dh 16:
    /// attention_backward_matches_reference on lavapipe; it folds each key
    /// as the lane version does, whose dh 32 is above).
    #[test]
    fn attention_backward_sg_lane_head_dims() {
        version_at(DqVersion::SgLane, &[8]);
    }

    /// The row version at a narrow head and at pi05's 256.
    #[test]
    fn attention_backward_row_head_dims() {
        version_at(DqVersion::Row, &[16, 256]);
    }

    /// The lane version refuses a head dim it does not take.
    #[test]
    fn attention_backward_lane_refuses_wide_heads() {
        let b = common::first_backend();
        let s = scene(130, 2, 1, 64, 3, false);
        let err = s
            .gpu_with(&b.kernels, DqVersion::Lane)
            .unwrap_err()
            .to_string();
        assert!(err.contains("head dims up to 32, got 64"), "{err}");
        let err = s
            .gpu_with(&b.kernels, DqVersion::SgLane)
            .unwrap_err()
            .to_string();
        assert!(err.contains("head dims up to 32, got 64"), "{err}");
    }
}
