//! Attention over a read view against the dense masked reference, on every
//! backend: empty history, views with holes, masked cameras, padded
//! instruction slots, the expert's state-token mask, nkv 1 and 2, the
//! prefill and expert sizes, and compact positions.

use crate::common;

use common::{assert_close, backends, Backend, Rng};
use d2vla::kernels::attention::{self, AttentionArgs, RefInputs, RingLayout};
use d2vla::kernels::{run, DType, Kernels, Tensor};

/// Every attention version the backend can run, each on kernels of its own
/// (named backend/version): the subgroup ones where subgroups are 8 lanes,
/// the portable one everywhere.
fn versions(b: &Backend) -> Vec<(String, Kernels)> {
    attention::ATTENTION_VARIANTS
        .into_iter()
        .filter(|v| v.check(b.gpu()).is_ok())
        .map(|v| {
            let k = Kernels::new(b.gpu())
                .unwrap()
                .with_attention_variant(v)
                .unwrap()
                .with_stored_scores(true);
            (format!("{}/{}", b.name, v.name()), k)
        })
        .collect()
}

const THETA: f64 = 10000.0;

struct Scene {
    nh: usize,
    nkv: usize,
    dh: usize,
    slots: usize,
    positions: usize,
    ring_k: Vec<f32>,
    ring_v: Vec<f32>,
    q: Vec<f32>,
    own_k: Vec<f32>,
    own_v: Vec<f32>,
    own_valid: Vec<bool>,
    view: Vec<(usize, usize)>,
    state_first: bool,
}

struct GpuResult {
    out: Vec<f32>,
    lse: Vec<f32>,
    a_sum: Vec<f32>,
}

impl Scene {
    #[allow(clippy::too_many_arguments)]
    fn random(
        seed: u64,
        nh: usize,
        nkv: usize,
        dh: usize,
        slots: usize,
        positions: usize,
        nq: usize,
    ) -> Self {
        let mut rng = Rng::new(seed);
        let ring = slots * positions * nkv * dh;
        Scene {
            nh,
            nkv,
            dh,
            slots,
            positions,
            ring_k: rng.vec(ring, 1.0),
            ring_v: rng.vec(ring, 1.0),
            q: rng.vec(nq * nh * dh, 1.0),
            own_k: rng.vec(nq * nkv * dh, 1.0),
            own_v: rng.vec(nq * nkv * dh, 1.0),
            own_valid: vec![true; nq],
            view: Vec::new(),
            state_first: false,
        }
    }

    fn nq(&self) -> usize {
        self.own_valid.len()
    }

    /// The view's capacity: a little slack beyond the view.
    fn cap(&self) -> usize {
        self.view.len() + 3
    }

    fn gpu(&self, k: &Kernels, stats: bool) -> GpuResult {
        self.gpu_with(k, stats, false)
    }

    /// With `stored`, the attention stores its scores (a scratch of zeros,
    /// as the engine allocates it: a score or lse the statistics read but
    /// nobody wrote adds exp(0 − lse) or 1) and the statistics read them
    /// back; only where [`attention::score_layout`] says this version and
    /// size do.
    fn gpu_with(&self, k: &Kernels, stats: bool, stored: bool) -> GpuResult {
        let len = stored.then(|| {
            attention::score_layout(k, self.nq(), self.nh, self.nkv, self.dh, self.cap())
                .expect("stored scores at a size that stores none")
                .len()
        });
        self.try_gpu(k, stats, len).unwrap()
    }

    /// [`Scene::gpu_with`] with a score scratch of `scores` values (if any),
    /// the kernels' errors returned.
    fn try_gpu(
        &self,
        k: &Kernels,
        stats: bool,
        scores: Option<usize>,
    ) -> d2vla::kernels::Result<GpuResult> {
        let gpu = k.gpu();
        let nq = self.nq();
        let ring: Vec<f32> = self.ring_k.iter().chain(&self.ring_v).copied().collect();
        let own: Vec<f32> = self.own_k.iter().chain(&self.own_v).copied().collect();
        let ring_t = Tensor::from_f32(gpu, &[ring.len()], &ring).unwrap();
        let own_t = Tensor::from_f32(gpu, &[own.len()], &own).unwrap();
        let q_t = Tensor::from_f32(gpu, &[nq, self.nh, self.dh], &self.q).unwrap();
        let cap = self.cap();
        let mut pairs: Vec<u32> = self
            .view
            .iter()
            .flat_map(|&(s, t)| [s as u32, t as u32])
            .collect();
        pairs.resize(2 * cap, 0);
        let view_t = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
        let len_t = Tensor::from_u32(gpu, &[1], &[self.view.len() as u32]).unwrap();
        let rank_t = Tensor::from_u32(gpu, &[nq], &attention::own_ranks(&self.own_valid)).unwrap();
        let rows = cap + nq;
        let rope_t = Tensor::from_f32(
            gpu,
            &[rows, self.dh],
            &attention::rope_table(THETA, self.dh, rows),
        )
        .unwrap();
        let out_t = Tensor::from_f32(
            gpu,
            &[nq, self.nh, self.dh],
            &vec![f32::NAN; nq * self.nh * self.dh],
        )
        .unwrap();
        let lse_t = Tensor::zeros(gpu, &[nq, self.nh], DType::F32).unwrap();
        let a_t = Tensor::zeros(gpu, &[5 + cap + nq], DType::F32).unwrap();
        let args = AttentionArgs {
            q: &q_t,
            ring: &ring_t,
            ring_layout: RingLayout {
                slots: self.slots,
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
            heads: self.nh,
            kv_heads: self.nkv,
            head_dim: self.dh,
            state_first: self.state_first,
            out: &out_t,
            lse: &lse_t,
            scores: None,
        };
        let scores_t = scores.map(|n| Tensor::zeros(gpu, &[n], DType::F32).unwrap());
        let args = AttentionArgs {
            scores: scores_t.as_ref(),
            ..args
        };
        let mut d = vec![attention::attention(k, &args)?];
        if stats {
            // At offset 5, as one layer of a multi-layer buffer would be.
            d.push(attention::attention_stats(k, &args, &a_t, 5)?);
        }
        run(gpu, &d.iter().collect::<Vec<_>>())?;
        let a = a_t.to_vec(gpu).unwrap();
        Ok(GpuResult {
            out: out_t.to_vec(gpu).unwrap(),
            lse: lse_t.to_vec(gpu).unwrap(),
            // View entries from offset 5, own tokens after the view's capacity.
            a_sum: a[5..5 + self.view.len()]
                .iter()
                .chain(&a[5 + cap..5 + cap + nq])
                .copied()
                .collect(),
        })
    }

    fn reference(&self) -> attention::RefOutput {
        attention::reference(&self.ref_inputs())
    }

    fn ref_inputs(&self) -> RefInputs<'_> {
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

    /// GPU against the reference: output and lse everywhere (invalid queries
    /// output exactly zero), and the per-key probability sums.
    /// Also with the scores stored, where this version and size store
    /// them: returns whether it did.
    fn check(&self, k: &Kernels, what: &str) -> bool {
        let r = self.reference();
        self.check_against(&self.gpu(k, true), &r, what);
        let layout = attention::score_layout(k, self.nq(), self.nh, self.nkv, self.dh, self.cap());
        if layout.is_some() {
            let g = self.gpu_with(k, true, true);
            self.check_against(&g, &r, &format!("{what} (scores stored)"));
        }
        layout.is_some()
    }

    fn check_against(&self, g: &GpuResult, r: &attention::RefOutput, what: &str) {
        // f32 dot products of dh terms and a softmax over a few thousand keys:
        // errors of order 1e-6 relative; 2e-5 absolute leaves a margin.
        assert_close(&format!("{what}: out"), &g.out, &r.out, 2e-5, 1e-4);
        let lse_want: Vec<f64> = r
            .lse
            .iter()
            .map(|&v| if v.is_finite() { v } else { -3.0e38 })
            .collect();
        assert_close(&format!("{what}: lse"), &g.lse, &lse_want, 1e-4, 1e-5);
        assert_close(&format!("{what}: a_sum"), &g.a_sum, &r.a_sum, 1e-4, 1e-4);
    }
}

fn view_of(blocks: &[(usize, Vec<usize>)]) -> Vec<(usize, usize)> {
    blocks
        .iter()
        .flat_map(|(slot, toks)| toks.iter().map(move |&t| (*slot, t)))
        .collect()
}

#[test]
fn empty_history_prefill() {
    for b in backends() {
        for (name, k) in versions(b) {
            let s = Scene::random(1, 4, 1, 16, 2, 24, 24);
            s.check(&k, &format!("{name} empty history"));
        }
    }
}

/// Head dims whose vec4s fill one, part of one, two, three and all eight
/// subgroups of the split P·V (dh 8 … 256), the largest the lane versions
/// run with their head vectors in registers (32), GQA groups of 8, 1 and 2
/// heads, row counts that are not a multiple of 16, a view with holes.
/// (Each head dim is a pipeline of every lane version; the other tests use
/// these head dims.) Two `#[test]`s, the narrow head dims and the wide ones,
/// so that they spread over both backends.
const HEAD_DIMS: [(usize, usize, usize, usize); 8] = [
    (8, 8, 1, 5),
    (16, 8, 1, 37),
    (32, 2, 2, 19),
    (40, 4, 1, 9),
    (64, 4, 2, 21),
    (72, 3, 1, 11),
    (136, 2, 1, 7),
    (256, 8, 1, 3),
];

fn every_head_dim_and_version(dims: std::ops::Range<usize>) {
    let mut stored = Vec::new();
    for b in backends() {
        for (name, k) in versions(b) {
            for i in dims.clone() {
                let (dh, nh, nkv, nq) = HEAD_DIMS[i];
                // 150 view entries: two full tiles of 64 keys and part of a
                // third, so every subgroup of a tile has keys.
                let mut s = Scene::random(100 + i as u64, nh, nkv, dh, 2, 100, nq);
                s.view = view_of(&[(1, (0..100).collect()), (0, (0..100).step_by(2).collect())]);
                s.own_valid[nq / 2] = false;
                if s.check(&k, &format!("{name} dh {dh} nh {nh} nkv {nkv} nq {nq}")) {
                    stored.push(dh);
                }
            }
            // The lane version over dh 32 stores its scores for the
            // statistics (and was checked both ways); no other does.
            let want: Vec<usize> = if name.ends_with("/sg-lane") {
                dims.clone()
                    .map(|i| HEAD_DIMS[i].0)
                    .filter(|&dh| dh > 32)
                    .collect()
            } else {
                Vec::new()
            };
            assert_eq!(stored, want, "{name}: head dims whose scores were stored");
            stored.clear();
        }
    }
}

#[test]
fn every_narrow_head_dim_and_version() {
    every_head_dim_and_version(0..4);
}

#[test]
fn every_wide_head_dim_and_version() {
    every_head_dim_and_version(4..HEAD_DIMS.len());
}

#[test]
fn view_with_holes_masked_camera_and_padding() {
    for b in backends() {
        for (name, k) in versions(b) {
            // Two cameras of 8 tokens and 6 instruction slots per block (P = 22).
            let mut s = Scene::random(2, 4, 2, 32, 3, 22, 22);
            // Oldest block in slot 2 with holes; slot 0 with camera 1 masked.
            s.view = view_of(&[
                (2, vec![0, 3, 4, 7, 9, 15, 16, 17]),
                (0, vec![1, 2, 5, 16, 18]),
            ]);
            // Current block: camera 1 (tokens 8..16) unavailable, 3 padded instruction slots.
            for t in (8..16).chain(19..22) {
                s.own_valid[t] = false;
            }
            s.check(&k, &format!("{name} holes, masked camera, padding"));
        }
    }
}

#[test]
fn expert_state_token_and_pi05_mode() {
    for b in backends() {
        for (name, k) in versions(b) {
            for (state_first, nkv) in [(true, 1), (false, 1), (true, 2)] {
                // State token + 25 action tokens over a view of a full and a partial block.
                let mut s = Scene::random(3 + nkv as u64, 8, nkv, 32, 2, 40, 26);
                s.view = view_of(&[(1, (0..40).collect()), (0, (0..40).step_by(3).collect())]);
                s.state_first = state_first;
                s.check(
                    &k,
                    &format!("{name} expert state_first={state_first} nkv={nkv}"),
                );
            }
        }
    }
}

/// The expert's call at the `pi05` head shape (nh 8, nkv 1, dh 256, the
/// state token first) over three historical blocks at ratio 0.7 and the
/// current block, with blocks of 120 positions instead of 968 (96 visual,
/// 67 of them kept, and 24 instruction slots): 393 keys, seven key tiles.
/// (`benches/attention.rs` times the model-sized call.)
#[test]
fn expert_size_at_pi05_head_shape() {
    for b in backends() {
        let mut s = Scene::random(4, 8, 1, 256, 4, 120, 26);
        let mut rng = Rng::new(44);
        let mut blocks = Vec::new();
        for slot in [1, 2, 3] {
            let mut visual: Vec<usize> = (0..96).collect();
            for i in (1..visual.len()).rev() {
                visual.swap(i, rng.below(i + 1));
            }
            let mut toks: Vec<usize> = visual[..67].to_vec();
            toks.extend(96..120);
            toks.sort();
            blocks.push((slot, toks));
        }
        blocks.push((0, (0..120).collect()));
        s.view = view_of(&blocks);
        s.state_first = true;
        s.check(&b.kernels, &format!("{} pi05 expert head shape", b.name));
    }
}

/// The prefill at the `pi05` head shape: 120 current tokens (camera 2
/// masked, 14 padded instruction slots) over three historical blocks at
/// ratio 0.7, every query against the reference (the model-sized prefill,
/// 968 tokens, is timed by `benches/attention.rs`).
#[test]
fn prefill_size_at_pi05_head_shape() {
    for b in backends() {
        let mut s = Scene::random(5, 8, 1, 256, 4, 120, 120);
        for t in (64..96).chain(106..120) {
            s.own_valid[t] = false;
        }
        let mut blocks = Vec::new();
        for slot in [3, 0, 1] {
            let toks: Vec<usize> = (0..96)
                .filter(|t| (t * 7 + slot) % 10 < 7)
                .chain(96..120)
                .collect();
            blocks.push((slot, toks));
        }
        s.view = view_of(&blocks);
        s.check(&b.kernels, &format!("{} prefill head shape", b.name));
    }
}

#[test]
fn positions_are_compact() {
    for b in backends() {
        // The same valid tokens, with an invalid one inserted at two places,
        // and the same history stored in other ring slots and tokens: every
        // valid query's output is the same.
        let base = Scene::random(6, 4, 1, 16, 2, 12, 10);
        let mut a = Scene {
            ..Scene::random(6, 4, 1, 16, 2, 12, 10)
        };
        a.view = vec![(0, 1), (0, 4), (1, 2)];
        let run_with_gap = |gap: usize| {
            // Own tokens 0..10 with an invalid copy of token 0 inserted at `gap`.
            let mut s = Scene::random(7, 4, 1, 16, 2, 12, 11);
            let (w_q, w_kv) = (4 * 16, 16);
            let mut q = Vec::new();
            let mut k = Vec::new();
            let mut v = Vec::new();
            let mut valid = Vec::new();
            for j in 0..11 {
                let src = if j < gap {
                    j
                } else if j == gap {
                    0
                } else {
                    j - 1
                };
                q.extend_from_slice(&base.q[src * w_q..(src + 1) * w_q]);
                k.extend_from_slice(&base.own_k[src * w_kv..(src + 1) * w_kv]);
                v.extend_from_slice(&base.own_v[src * w_kv..(src + 1) * w_kv]);
                valid.push(j != gap);
            }
            s.q = q;
            s.own_k = k;
            s.own_v = v;
            s.own_valid = valid;
            s.ring_k = base.ring_k.clone();
            s.ring_v = base.ring_v.clone();
            s.view = a.view.clone();
            let out = s.gpu(&b.kernels, false).out;
            // The valid queries' outputs, in token order.
            (0..11)
                .filter(|&j| j != gap)
                .flat_map(|j| out[j * w_q..(j + 1) * w_q].to_vec())
                .collect::<Vec<f32>>()
        };
        let first = run_with_gap(3);
        let second = run_with_gap(9);
        let diff = first
            .iter()
            .zip(&second)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            diff <= 1e-6,
            "{}: output moved by {diff} with the invalid slot's place",
            b.name
        );

        // History stored elsewhere in the ring: same output.
        let mut moved = base.ring_k.clone();
        let mut moved_v = base.ring_v.clone();
        let kv = 16;
        let relocate =
            |src: &[f32], dst: &mut Vec<f32>, from: (usize, usize), to: (usize, usize)| {
                let (f, t) = ((from.0 * 12 + from.1) * kv, (to.0 * 12 + to.1) * kv);
                dst[t..t + kv].copy_from_slice(&src[f..f + kv]);
            };
        let targets = [(1, 11), (0, 7), (0, 0)];
        for (&from, &to) in a.view.iter().zip(&targets) {
            relocate(&base.ring_k, &mut moved, from, to);
            relocate(&base.ring_v, &mut moved_v, from, to);
        }
        let mut original = Scene::random(6, 4, 1, 16, 2, 12, 10);
        original.view = a.view.clone();
        let mut relocated = Scene::random(6, 4, 1, 16, 2, 12, 10);
        relocated.ring_k = moved;
        relocated.ring_v = moved_v;
        relocated.view = targets.to_vec();
        let (x, y) = (
            original.gpu(&b.kernels, false).out,
            relocated.gpu(&b.kernels, false).out,
        );
        assert_eq!(
            x, y,
            "{}: where history sits in the ring changed the result",
            b.name
        );
    }
}

#[test]
fn a_version_the_adapter_cannot_run_is_a_clear_error() {
    for v in attention::ATTENTION_VARIANTS {
        assert_eq!(attention::AttentionVariant::from_name(v.name()), Some(v));
    }
    assert_eq!(attention::AttentionVariant::from_name("sg-fast"), None);
    for b in backends() {
        let eight = b.gpu().subgroup_size() == Some(8);
        for v in attention::ATTENTION_VARIANTS {
            let forced = Kernels::new(b.gpu()).unwrap().with_attention_variant(v);
            match (v, eight) {
                (attention::AttentionVariant::Portable | attention::AttentionVariant::Lane, _)
                | (_, true) => {
                    assert!(forced.is_ok(), "{}: {} refused", b.name, v.name())
                }
                _ => {
                    let e = forced.err().expect("a subgroup version without subgroups");
                    assert!(
                        e.to_string().contains("subgroups of exactly 8 lanes"),
                        "{}: {e}",
                        b.name
                    );
                }
            }
        }
    }
}

/// A score scratch where the version and size store no scores, or one too
/// short for them, is an error that says so (and a version that would store
/// them still runs the statistics without one).
#[test]
fn a_score_scratch_it_cannot_use_is_a_clear_error() {
    for b in backends() {
        let mut storing = 0;
        for (name, k) in versions(b) {
            for dh in [16, 64] {
                let mut s = Scene::random(9, 4, 1, dh, 2, 40, 9);
                s.view = view_of(&[(1, (0..40).collect())]);
                match attention::score_layout(&k, s.nq(), s.nh, s.nkv, s.dh, s.cap()) {
                    None => {
                        let e = s
                            .try_gpu(&k, true, Some(4096))
                            .err()
                            .expect("scores accepted");
                        assert!(
                            e.to_string().contains("does not store its scores"),
                            "{name} dh {dh}: {e}"
                        );
                    }
                    Some(l) => {
                        storing += 1;
                        let e = s
                            .try_gpu(&k, true, Some(l.len() - 1))
                            .err()
                            .expect("short scores accepted");
                        assert!(
                            e.to_string().contains("scores holds"),
                            "{name} dh {dh}: {e}"
                        );
                        // A version that would store them runs without
                        // (every other test runs the rest without scores).
                        assert!(
                            s.try_gpu(&k, true, None).is_ok(),
                            "{name} dh {dh}: without scores"
                        );
                    }
                }
            }
        }
        // sg-lane at dh 64 stores, where the adapter has 8-lane subgroups.
        let want = usize::from(b.gpu().subgroup_size() == Some(8));
        assert_eq!(storing, want, "{}: versions that stored scores", b.name);
    }
}
