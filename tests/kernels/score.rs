//! Score updates on every backend: the EMA against its f64 reference over
//! views the select kernel built and over hand-written views, with entries
//! outside the view bit-for-bit unchanged, repeated calls, the scale read
//! from a buffer, count 0; the own-block update (valid positions of one
//! slot, a_sum at an offset); zeroing one block (slot read from a buffer);
//! clearing; and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::score::{
    clear, ema, ema_block, ema_block_reference, ema_reference, mean_scale, zero_block, Scale,
    DEFAULT_RHO,
};
use d2vla::kernels::select::{select, select_reference, BlockShape, Budget, ViewBuffers, ViewSpec};
use d2vla::kernels::{run, DType, Error, Kernels, Tensor};

const TINY: BlockShape = BlockShape {
    cameras: 3,
    tokens: 16,
    instruction_slots: 8,
};
const PI05: BlockShape = BlockShape {
    cameras: 3,
    tokens: 256,
    instruction_slots: 200,
};

// The GPU computes ρ·h + (1−ρ)·(a·scale) in f32: three roundings and an
// add, a few ulp of values ≤ ~1.
const ATOL: f64 = 1e-7;
const RTOL: f64 = 1e-6;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Asserts the GPU scores match the reference, and that every score the
/// view does not name is bit-for-bit its old value.
fn check_scores(what: &str, got: &[f32], want: &[f32], old: &[f32], touched: &[bool]) {
    assert_close(what, got, &f64s(want), ATOL, RTOL);
    for (i, t) in touched.iter().enumerate() {
        if !t {
            assert_eq!(
                got[i].to_bits(),
                old[i].to_bits(),
                "{what}: score {i} outside the view changed"
            );
        }
    }
}

/// Which flat scores `[R, L, P]` a view touches.
fn touched(view: &[(u32, u32)], r: usize, l: usize, p: usize) -> Vec<bool> {
    let mut t = vec![false; r * l * p];
    for &(s, pos) in view {
        for li in 0..l {
            t[(s as usize * l + li) * p + pos as usize] = true;
        }
    }
    t
}

/// Select builds the view on the GPU, then the EMA runs `calls` times with
/// fresh a_sum each time (scores changing between calls, as in an episode);
/// the view is rebuilt from the updated scores before each call.
fn ema_over_selected_views(
    k: &Kernels,
    backend: &str,
    shape: BlockShape,
    layers: usize,
    budget: Budget,
    calls: usize,
) {
    let gpu = k.gpu();
    let (r, l, p) = (4, layers, shape.positions());
    let spec = ViewSpec::new(shape, l, r, 3, true, budget).unwrap();
    let mut rng = Rng::new(p as u64 + calls as u64);
    let mut want: Vec<f32> = rng.vec(r * l * p, 1.0).iter().map(|v| v.abs()).collect();
    let mut validity = vec![1u32; r * p];
    for v in validity
        .iter_mut()
        .skip(shape.visual() + 3)
        .take(shape.instruction_slots - 3)
    {
        *v = 0; // slot 0's instruction padding
    }
    validity[p + 5] = 0;
    let scores = Tensor::from_f32(gpu, &[r, l, p], &want).unwrap();
    let vt = Tensor::from_u32(gpu, &[r, p], &validity).unwrap();
    let bufs = ViewBuffers::new(gpu, &spec).unwrap();
    let cap = spec.max_len();
    let a_sum = Tensor::zeros(gpu, &[l, cap + 3], DType::F32).unwrap(); // rows wider than the view
    let scale = mean_scale(8, 26, 10).unwrap();
    let history: [&[usize]; 3] = [&[1, 2, 3], &[2, 3], &[3]];
    let sel = select(
        k,
        &spec,
        &scores,
        &vt,
        &bufs.blocks,
        &bufs.entries,
        &bufs.count,
    )
    .unwrap();
    let upd = ema(
        k,
        &scores,
        &a_sum,
        &bufs.entries,
        &bufs.count,
        DEFAULT_RHO,
        Scale::Fixed(scale),
    )
    .unwrap();
    for call in 0..calls {
        let hist = history[call % 3];
        bufs.set_blocks(gpu, &spec, hist, Some(0)).unwrap();
        let sums: Vec<f32> = rng
            .vec(l * (cap + 3), 1.0)
            .iter()
            .map(|v| v.abs() * 100.0)
            .collect();
        a_sum.write_f32(gpu, &sums).unwrap();
        let old = scores.to_vec(gpu).unwrap();
        run(gpu, &[&sel, &upd]).unwrap();
        let view: Vec<(u32, u32)> = select_reference(&spec, &want, &validity, hist, Some(0))
            .unwrap()
            .iter()
            .map(|e| (e.slot, e.position))
            .collect();
        let gpu_view: Vec<(u32, u32)> = bufs
            .read(gpu)
            .unwrap()
            .iter()
            .map(|e| (e.slot, e.position))
            .collect();
        assert_eq!(gpu_view, view, "{backend}: call {call}: views differ");
        assert!(!view.is_empty());
        ema_reference(&mut want, l, p, &sums, cap + 3, &view, DEFAULT_RHO, scale);
        let got = scores.to_vec(gpu).unwrap();
        let what = format!("{backend} {shape:?} call {call}");
        check_scores(&what, &got, &want, &old, &touched(&view, r, l, p));
        want = got; // the next call starts from what the GPU holds
    }
}

#[test]
fn ema_updates_the_view_and_nothing_else() {
    for b in backends() {
        ema_over_selected_views(&b.kernels, &b.name, TINY, 2, Budget::ratio(0.5), 4);
        ema_over_selected_views(&b.kernels, &b.name, PI05, 18, Budget::ratio(0.7), 3);
    }
}

/// A hand-written view: values checked against arithmetic done here, the
/// scale read from a buffer, repeated calls converging to ā.
#[test]
fn ema_on_a_hand_written_view() {
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let (r, l, p) = (2, 3, 5);
        let old: Vec<f32> = (0..r * l * p).map(|i| i as f32).collect();
        let scores = Tensor::from_f32(gpu, &[r, l, p], &old).unwrap();
        // View: (1, 4), (0, 0); capacity 3 with a garbage third entry past the count.
        let entries = Tensor::from_u32(gpu, &[3, 2], &[1, 4, 0, 0, 0, 1]).unwrap();
        let count = Tensor::from_u32(gpu, &[1], &[2]).unwrap();
        // a_sum[l][i]: entry 0 gets 10·(l+1), entry 1 gets 20·(l+1).
        let sums: Vec<f32> = (0..l)
            .flat_map(|li| [10.0 * (li + 1) as f32, 20.0 * (li + 1) as f32, 999.0])
            .collect();
        let a_sum = Tensor::from_f32(gpu, &[l, 3], &sums).unwrap();
        let scale_t = Tensor::from_f32(gpu, &[2], &[7.0, 0.5]).unwrap();
        let d = ema(
            k,
            &scores,
            &a_sum,
            &entries,
            &count,
            0.25,
            Scale::Tensor {
                values: &scale_t,
                index: 1,
            },
        )
        .unwrap();
        run(gpu, &[&d]).unwrap();
        let got = scores.to_vec(gpu).unwrap();
        let mut want = old.clone();
        for li in 0..l {
            let at = |s: usize, pos: usize| (s * l + li) * p + pos;
            want[at(1, 4)] = 0.25 * old[at(1, 4)] + 0.75 * 0.5 * 10.0 * (li + 1) as f32;
            want[at(0, 0)] = 0.25 * old[at(0, 0)] + 0.75 * 0.5 * 20.0 * (li + 1) as f32;
        }
        let t = touched(&[(1, 4), (0, 0)], r, l, p);
        check_scores(&format!("{} hand view", b.name), &got, &want, &old, &t);
        // Many calls with the same ā: h → ā.
        for _ in 0..40 {
            run(gpu, &[&d]).unwrap();
        }
        let got = scores.to_vec(gpu).unwrap();
        for li in 0..l {
            let a = 0.5 * 10.0 * (li + 1) as f64;
            assert!(
                (got[(l + li) * p + 4] as f64 - a).abs() < 1e-4,
                "{}: no convergence to ā",
                b.name
            );
        }
        // Count 0: nothing changes.
        count.write_u32(gpu, &[0]).unwrap();
        run(gpu, &[&d]).unwrap();
        assert_eq!(
            scores.to_vec(gpu).unwrap(),
            got,
            "{}: count 0 changed scores",
            b.name
        );
        // An empty view capacity builds and does nothing.
        let none = Tensor::zeros(gpu, &[0, 2], DType::U32).unwrap();
        let d = ema(k, &scores, &a_sum, &none, &count, 0.25, Scale::Fixed(1.0)).unwrap();
        run(gpu, &[&d]).unwrap();
        assert_eq!(
            scores.to_vec(gpu).unwrap(),
            got,
            "{}: empty view changed scores",
            b.name
        );
    }
}

/// The prefill's own block: slot from the `blocks` buffer's current word,
/// a_sum after the view's capacity, valid positions only; then twice more
/// with the scale read from a buffer.
#[test]
fn ema_block_updates_valid_positions_of_one_slot() {
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let (r, l, p) = (4, 18, PI05.positions());
        let mut rng = Rng::new(55);
        let mut want: Vec<f32> = rng.vec(r * l * p, 1.0);
        let mut validity = vec![1u32; r * p];
        for (j, v) in validity[2 * p..3 * p].iter_mut().enumerate() {
            *v = (j % 7 != 3 && !(768 + 30..968).contains(&j)) as u32; // holes and instruction padding
        }
        let scores = Tensor::from_f32(gpu, &[r, l, p], &want).unwrap();
        let vt = Tensor::from_u32(gpu, &[r, p], &validity).unwrap();
        let spec = ViewSpec::new(PI05, l, r, 3, true, Budget::ratio(0.7)).unwrap();
        let bufs = ViewBuffers::new(gpu, &spec).unwrap();
        bufs.set_blocks(gpu, &spec, &[0, 1], Some(2)).unwrap();
        let cap = spec.max_len();
        let stride = cap + p;
        let sums: Vec<f32> = rng.vec(l * stride, 50.0).iter().map(|v| v.abs()).collect();
        let a_sum = Tensor::from_f32(gpu, &[l, stride], &sums).unwrap();
        let scale_t = Tensor::from_f32(gpu, &[1], &[1.0 / 7744.0]).unwrap();
        let fixed = ema_block(
            k,
            &scores,
            &a_sum,
            cap,
            &vt,
            &bufs.blocks,
            1,
            DEFAULT_RHO,
            Scale::Fixed(0.01),
        )
        .unwrap();
        let from_buf = Scale::Tensor {
            values: &scale_t,
            index: 0,
        };
        let buffered = ema_block(
            k,
            &scores,
            &a_sum,
            cap,
            &vt,
            &bufs.blocks,
            1,
            DEFAULT_RHO,
            from_buf,
        )
        .unwrap();
        let mut touched = vec![false; r * l * p];
        for j in (0..p).filter(|&j| validity[2 * p + j] != 0) {
            for li in 0..l {
                touched[(2 * l + li) * p + j] = true;
            }
        }
        for (call, (d, scale)) in [
            (&fixed, 0.01),
            (&buffered, 1.0 / 7744.0),
            (&buffered, 1.0 / 7744.0),
        ]
        .into_iter()
        .enumerate()
        {
            let old = scores.to_vec(gpu).unwrap();
            run(gpu, &[d]).unwrap();
            ema_block_reference(
                &mut want,
                l,
                p,
                &sums,
                stride,
                cap,
                &validity,
                2,
                DEFAULT_RHO,
                scale,
            );
            let got = scores.to_vec(gpu).unwrap();
            check_scores(
                &format!("{} ema_block call {call}", b.name),
                &got,
                &want,
                &old,
                &touched,
            );
            want = got;
        }
        // No current block: nothing changes.
        bufs.set_blocks(gpu, &spec, &[0, 1], None).unwrap();
        let before = scores.to_vec(gpu).unwrap();
        run(gpu, &[&fixed]).unwrap();
        assert_eq!(
            scores.to_vec(gpu).unwrap(),
            before,
            "{}: ema_block with no slot",
            b.name
        );
        // a_sum rows too short for the offset.
        let short = ema_block(
            k,
            &scores,
            &a_sum,
            cap + 1,
            &vt,
            &bufs.blocks,
            1,
            DEFAULT_RHO,
            Scale::Fixed(0.1),
        );
        assert!(matches!(short, Err(Error::Shape { .. })), "{}", b.name);
    }
}

#[test]
fn zero_block_and_clear() {
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let (r, l, p) = (4, 18, PI05.positions());
        let mut rng = Rng::new(77);
        let old: Vec<f32> = rng.vec(r * l * p, 1.0).iter().map(|v| v + 2.0).collect();
        let scores = Tensor::from_f32(gpu, &[r, l, p], &old).unwrap();
        // The slot comes from word 1 of a select `blocks` buffer (the current block).
        let spec = ViewSpec::new(PI05, l, r, 3, true, Budget::ratio(0.7)).unwrap();
        let bufs = ViewBuffers::new(gpu, &spec).unwrap();
        let d = zero_block(k, &scores, &bufs.blocks, 1).unwrap();
        for slot in [2usize, 0] {
            bufs.set_blocks(gpu, &spec, &[1], Some(slot)).unwrap();
            run(gpu, &[&d]).unwrap();
        }
        let got = scores.to_vec(gpu).unwrap();
        for (i, (&g, &o)) in got.iter().zip(&old).enumerate() {
            let slot = i / (l * p);
            let want = if slot == 2 || slot == 0 { 0.0 } else { o };
            assert_eq!(g, want, "{}: zero_block, score {i} (slot {slot})", b.name);
        }
        // No current block (NONE): nothing is zeroed.
        bufs.set_blocks(gpu, &spec, &[1], None).unwrap();
        run(gpu, &[&d]).unwrap();
        assert_eq!(
            scores.to_vec(gpu).unwrap(),
            got,
            "{}: zero_block with no slot",
            b.name
        );
        let d = clear(k, &scores).unwrap();
        run(gpu, &[&d]).unwrap();
        assert!(
            scores.to_vec(gpu).unwrap().iter().all(|&v| v == 0.0),
            "{}: clear left scores",
            b.name
        );
    }
}

#[test]
fn score_kernels_reject_bad_arguments() {
    assert!(mean_scale(8, 0, 10).is_err());
    assert!((mean_scale(8, 26, 10).unwrap() as f64 - 1.0 / 2080.0).abs() < 1e-12);
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let scores = Tensor::zeros(gpu, &[2, 3, 5], DType::F32).unwrap();
        let entries = Tensor::zeros(gpu, &[4, 2], DType::U32).unwrap();
        let count = Tensor::zeros(gpu, &[1], DType::U32).unwrap();
        let a_sum = Tensor::zeros(gpu, &[3, 4], DType::F32).unwrap();
        let short = Tensor::zeros(gpu, &[3, 3], DType::F32).unwrap();
        let flat = Tensor::zeros(gpu, &[30], DType::F32).unwrap();
        let fixed = Scale::Fixed(0.1);
        assert!(ema(k, &scores, &a_sum, &entries, &count, 0.2, fixed).is_ok());
        assert!(matches!(
            ema(k, &scores, &short, &entries, &count, 0.2, fixed),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            ema(k, &flat, &a_sum, &entries, &count, 0.2, fixed),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            ema(k, &scores, &a_sum, &a_sum, &count, 0.2, fixed),
            Err(Error::DType { .. })
        ));
        assert!(matches!(
            ema(k, &scores, &a_sum, &entries, &count, 1.5, fixed),
            Err(Error::Invalid { .. })
        ));
        assert!(matches!(
            ema(
                k,
                &scores,
                &a_sum,
                &entries,
                &count,
                0.2,
                Scale::Fixed(f32::NAN)
            ),
            Err(Error::Invalid { .. })
        ));
        let bad = Scale::Tensor {
            values: &a_sum,
            index: 12,
        };
        assert!(matches!(
            ema(k, &scores, &a_sum, &entries, &count, 0.2, bad),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            zero_block(k, &scores, &count, 1),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            zero_block(k, &scores, &a_sum, 0),
            Err(Error::DType { .. })
        ));
        assert!(matches!(clear(k, &entries), Err(Error::Shape { .. })));
    }
}
