//! Ring slots as data (`kernels/src/slot.rs`) on every backend and kernel
//! that takes them: a dispatch recorded once with [`Offset::Slot`] offsets
//! computes, for every slot the table names, bit for bit what the
//! fixed-offset dispatch of that slot computes; rewriting the table between
//! two submissions of the same dispatch moves its reads and writes; a table
//! value past the last slot is clamped to it; bad slot offsets are refused
//! when the dispatch is built.

use crate::common;

use common::{backends, Rng};
use d2vla::kernels::attention::{self, AttentionArgs, RingLayout};
use d2vla::kernels::gemm::{self, KvResidual, OutSlice};
use d2vla::kernels::mha::{self, MhaArgs};
use d2vla::kernels::{
    elementwise, run, DType, Dispatch, Epilogue, Error, GemmVariant, Gpu, Kernels, Offset,
    SlotOffset, Tensor,
};

/// What the table's other words hold: no slot any test uses.
const GARBAGE: u32 = 0xdead_beef;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn run_all(gpu: &Gpu, d: &[Dispatch]) {
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
}

/// Runs `fixed(slot)` (a fresh fixed-offset recording per slot) and the one
/// slot recording `slotted` with the table naming each slot, from the same
/// initial contents of `targets`, and checks they agree bit for bit. The
/// table's `word` holds the slot; the other words hold `others`. Also checks
/// that the slots' results differ (so the table did move the dispatch) and
/// that a value past the last slot acts as the last slot.
#[allow(clippy::too_many_arguments)]
fn check_slots(
    what: &str,
    gpu: &Gpu,
    targets: &[&Tensor],
    init: &[Vec<f32>],
    table: &Tensor,
    (word, others): (usize, u32),
    slots: usize,
    fixed: &dyn Fn(usize) -> Vec<Dispatch>,
    slotted: &[Dispatch],
) {
    let reset = || {
        for (t, v) in targets.iter().zip(init) {
            t.write_f32(gpu, v).unwrap();
        }
    };
    let read = || -> Vec<u32> {
        targets
            .iter()
            .flat_map(|t| bits(&t.to_vec(gpu).unwrap()))
            .collect()
    };
    let set_table = |value: u32| {
        let mut words = vec![others; table.len()];
        words[word] = value;
        table.write_u32(gpu, &words).unwrap();
    };
    let mut by_slot = Vec::new();
    for s in 0..slots {
        reset();
        run_all(gpu, &fixed(s));
        let want = read();
        reset();
        set_table(s as u32);
        run_all(gpu, slotted);
        assert!(
            read() == want,
            "{what}: slot {s} through the table differs from the fixed offset"
        );
        by_slot.push(want);
    }
    for s in 1..slots {
        assert!(
            by_slot[s] != by_slot[0],
            "{what}: slots 0 and {s} gave the same result: the test proves nothing"
        );
    }
    reset();
    set_table(1000);
    run_all(gpu, slotted);
    assert!(
        read() == by_slot[slots - 1],
        "{what}: a table value past the last slot must act as the last slot"
    );
}

fn slot<'a>(table: &'a Tensor, word: u32, base: usize, stride: usize, slots: usize) -> Offset<'a> {
    Offset::Slot(SlotOffset {
        table,
        word,
        stride,
        base,
        slots,
    })
}

fn gemm_variants(k: &Kernels) -> Vec<Kernels> {
    [
        GemmVariant::Subgroup,
        GemmVariant::RegisterBlocked,
        GemmVariant::Tiled,
    ]
    .into_iter()
    .filter_map(|v| Kernels::new(k.gpu()).ok()?.with_gemm_variant(v).ok())
    .collect()
}

/// `gemm_into` writing `[M, N]` into ring slot `s` (rows at a stride wider
/// than N) as a residual add (which reads the slot, then writes it), for
/// every GEMM variant. (The other epilogues address Y the same way; each
/// would be one more pipeline a variant, and `tests/gemm.rs` checks them.)
#[test]
fn gemm_into_a_ring_slot_from_the_table() {
    let (m, n, kd, slots) = (5, 19, 12, 3);
    let (base, row_stride) = (5, n + 2);
    let stride = m * row_stride + 7;
    let total = base + slots * stride + 3;
    for b in backends() {
        for k in gemm_variants(&b.kernels) {
            let gpu = k.gpu();
            let mut rng = Rng::new(11);
            let xt = Tensor::from_f32(gpu, &[m, kd], &rng.vec(m * kd, 1.0)).unwrap();
            let wt = Tensor::weight(gpu, [n, kd], DType::F32, &rng.vec(n * kd, 0.3)).unwrap();
            let bt = Tensor::from_f32(gpu, &[n], &rng.vec(n, 0.5)).unwrap();
            let y0 = rng.vec(total, 1.0);
            let yt = Tensor::from_f32(gpu, &[total], &y0).unwrap();
            let table = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
            let epi = Epilogue::Residual;
            let rec = |offset: Offset<'_>| {
                let out = OutSlice {
                    tensor: &yt,
                    offset,
                    stride: row_stride,
                };
                gemm::gemm_into(&k, &xt, &wt, Some(&bt), epi, out).unwrap()
            };
            let slotted = rec(slot(&table, 1, base, stride, slots));
            let what = format!("{} {:?} gemm_into {epi:?}", b.name, k.gemm_variant());
            let fixed = |s: usize| rec(Offset::Fixed(base + s * stride));
            check_slots(
                &what,
                gpu,
                &[&yt],
                std::slice::from_ref(&y0),
                &table,
                (1, GARBAGE),
                slots,
                &fixed,
                &slotted,
            );
        }
    }
}

/// The adapter's fused KV residual: the anchor read from anchor-ring slot
/// `a` (table word 1) and the refined block written into FIFO slot `o`
/// (word 0), every pair, every GEMM variant.
#[test]
fn kv_residual_anchor_and_out_slots_from_the_table() {
    let (p, kv, ma) = (6, 8, 10);
    let (anchor_slots, out_slots) = (3, 2);
    let block = p * kv;
    // K of every slot, then V of every slot, as a ring lays them out.
    let a_vbase = anchor_slots * block + 4;
    let o_vbase = out_slots * block;
    for b in backends() {
        for k in gemm_variants(&b.kernels) {
            let gpu = k.gpu();
            let mut rng = Rng::new(21);
            let ht = Tensor::from_f32(gpu, &[p, ma], &rng.vec(p * ma, 1.0)).unwrap();
            let wt =
                Tensor::weight(gpu, [2 * kv, ma], DType::BF16, &rng.vec(2 * kv * ma, 0.3)).unwrap();
            let bias = Tensor::from_f32(gpu, &[2 * kv], &rng.vec(2 * kv, 0.2)).unwrap();
            let anchor = Tensor::from_f32(
                gpu,
                &[a_vbase + anchor_slots * block],
                &rng.vec(a_vbase + anchor_slots * block, 1.0),
            )
            .unwrap();
            let valid = Tensor::from_u32(gpu, &[p], &[1, 1, 0, 1, 1, 0]).unwrap();
            let out0 = rng.vec(2 * out_slots * block, 1.0);
            let out = Tensor::from_f32(gpu, &[out0.len()], &out0).unwrap();
            let table = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
            let rec = |ak: Offset<'_>, av: Offset<'_>, ok: Offset<'_>, ov: Offset<'_>| {
                let r = KvResidual {
                    anchor: &anchor,
                    anchor_k_offset: ak,
                    anchor_v_offset: av,
                    valid: &valid,
                    gate_k: 0.7,
                    gate_v: -0.4,
                    out_k_offset: ok,
                    out_v_offset: ov,
                };
                d2vla::kernels::kv_residual::kv_residual(&k, &ht, &wt, Some(&bias), r, &out)
                    .unwrap()
            };
            let slotted = rec(
                slot(&table, 1, 0, block, anchor_slots),
                slot(&table, 1, a_vbase, block, anchor_slots),
                slot(&table, 0, 0, block, out_slots),
                slot(&table, 0, o_vbase, block, out_slots),
            );
            let what = format!("{} {:?} kv_residual", b.name, k.gemm_variant());
            // One anchor slot at a time (word 1), the FIFO slot fixed in the table.
            for o in 0..out_slots {
                let fixed = |a: usize| {
                    rec(
                        (a * block).into(),
                        (a_vbase + a * block).into(),
                        (o * block).into(),
                        (o_vbase + o * block).into(),
                    )
                };
                check_anchor(
                    &what,
                    gpu,
                    &out,
                    &out0,
                    &table,
                    o,
                    anchor_slots,
                    &fixed,
                    &slotted,
                );
            }
            // The FIFO slot (word 0) through the table, the anchor (word 1) at slot 0.
            let fixed = |o: usize| {
                rec(
                    0.into(),
                    a_vbase.into(),
                    (o * block).into(),
                    (o_vbase + o * block).into(),
                )
            };
            check_slots(
                &what,
                gpu,
                &[&out],
                std::slice::from_ref(&out0),
                &table,
                (0, 0),
                out_slots,
                &fixed,
                &slotted,
            );
        }
    }
}

/// The anchor slot (word 1) through the table, word 0 held at `o`.
#[allow(clippy::too_many_arguments)]
fn check_anchor(
    what: &str,
    gpu: &Gpu,
    out: &Tensor,
    out0: &[f32],
    table: &Tensor,
    o: usize,
    slots: usize,
    fixed: &dyn Fn(usize) -> Vec<Dispatch>,
    slotted: &[Dispatch],
) {
    let mut seen = Vec::new();
    for a in 0..slots {
        out.write_f32(gpu, out0).unwrap();
        run_all(gpu, &fixed(a));
        let want = bits(&out.to_vec(gpu).unwrap());
        out.write_f32(gpu, out0).unwrap();
        table.write_u32(gpu, &[o as u32, a as u32]).unwrap();
        run_all(gpu, slotted);
        assert!(
            bits(&out.to_vec(gpu).unwrap()) == want,
            "{what}: anchor slot {a}, out slot {o} differs from fixed"
        );
        assert!(
            !seen.contains(&want),
            "{what}: anchor slot {a} gave another slot's result"
        );
        seen.push(want);
    }
}

/// The prefill's attention: own K/V are the ring slot the call writes,
/// read in place (own = ring), with its statistics.
#[test]
fn attention_own_block_from_the_table() {
    let (nh, nkv, dh, positions, slots) = (4, 2, 16, 5, 3);
    let blk = positions * nkv * dh;
    let vbase = slots * blk;
    let view: Vec<(usize, usize)> = vec![(0, 1), (2, 3), (1, 0), (0, 4)];
    for b in backends() {
        let k = &b.kernels;
        let gpu = k.gpu();
        let mut rng = Rng::new(31);
        let ring = Tensor::from_f32(gpu, &[2 * vbase], &rng.vec(2 * vbase, 1.0)).unwrap();
        let nq = positions;
        let q = Tensor::from_f32(gpu, &[nq, nh, dh], &rng.vec(nq * nh * dh, 1.0)).unwrap();
        let cap = view.len() + 2;
        let mut pairs: Vec<u32> = view
            .iter()
            .flat_map(|&(s, t)| [s as u32, t as u32])
            .collect();
        pairs.resize(2 * cap, 0);
        let view_t = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
        let len_t = Tensor::from_u32(gpu, &[1], &[view.len() as u32]).unwrap();
        let rank_t = Tensor::from_u32(
            gpu,
            &[nq],
            &attention::own_ranks(&[true, true, false, true, true]),
        )
        .unwrap();
        let rows = cap + nq;
        let rope =
            Tensor::from_f32(gpu, &[rows, dh], &attention::rope_table(10000.0, dh, rows)).unwrap();
        let out = Tensor::zeros(gpu, &[nq, nh, dh], DType::F32).unwrap();
        let lse = Tensor::zeros(gpu, &[nq, nh], DType::F32).unwrap();
        let a_sum = Tensor::zeros(gpu, &[cap + nq], DType::F32).unwrap();
        let table = Tensor::zeros(gpu, &[3], DType::U32).unwrap();
        let rec = |ko: Offset<'_>, vo: Offset<'_>| {
            let args = AttentionArgs {
                q: &q,
                ring: &ring,
                ring_layout: RingLayout {
                    slots,
                    positions,
                    k_offset: 0,
                    v_offset: vbase,
                },
                own: &ring,
                own_k_offset: ko,
                own_v_offset: vo,
                view: &view_t,
                view_len: &len_t,
                view_capacity: cap,
                own_rank: &rank_t,
                rope: &rope,
                heads: nh,
                kv_heads: nkv,
                head_dim: dh,
                state_first: false,
                out: &out,
                lse: &lse,
                scores: None,
            };
            vec![
                attention::attention(k, &args).unwrap(),
                attention::attention_stats(k, &args, &a_sum, 0).unwrap(),
            ]
        };
        let slotted = rec(
            slot(&table, 2, 0, blk, slots),
            slot(&table, 2, vbase, blk, slots),
        );
        let fixed = |s: usize| rec((s * blk).into(), (vbase + s * blk).into());
        let zeros = |t: &Tensor| vec![0.0; t.len()];
        check_slots(
            &format!("{} attention", b.name),
            gpu,
            &[&out, &lse, &a_sum],
            &[zeros(&out), zeros(&lse), zeros(&a_sum)],
            &table,
            (2, GARBAGE),
            slots,
            &fixed,
            &slotted,
        );
    }
}

/// The adapter's attentions over an anchor slot: K and V rows of ring slot
/// `a` (word 1), the output into out-ring slot `o` (word 0); the vec4
/// version (offsets multiples of 4) and the scalar one.
#[test]
fn mha_key_value_and_out_slots_from_the_table() {
    let (nq, nk, heads, dh, slots) = (6, 9, 2, 8, 3);
    let width = heads * dh;
    for (pad, what) in [(0, "vec4"), (1, "scalar")] {
        let stride = width + pad;
        let kblk = nk * stride + 4;
        let oblk = nq * stride + 4 * pad + 8;
        let vbase = slots * kblk;
        for b in backends() {
            let k = &b.kernels;
            let gpu = k.gpu();
            let mut rng = Rng::new(41);
            let q = Tensor::from_f32(gpu, &[nq * width], &rng.vec(nq * width, 1.0)).unwrap();
            let kv = Tensor::from_f32(gpu, &[2 * vbase], &rng.vec(2 * vbase, 1.0)).unwrap();
            let out0 = rng.vec(slots * oblk, 1.0);
            let out = Tensor::from_f32(gpu, &[out0.len()], &out0).unwrap();
            let table = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
            let rec = |ko: Offset<'_>, vo: Offset<'_>, oo: Offset<'_>| {
                vec![mha::mha(
                    k,
                    &MhaArgs {
                        q: &q,
                        q_offset: 0.into(),
                        q_stride: width,
                        k: &kv,
                        k_offset: ko,
                        k_stride: stride,
                        v: &kv,
                        v_offset: vo,
                        v_stride: stride,
                        key_valid: None,
                        segments: 1,
                        nq,
                        nk,
                        heads,
                        head_dim: dh,
                        scale: 0.3,
                        out: &out,
                        out_offset: oo,
                        out_stride: stride,
                    },
                )
                .unwrap()]
            };
            // One word moves keys, values and output together.
            let slotted = rec(
                slot(&table, 1, 0, kblk, slots),
                slot(&table, 1, vbase, kblk, slots),
                slot(&table, 1, pad, oblk, slots),
            );
            let fixed = |s: usize| {
                rec(
                    (s * kblk).into(),
                    (vbase + s * kblk).into(),
                    (pad + s * oblk).into(),
                )
            };
            let name = format!("{} mha {what}", b.name);
            check_slots(
                &name,
                gpu,
                &[&out],
                std::slice::from_ref(&out0),
                &table,
                (1, GARBAGE),
                slots,
                &fixed,
                &slotted,
            );
        }
    }
}

/// `copy_at` from a ring slot (word 1) into another ring's slot (word 0).
#[test]
fn copy_between_slots_from_the_table() {
    // Multiples of 4 (the vec4 version) and not.
    for (n, stride, dbase) in [(12, 16, 4), (7, 9, 1)] {
        let slots = 3;
        for b in backends() {
            let k = &b.kernels;
            let gpu = k.gpu();
            let mut rng = Rng::new(51);
            let src =
                Tensor::from_f32(gpu, &[slots * stride], &rng.vec(slots * stride, 1.0)).unwrap();
            let dst0 = rng.vec(slots * stride + dbase, 1.0);
            let dst = Tensor::from_f32(gpu, &[dst0.len()], &dst0).unwrap();
            let table = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
            let rec = |so: Offset<'_>, dso: Offset<'_>| {
                vec![elementwise::copy_at(k, &src, so, &dst, dso, n).unwrap()]
            };
            let slotted = rec(
                slot(&table, 1, 0, stride, slots),
                slot(&table, 1, dbase, stride, slots),
            );
            let fixed = |s: usize| rec((s * stride).into(), (dbase + s * stride).into());
            let name = format!("{} copy n={n}", b.name);
            check_slots(
                &name,
                gpu,
                &[&dst],
                std::slice::from_ref(&dst0),
                &table,
                (1, GARBAGE),
                slots,
                &fixed,
                &slotted,
            );
        }
    }
}

/// Slot offsets that could leave their tensor, tables of the wrong kind and
/// split tensors are refused when the dispatch is built.
#[test]
fn bad_slot_offsets_are_refused() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let k = &b.kernels;
    let gpu = k.gpu();
    let (m, n, kd) = (2, 8, 4);
    let xt = Tensor::zeros(gpu, &[m, kd], DType::F32).unwrap();
    let wt = Tensor::weight(gpu, [n, kd], DType::F32, &vec![0.0; n * kd]).unwrap();
    let yt = Tensor::zeros(gpu, &[3 * m * n], DType::F32).unwrap();
    let table = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
    let other = Tensor::zeros(gpu, &[2], DType::U32).unwrap();
    let f32_table = Tensor::zeros(gpu, &[2], DType::F32).unwrap();
    let into = |offset: Offset<'_>| {
        gemm::gemm_into(
            k,
            &xt,
            &wt,
            None,
            Epilogue::None,
            OutSlice {
                tensor: &yt,
                offset,
                stride: n,
            },
        )
    };
    let shape = |r: Result<Vec<Dispatch>, Error>| matches!(r, Err(Error::Shape { .. }));
    // Three slots of m·n fit; a fourth would not, nor a base that pushes the last one out.
    assert!(into(slot(&table, 0, 0, m * n, 3)).is_ok());
    assert!(shape(into(slot(&table, 0, 0, m * n, 4))));
    assert!(shape(into(slot(&table, 0, 1, m * n, 3))));
    assert!(shape(into(slot(&table, 0, 0, m * n, 0))));
    assert!(
        shape(into(slot(&table, 2, 0, m * n, 3))),
        "a table word past the table"
    );
    assert!(
        shape(into(slot(&table, 0, 0, usize::MAX / 2, 3))),
        "an overflowing slot range"
    );
    assert!(matches!(
        into(slot(&f32_table, 0, 0, m * n, 3)),
        Err(Error::DType { .. })
    ));
    // Two tables in one dispatch.
    let anchor = Tensor::zeros(gpu, &[2 * m * (n / 2)], DType::F32).unwrap();
    let valid = Tensor::zeros(gpu, &[m], DType::U32).unwrap();
    let blk = m * n / 2;
    let r = KvResidual {
        anchor: &anchor,
        anchor_k_offset: slot(&table, 1, 0, blk, 1),
        anchor_v_offset: slot(&other, 1, blk, blk, 1),
        valid: &valid,
        gate_k: 0.0,
        gate_v: 0.0,
        out_k_offset: 0.into(),
        out_v_offset: blk.into(),
    };
    assert!(matches!(
        d2vla::kernels::kv_residual::kv_residual(k, &xt, &wt, None, r, &yt),
        Err(Error::Invalid { .. })
    ));
    // Attention's own offsets are vec4 offsets: a stride of 6 elements is refused.
    let (nh, dh, p) = (1, 8, 2);
    let ring = Tensor::zeros(gpu, &[64], DType::F32).unwrap();
    let q = Tensor::zeros(gpu, &[p, nh, dh], DType::F32).unwrap();
    let view_t = Tensor::zeros(gpu, &[2, 2], DType::U32).unwrap();
    let len_t = Tensor::zeros(gpu, &[1], DType::U32).unwrap();
    let rank_t = Tensor::zeros(gpu, &[p], DType::U32).unwrap();
    let rope = Tensor::zeros(gpu, &[4, dh], DType::F32).unwrap();
    let out = Tensor::zeros(gpu, &[p, nh, dh], DType::F32).unwrap();
    let lse = Tensor::zeros(gpu, &[p, nh], DType::F32).unwrap();
    let att = |stride: usize| {
        attention::attention(
            k,
            &AttentionArgs {
                q: &q,
                ring: &ring,
                ring_layout: RingLayout {
                    slots: 2,
                    positions: p,
                    k_offset: 0,
                    v_offset: 32,
                },
                own: &ring,
                own_k_offset: slot(&table, 0, 0, stride, 2),
                own_v_offset: slot(&table, 0, 32, stride, 2),
                view: &view_t,
                view_len: &len_t,
                view_capacity: 2,
                own_rank: &rank_t,
                rope: &rope,
                heads: nh,
                kv_heads: 1,
                head_dim: dh,
                state_first: false,
                out: &out,
                lse: &lse,
                scores: None,
            },
        )
    };
    assert!(att(16).is_ok());
    assert!(matches!(att(6), Err(Error::Shape { .. })));
    // Split tensors: a slot offset into a tensor of several buffers, or a
    // table of several buffers, is refused (the fixed path into a split Y
    // already was).
    let small = gpu.clone().with_max_binding_size(256);
    let ks = Kernels::new(&small).unwrap();
    let split_y = Tensor::zeros(&small, &[3 * m * n + 64, 1], DType::F32).unwrap();
    assert!(split_y.parts().len() > 1);
    let xs = Tensor::zeros(&small, &[m, kd], DType::F32).unwrap();
    let ws = Tensor::weight(&small, [n, kd], DType::F32, &vec![0.0; n * kd]).unwrap();
    let ts = Tensor::zeros(&small, &[2], DType::U32).unwrap();
    let split_table = Tensor::zeros(&small, &[100, 1], DType::U32).unwrap();
    assert!(split_table.parts().len() > 1);
    let src = Tensor::zeros(&small, &[16], DType::F32).unwrap();
    let r = elementwise::copy_at(&ks, &src, 0.into(), &split_y, slot(&ts, 0, 0, 8, 2), 8);
    assert!(r.is_err(), "a slot offset into a split tensor");
    let ys = Tensor::zeros(&small, &[3 * m * n], DType::F32).unwrap();
    let r = gemm::gemm_into(
        &ks,
        &xs,
        &ws,
        None,
        Epilogue::None,
        OutSlice {
            tensor: &ys,
            offset: slot(&split_table, 0, 0, m * n, 3),
            stride: n,
        },
    );
    assert!(
        matches!(r, Err(Error::TooLarge { .. })),
        "a split slot table"
    );
}
