//! Per-camera top-k read views: the host quota function on hand-computed
//! cases, and the GPU view builder on every backend against two
//! independent checks — the sorting reference (`select_reference`) and a
//! pairwise check of SPEC §4's conditions (counts, dominance, order) — over
//! ties, equal and NaN scores, budgets 0, 1, below 4C, 4C and full, ratio
//! 1.0 against the plain uncompressed read, masked and partly valid cameras,
//! instruction padding, 0 to N−1 historical blocks with and without a
//! current block, tiny sizes and the `pi05` size.

use crate::common;

use common::{backends, Rng};
use d2vla::kernels::select::{
    block_budget, camera_quotas, full_view_reference, read_view, select, select_reference,
    BlockShape, Budget, ViewBuffers, ViewEntry, ViewSpec, NONE,
};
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

fn quotas(shape: BlockShape, budget: Budget) -> Vec<usize> {
    camera_quotas(&shape, budget).unwrap()
}

// ------------------------------------------------------------- host quotas

#[test]
fn quotas_match_hand_computed_cases() {
    let s = |c, t| BlockShape {
        cameras: c,
        tokens: t,
        instruction_slots: 0,
    };
    // SPEC's example: 0.2 × 75 = 15 (not 16): 4 each, R = 3 split 1/1/1.
    assert_eq!(block_budget(&s(3, 25), Budget::ratio(0.2)).unwrap(), 15);
    assert_eq!(quotas(s(3, 25), Budget::ratio(0.2)), [5, 5, 5]);
    // 0.1 × 30 is 3.0000000000000004 in f64: still 3.
    assert_eq!(block_budget(&s(3, 10), Budget::ratio(0.1)).unwrap(), 3);
    assert_eq!(quotas(s(3, 10), Budget::ratio(0.1)), [1, 1, 1]);
    // pi05 at 0.7: κ = ceil(537.6) = 538; 4 + floor(526·256/768) = 179 each, leftover 1 to camera 0.
    assert_eq!(block_budget(&PI05, Budget::ratio(0.7)).unwrap(), 538);
    assert_eq!(quotas(PI05, Budget::ratio(0.7)), [180, 179, 179]);
    assert_eq!(quotas(PI05, Budget::full()), [256, 256, 256]);
    assert_eq!(quotas(PI05, Budget::ratio(0.0)), [0, 0, 0]);
    // Explicit budgets override the ratio.
    assert_eq!(
        quotas(
            PI05,
            Budget {
                ratio: 0.7,
                tokens: Some(0)
            }
        ),
        [0, 0, 0]
    );
    assert_eq!(quotas(PI05, Budget::tokens(1)), [1, 0, 0]);
    assert_eq!(quotas(PI05, Budget::tokens(2)), [1, 1, 0]);
    assert_eq!(quotas(PI05, Budget::tokens(11)), [4, 4, 3]); // below 4C: round-robin
    assert_eq!(quotas(PI05, Budget::tokens(12)), [4, 4, 4]); // exactly 4C
    assert_eq!(quotas(PI05, Budget::tokens(13)), [5, 4, 4]); // R = 1: floor(1/3) = 0, leftover to camera 0
    assert_eq!(quotas(PI05, Budget::tokens(14)), [5, 5, 4]);
    assert_eq!(quotas(PI05, Budget::tokens(768)), [256, 256, 256]);
    assert_eq!(quotas(PI05, Budget::tokens(10_000)), [256, 256, 256]); // capped
                                                                       // R = 5 over 3 cameras: 1 each, leftover 2 to cameras 0 and 1.
    assert_eq!(quotas(s(3, 10), Budget::tokens(17)), [6, 6, 5]);
    // The leftover is handed out before the cap; the cap drops what it removes.
    assert_eq!(quotas(s(2, 3), Budget::tokens(9)), [3, 3]); // 5, 4 → capped 3, 3
    assert_eq!(quotas(s(3, 2), Budget::tokens(5)), [2, 2, 1]); // round-robin 2, 2, 1
    assert_eq!(quotas(s(3, 2), Budget::tokens(11)), [2, 2, 2]); // 4, 4, 3 → capped
    assert_eq!(quotas(s(3, 2), Budget::full()), [2, 2, 2]); // κ = 6 < 4C: round-robin
    assert_eq!(quotas(s(1, 7), Budget::ratio(0.5)), [4]); // κ = 4 = 4C
    assert_eq!(quotas(s(4, 16), Budget::ratio(0.25)), [4, 4, 4, 4]);
    // Ratio 1.0 always gives every camera all its slots.
    for c in 1..=5 {
        for t in 1..=20 {
            assert_eq!(quotas(s(c, t), Budget::full()), vec![t; c], "C={c} T={t}");
        }
    }
}

#[test]
fn quotas_reject_bad_settings() {
    for r in [1.5, -0.1, f64::NAN, f64::INFINITY] {
        assert!(
            matches!(
                camera_quotas(&TINY, Budget::ratio(r)),
                Err(Error::Invalid { .. })
            ),
            "ratio {r}"
        );
    }
    for (c, t) in [(0, 16), (3, 0), (3, 1025), (17, 4)] {
        let shape = BlockShape {
            cameras: c,
            tokens: t,
            instruction_slots: 8,
        };
        assert!(
            matches!(
                camera_quotas(&shape, Budget::full()),
                Err(Error::Shape { .. })
            ),
            "C={c} T={t}"
        );
    }
    assert!(
        ViewSpec::new(TINY, 2, 4, 5, true, Budget::full()).is_err(),
        "history beyond the ring"
    );
    assert!(
        ViewSpec::new(TINY, 0, 4, 3, true, Budget::full()).is_err(),
        "no layers"
    );
    let spec = ViewSpec::new(TINY, 2, 4, 3, false, Budget::full()).unwrap();
    assert!(
        spec.blocks_words(&[0, 1, 2, 3], None).is_err(),
        "too many blocks"
    );
    assert!(
        spec.blocks_words(&[0, 4], None).is_err(),
        "slot out of range"
    );
    assert!(spec.blocks_words(&[1, 1], None).is_err(), "slot twice");
    // A consumer that does not view its current block still records it (word 1).
    assert_eq!(
        spec.blocks_words(&[0], Some(1)).unwrap(),
        [1, 1, 0, NONE, NONE]
    );
    let spec = ViewSpec::new(TINY, 2, 4, 3, true, Budget::full()).unwrap();
    assert!(
        spec.blocks_words(&[0, 1], Some(1)).is_err(),
        "current among the history"
    );
    assert_eq!(
        spec.blocks_words(&[2, 0], Some(3)).unwrap(),
        [2, 3, 2, 0, NONE]
    );
    assert_eq!(
        spec.blocks_words(&[], None).unwrap(),
        [0, NONE, NONE, NONE, NONE]
    );
}

#[test]
fn max_len_counts_quotas_instructions_and_current_block() {
    let spec = ViewSpec::new(PI05, 18, 4, 3, true, Budget::ratio(0.7)).unwrap();
    assert_eq!(spec.max_len(), 3 * (538 + 200) + 968);
    let spec = ViewSpec::new(PI05, 18, 4, 3, false, Budget::full()).unwrap();
    assert_eq!(spec.max_len(), 3 * 968);
    let spec = ViewSpec::new(TINY, 2, 4, 0, false, Budget::tokens(0)).unwrap();
    assert_eq!(spec.max_len(), 0);
}

// ------------------------------------------------------------- GPU views

/// Scores and validity of a whole ring.
struct Ring {
    spec: ViewSpec,
    scores: Vec<f32>,
    validity: Vec<u32>,
}

impl Ring {
    fn new(spec: ViewSpec, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let (r, l, p) = (spec.ring(), spec.layers(), spec.block().positions());
        Ring {
            scores: rng.vec(r * l * p, 1.0),
            validity: vec![1; r * p],
            spec,
        }
    }
    fn p(&self) -> usize {
        self.spec.block().positions()
    }
    fn set_score(&mut self, slot: usize, layer: usize, pos: usize, v: f32) {
        let (l, p) = (self.spec.layers(), self.p());
        self.scores[(slot * l + layer) * p + pos] = v;
    }
    /// Sets every layer's score of one slot.
    fn set_all_layers(&mut self, slot: usize, pos: usize, v: f32) {
        for l in 0..self.spec.layers() {
            self.set_score(slot, l, pos, v);
        }
    }
    fn mask_camera(&mut self, slot: usize, camera: usize) {
        let (p, t) = (self.p(), self.spec.block().tokens);
        self.validity[slot * p + camera * t..slot * p + (camera + 1) * t].fill(0);
    }
    /// Keeps the first `n` instruction slots of `slot` valid, pads the rest.
    fn prompt(&mut self, slot: usize, n: usize) {
        let p = self.p();
        let first = self.spec.block().visual();
        for (i, v) in self.validity[slot * p + first..(slot + 1) * p]
            .iter_mut()
            .enumerate()
        {
            *v = (i < n) as u32;
        }
    }
    /// Invalidates random visual slots with probability `frac`.
    fn scatter_invalid(&mut self, rng: &mut Rng, slot: usize, frac: f64) {
        let p = self.p();
        for v in &mut self.validity[slot * p..slot * p + self.spec.block().visual()] {
            if (rng.below(1000) as f64) < frac * 1000.0 {
                *v = 0;
            }
        }
    }
}

/// Builds the view on the GPU; checks the words past the count were set to
/// NONE (the buffer starts full of garbage) and the count fits.
fn gpu_view(k: &Kernels, ring: &Ring, history: &[usize], current: Option<usize>) -> Vec<ViewEntry> {
    let gpu = k.gpu();
    let spec = &ring.spec;
    let (r, l, p) = (spec.ring(), spec.layers(), ring.p());
    let scores = Tensor::from_f32(gpu, &[r, l, p], &ring.scores).unwrap();
    let validity = Tensor::from_u32(gpu, &[r, p], &ring.validity).unwrap();
    let bufs = ViewBuffers::new(gpu, spec).unwrap();
    bufs.entries
        .write_u32(gpu, &vec![0x1234_5678; bufs.entries.len()])
        .unwrap();
    bufs.count.write_u32(gpu, &[0xdead]).unwrap();
    bufs.set_blocks(gpu, spec, history, current).unwrap();
    let d = select(
        k,
        spec,
        &scores,
        &validity,
        &bufs.blocks,
        &bufs.entries,
        &bufs.count,
    )
    .unwrap();
    run(gpu, &[&d]).unwrap();
    let view = bufs.read(gpu).unwrap();
    let words = bufs.entries.to_vec_u32(gpu).unwrap();
    assert!(
        view.len() <= spec.max_len(),
        "view of {} exceeds max_len {}",
        view.len(),
        spec.max_len()
    );
    assert!(
        words[2 * view.len()..].iter().all(|&w| w == NONE),
        "entries past the count are not NONE"
    );
    view
}

/// The ranking key: u (max over layers, NaN layers ignored unless all are),
/// NaN lowest. `better(a, b)`: a is ranked before b.
fn u_of(ring: &Ring, slot: usize, pos: usize) -> f32 {
    let (l, p) = (ring.spec.layers(), ring.p());
    let vals: Vec<f32> = (0..l)
        .map(|li| ring.scores[(slot * l + li) * p + pos])
        .filter(|v| !v.is_nan())
        .collect();
    vals.into_iter().reduce(f32::max).unwrap_or(f32::NAN)
}
fn better(ua: f32, a: usize, ub: f32, b: usize) -> bool {
    match (ua.is_nan(), ub.is_nan()) {
        (false, true) => true,
        (true, false) => false,
        (true, true) => a < b,
        (false, false) => ua > ub || (ua == ub && a < b),
    }
}

/// SPEC §4 checked pairwise, independently of the reference's sort: the
/// view is the history blocks in order then the current block; per block,
/// positions ascend; per (block, camera) exactly min(κ_c, valid) valid slots
/// are kept and each ranks before every valid slot left out; every valid
/// instruction slot is kept; the current block is complete.
fn check_conditions(
    what: &str,
    ring: &Ring,
    history: &[usize],
    current: Option<usize>,
    view: &[ViewEntry],
) {
    let current = current.filter(|_| ring.spec.current()); // recorded, not viewed, otherwise
    let BlockShape {
        cameras, tokens, ..
    } = ring.spec.block();
    let p = ring.p();
    let valid = |s: usize, i: usize| ring.validity[s * p + i] != 0;
    let mut rest = view;
    for (bi, &slot) in history.iter().chain(current.as_ref()).enumerate() {
        let n = rest.iter().take_while(|e| e.slot as usize == slot).count();
        let (block, tail) = rest.split_at(n);
        rest = tail;
        let pos: Vec<usize> = block.iter().map(|e| e.position as usize).collect();
        assert!(
            pos.windows(2).all(|w| w[0] < w[1]),
            "{what}: block {bi} not in slot order: {pos:?}"
        );
        assert!(
            pos.iter().all(|&i| i < p && valid(slot, i)),
            "{what}: block {bi} holds an invalid slot"
        );
        let is_current = bi == history.len();
        for c in 0..cameras {
            let range = c * tokens..(c + 1) * tokens;
            let cand: Vec<usize> = range.clone().filter(|&i| valid(slot, i)).collect();
            let kept: Vec<usize> = pos.iter().copied().filter(|i| range.contains(i)).collect();
            let want = if is_current {
                cand.len()
            } else {
                ring.spec.quotas()[c].min(cand.len())
            };
            assert_eq!(
                kept.len(),
                want,
                "{what}: block {bi} camera {c} keeps {} of {} valid",
                kept.len(),
                cand.len()
            );
            for &i in &kept {
                for &j in cand.iter().filter(|j| !kept.contains(j)) {
                    let (ui, uj) = (u_of(ring, slot, i), u_of(ring, slot, j));
                    assert!(
                        better(ui, i, uj, j),
                        "{what}: block {bi} keeps slot {i} (u {ui}) over slot {j} (u {uj})"
                    );
                }
            }
        }
        let instr: Vec<usize> = (cameras * tokens..p).filter(|&i| valid(slot, i)).collect();
        let got: Vec<usize> = pos
            .iter()
            .copied()
            .filter(|&i| i >= cameras * tokens)
            .collect();
        assert_eq!(got, instr, "{what}: block {bi} instruction slots");
    }
    assert!(
        rest.is_empty(),
        "{what}: {} entries after the last block",
        rest.len()
    );
}

/// GPU against the reference and the pairwise conditions; returns the view.
fn check(
    backend: &str,
    k: &Kernels,
    ring: &Ring,
    history: &[usize],
    current: Option<usize>,
) -> Vec<ViewEntry> {
    let what = format!(
        "{backend} quotas {:?} history {history:?} current {current:?}",
        ring.spec.quotas()
    );
    let got = gpu_view(k, ring, history, current);
    let want =
        select_reference(&ring.spec, &ring.scores, &ring.validity, history, current).unwrap();
    if got != want {
        let first = got
            .iter()
            .zip(&want)
            .position(|(a, b)| a != b)
            .unwrap_or(got.len().min(want.len()));
        panic!(
            "{what}: GPU view differs from the reference at entry {first} (lengths {} vs {}): {:?} vs {:?}",
            got.len(),
            want.len(),
            got.get(first),
            want.get(first)
        );
    }
    check_conditions(&what, ring, history, current, &got);
    got
}

fn spec(shape: BlockShape, layers: usize, current: bool, budget: Budget) -> ViewSpec {
    ViewSpec::new(shape, layers, 4, 3, current, budget).unwrap()
}

/// Histories of 0 to N−1 = 3 blocks, in ring order that wraps, each with a
/// current block or none.
const HISTORIES: [(&[usize], usize); 4] = [(&[], 1), (&[2], 3), (&[3, 0], 1), (&[1, 2, 3], 0)];

#[test]
fn tiny_views_match_reference_over_budgets_and_histories() {
    let budgets = [
        Budget::tokens(0),
        Budget::tokens(1),
        Budget::tokens(7),  // below 4C = 12
        Budget::tokens(12), // exactly 4C
        Budget::tokens(13),
        Budget::ratio(0.7),
        Budget::tokens(48), // full
        Budget::tokens(500),
    ];
    for b in backends() {
        for (bi, &budget) in budgets.iter().enumerate() {
            for with_current in [false, true] {
                let mut ring = Ring::new(spec(TINY, 2, with_current, budget), 10 + bi as u64);
                let mut rng = Rng::new(99 + bi as u64);
                ring.mask_camera(3, 1); // a masked camera in one history block
                ring.prompt(1, 5); // instruction padding
                ring.prompt(2, 0);
                ring.scatter_invalid(&mut rng, 2, 0.3); // partly valid cameras
                ring.scatter_invalid(&mut rng, 0, 0.5);
                for (history, cur) in HISTORIES {
                    // The current slot is always recorded; the spec decides whether it is viewed.
                    let view = check(&b.name, &b.kernels, &ring, history, Some(cur));
                    if history.is_empty() && !with_current {
                        assert!(view.is_empty());
                    }
                }
            }
        }
    }
}

#[test]
fn ratio_one_gives_the_uncompressed_view() {
    for b in backends() {
        for (shape, layers) in [
            (TINY, 2),
            (PI05, 18),
            (
                BlockShape {
                    cameras: 2,
                    tokens: 3,
                    instruction_slots: 1,
                },
                1,
            ),
        ] {
            let mut ring = Ring::new(spec(shape, layers, true, Budget::full()), 5);
            let mut rng = Rng::new(6);
            ring.mask_camera(1, 0);
            ring.prompt(1, 1);
            ring.scatter_invalid(&mut rng, 2, 0.2);
            for (history, cur) in HISTORIES {
                let got = gpu_view(&b.kernels, &ring, history, Some(cur));
                let want = full_view_reference(&ring.spec, &ring.validity, history, Some(cur));
                assert_eq!(got, want, "{} {shape:?} history {history:?}", b.name);
            }
        }
    }
}

#[test]
fn ties_prefer_earlier_slots() {
    for b in backends() {
        // All scores equal: each camera keeps its first κ_c valid slots.
        let mut ring = Ring::new(spec(TINY, 2, false, Budget::tokens(13)), 1);
        ring.scores.fill(0.5);
        let p = ring.p();
        ring.validity[2 * p] = 0; // slot 2, camera 0, token 0 invalid
        let view = check(&b.name, &b.kernels, &ring, &[2], None);
        let cam = |c: usize| -> Vec<u32> {
            view.iter()
                .map(|e| e.position)
                .filter(|&i| (i as usize) / 16 == c && (i as usize) < 48)
                .collect()
        };
        assert_eq!(ring.spec.quotas(), [5, 4, 4]);
        assert_eq!(cam(0), [1, 2, 3, 4, 5]);
        assert_eq!(cam(1), [16, 17, 18, 19]);
        assert_eq!(cam(2), [32, 33, 34, 35]);

        // A hand-made camera: quota 2 among u = [1, 3, 3, 2, 3, 0…] keeps the
        // two earliest 3s; −0 and +0 tie exactly.
        let mut ring = Ring::new(spec(TINY, 2, false, Budget::tokens(6)), 2); // 2, 2, 2
        ring.scores.fill(-1.0);
        for (i, v) in [1.0, 3.0, 3.0, 2.0, 3.0].into_iter().enumerate() {
            ring.set_score(0, i % 2, i, v); // the max sits in either layer
        }
        ring.set_all_layers(0, 16 + 9, 0.0);
        ring.set_all_layers(0, 16 + 4, -0.0);
        ring.set_all_layers(0, 16 + 12, 0.0);
        ring.set_all_layers(0, 32 + 7, 5.0);
        ring.set_all_layers(0, 32 + 3, 5.0);
        let view = check(&b.name, &b.kernels, &ring, &[0], None);
        let visual: Vec<u32> = view
            .iter()
            .map(|e| e.position)
            .filter(|&i| i < 48)
            .collect();
        assert_eq!(visual, [1, 2, 16 + 4, 16 + 9, 32 + 3, 32 + 7]);

        // Coarse scores: many ties everywhere, at the pi05 size.
        let mut ring = Ring::new(spec(PI05, 18, true, Budget::ratio(0.7)), 3);
        ring.scores
            .iter_mut()
            .for_each(|v| *v = (*v * 4.0).round() / 4.0);
        check(&b.name, &b.kernels, &ring, &[0, 1, 2], Some(3));
    }
}

#[test]
fn nan_scores_rank_lowest() {
    for b in backends() {
        let mut ring = Ring::new(spec(TINY, 2, false, Budget::tokens(12)), 4); // 4 each
                                                                               // Camera 0: all NaN → its first 4 valid slots.
        for i in 0..16 {
            ring.set_all_layers(1, i, f32::NAN);
        }
        let p = ring.p();
        ring.validity[p + 1] = 0;
        // Camera 1: NaN below −inf and −MAX; a NaN layer does not hide a number in the other.
        for i in 16..32 {
            ring.set_all_layers(1, i, f32::NAN);
        }
        ring.set_all_layers(1, 20, f32::NEG_INFINITY);
        ring.set_all_layers(1, 25, -f32::MAX);
        ring.set_score(1, 0, 30, f32::NAN);
        ring.set_score(1, 1, 30, -7.0);
        // Camera 2: NaNs with negative sign bits and payloads among numbers.
        for (n, i) in (32..48).step_by(2).enumerate() {
            ring.set_all_layers(1, i, f32::from_bits(0xffc0_0000 | n as u32));
        }
        // Signalling-NaN bit patterns (smallest payloads), positive and negative.
        ring.set_all_layers(1, 34, f32::from_bits(0x7f80_0001));
        ring.set_all_layers(1, 36, f32::from_bits(0xff80_0001));
        let view = check(&b.name, &b.kernels, &ring, &[1], None);
        let cam = |c: u32| -> Vec<u32> {
            view.iter()
                .map(|e| e.position)
                .filter(|&i| i / 16 == c && i < 48)
                .collect()
        };
        assert_eq!(cam(0), [0, 2, 3, 4]);
        assert_eq!(cam(1), [16, 20, 25, 30]); // three numbers, then the earliest NaN
        assert!(
            cam(2).iter().all(|&i| i % 2 == 1),
            "camera 2 kept a NaN: {:?}",
            cam(2)
        );
    }
}

#[test]
fn masked_and_partly_valid_cameras_keep_their_quota() {
    for b in backends() {
        let mut ring = Ring::new(spec(TINY, 2, true, Budget::ratio(0.5)), 8); // κ = 24: 8 each
        assert_eq!(ring.spec.quotas(), [8, 8, 8]);
        ring.mask_camera(0, 1);
        let p = ring.p();
        // Camera 2 of slot 0: 3 valid slots, fewer than its quota: all kept.
        for i in 32..48 {
            ring.validity[i] = [33, 40, 47].contains(&i) as u32;
        }
        ring.prompt(0, 3);
        let view = check(&b.name, &b.kernels, &ring, &[0], Some(1));
        let block0: Vec<u32> = view
            .iter()
            .filter(|e| e.slot == 0)
            .map(|e| e.position)
            .collect();
        assert_eq!(block0.iter().filter(|&&i| i < 16).count(), 8);
        assert!(
            !block0.iter().any(|&i| (16..32).contains(&i)),
            "masked camera selected"
        );
        assert_eq!(
            block0
                .iter()
                .copied()
                .filter(|&i| (32..48).contains(&i))
                .collect::<Vec<_>>(),
            [33, 40, 47]
        );
        assert_eq!(
            block0
                .iter()
                .copied()
                .filter(|&i| i >= 48)
                .collect::<Vec<_>>(),
            [48, 49, 50]
        );
        assert_eq!(
            view.len(),
            8 + 3 + 3 + p,
            "masked camera's quota went elsewhere"
        );
    }
}

#[test]
fn pi05_views_match_reference() {
    for b in backends() {
        for (seed, current) in [(21, true), (22, false)] {
            let mut ring = Ring::new(spec(PI05, 18, current, Budget::ratio(0.7)), seed);
            let mut rng = Rng::new(seed + 100);
            for s in 0..4 {
                ring.prompt(s, 37);
            }
            ring.mask_camera(2, 2);
            ring.scatter_invalid(&mut rng, 1, 0.4);
            ring.scatter_invalid(&mut rng, 0, 0.1);
            for (history, cur) in HISTORIES {
                check(&b.name, &b.kernels, &ring, history, current.then_some(cur));
            }
        }
    }
}

#[test]
fn blocks_out_of_range_are_clamped_on_the_gpu() {
    // The host helpers refuse these; the kernel must still stay in bounds.
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let ring = Ring::new(spec(TINY, 2, true, Budget::tokens(6)), 30);
        let spec = &ring.spec;
        let scores = Tensor::from_f32(gpu, &[4, 2, ring.p()], &ring.scores).unwrap();
        let validity = Tensor::from_u32(gpu, &[4, ring.p()], &ring.validity).unwrap();
        let bufs = ViewBuffers::new(gpu, spec).unwrap();
        // 9 blocks claimed (3 read), slot 7 out of range, current slot 5 out of range.
        bufs.blocks.write_u32(gpu, &[9, 5, 0, 7, 2]).unwrap();
        let d = select(
            k,
            spec,
            &scores,
            &validity,
            &bufs.blocks,
            &bufs.entries,
            &bufs.count,
        )
        .unwrap();
        run(gpu, &[&d]).unwrap();
        let got = read_view(gpu, &bufs.entries, &bufs.count).unwrap();
        let want = select_reference(spec, &ring.scores, &ring.validity, &[0, 2], None).unwrap();
        assert_eq!(got, want, "{}", b.name);
    }
}

#[test]
fn select_rejects_mismatched_buffers() {
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let spec = spec(TINY, 2, true, Budget::ratio(0.7));
        let p = TINY.positions();
        let scores = Tensor::zeros(gpu, &[4, 2, p], DType::F32).unwrap();
        let validity = Tensor::zeros(gpu, &[4, p], DType::U32).unwrap();
        let bufs = ViewBuffers::new(gpu, &spec).unwrap();
        let bad_scores = Tensor::zeros(gpu, &[4, 3, p], DType::F32).unwrap();
        let small = Tensor::zeros(gpu, &[spec.max_len() - 1, 2], DType::U32).unwrap();
        let f32_validity = Tensor::zeros(gpu, &[4, p], DType::F32).unwrap();
        let short_blocks = Tensor::zeros(gpu, &[3], DType::U32).unwrap();
        let sel = |s: &Tensor, v: &Tensor, bl: &Tensor, e: &Tensor| {
            select(k, &spec, s, v, bl, e, &bufs.count)
        };
        assert!(matches!(
            sel(&bad_scores, &validity, &bufs.blocks, &bufs.entries),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            sel(&scores, &validity, &bufs.blocks, &small),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            sel(&scores, &f32_validity, &bufs.blocks, &bufs.entries),
            Err(Error::DType { .. })
        ));
        assert!(matches!(
            sel(&scores, &validity, &short_blocks, &bufs.entries),
            Err(Error::Shape { .. })
        ));
        assert!(sel(&scores, &validity, &bufs.blocks, &bufs.entries).is_ok());
    }
}

/// The view is built by 64 lanes on CPU adapters and 256 on hardware: run
/// every other test of this file again with 256 and with 32 lanes (32: each
/// lane holds the most slots of a chunk), forced through `Kernels::with_choice`
/// (`select_lanes=…`).
#[test]
fn other_lane_counts() {
    for lanes in ["256", "32"] {
        common::with_choice(
            &format!("select_lanes={lanes}"),
            |_| true,
            &[
                (
                    "quotas_match_hand_computed_cases",
                    quotas_match_hand_computed_cases,
                ),
                ("quotas_reject_bad_settings", quotas_reject_bad_settings),
                (
                    "max_len_counts_quotas_instructions_and_current_block",
                    max_len_counts_quotas_instructions_and_current_block,
                ),
                (
                    "tiny_views_match_reference_over_budgets_and_histories",
                    tiny_views_match_reference_over_budgets_and_histories,
                ),
                (
                    "ratio_one_gives_the_uncompressed_view",
                    ratio_one_gives_the_uncompressed_view,
                ),
                ("ties_prefer_earlier_slots", ties_prefer_earlier_slots),
                ("nan_scores_rank_lowest", nan_scores_rank_lowest),
                (
                    "masked_and_partly_valid_cameras_keep_their_quota",
                    masked_and_partly_valid_cameras_keep_their_quota,
                ),
                ("pi05_views_match_reference", pi05_views_match_reference),
                (
                    "blocks_out_of_range_are_clamped_on_the_gpu",
                    blocks_out_of_range_are_clamped_on_the_gpu,
                ),
                (
                    "select_rejects_mismatched_buffers",
                    select_rejects_mismatched_buffers,
                ),
            ],
        );
    }
}
