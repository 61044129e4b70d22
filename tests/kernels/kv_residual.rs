//! The fused gated KV residual against the unfused reference, on every
//! backend and GEMM version: invalid slots, offsets into a larger fast
//! memory, gates of 0 giving the anchor back exactly, and the pi05 size.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::gemm::KvResidual;
use d2vla::kernels::{kv_residual, run, DType, GemmVariant, Kernels, Tensor};

struct Case {
    p: usize,
    m_a: usize,
    kv: usize,
    dtype: DType,
    gate_k: f32,
    gate_v: f32,
}

/// Runs the fused kernel into a fast-memory tensor filled with a sentinel and
/// returns (K_ref, V_ref, the whole fast memory) plus the inputs' reference.
fn check(k: &Kernels, what: &str, c: &Case, seed: u64, sample_rows: Option<&[usize]>) {
    let gpu = k.gpu();
    let mut rng = Rng::new(seed);
    let hidden = rng.vec(c.p * c.m_a, 1.0);
    let mut w = rng.vec(2 * c.kv * c.m_a, 1.0 / (c.m_a as f32).sqrt());
    if c.dtype == DType::BF16 {
        w.iter_mut()
            .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
    }
    let bias = rng.vec(2 * c.kv, 0.5);
    let anchor_k = rng.vec(c.p * c.kv, 2.0);
    let anchor_v = rng.vec(c.p * c.kv, 2.0);
    // Every 5th slot invalid (a masked camera or padding looks the same here).
    let valid: Vec<bool> = (0..c.p).map(|s| s % 5 != 3).collect();

    // The anchor sits in a slow-memory tensor after 8 other values; the
    // refined block goes into a fast-memory tensor at offsets 12 and 12+block+4.
    let block = c.p * c.kv;
    let mut slow = vec![0.0f32; 8];
    slow.extend(&anchor_k);
    slow.extend(&anchor_v);
    let slow_t = Tensor::from_f32(gpu, &[slow.len()], &slow).unwrap();
    let fast_len = 12 + block + 4 + block + 7;
    let fast_t = Tensor::from_f32(gpu, &[fast_len], &vec![-7.0; fast_len]).unwrap();
    let valid_u: Vec<u32> = valid.iter().map(|&v| v as u32).collect();
    let valid_t = Tensor::from_u32(gpu, &[c.p], &valid_u).unwrap();
    let hidden_t = Tensor::from_f32(gpu, &[c.p, c.m_a], &hidden).unwrap();
    let w_t = Tensor::weight(gpu, [2 * c.kv, c.m_a], c.dtype, &w).unwrap();
    let b_t = Tensor::from_f32(gpu, &[2 * c.kv], &bias).unwrap();
    let (ko, vo) = (12, 12 + block + 4);
    let d = kv_residual::kv_residual(
        k,
        &hidden_t,
        &w_t,
        Some(&b_t),
        KvResidual {
            anchor: &slow_t,
            anchor_k_offset: 8.into(),
            anchor_v_offset: (8 + block).into(),
            valid: &valid_t,
            gate_k: c.gate_k,
            gate_v: c.gate_v,
            out_k_offset: ko.into(),
            out_v_offset: vo.into(),
        },
        &fast_t,
    )
    .unwrap();
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let fast = fast_t.to_vec(gpu).unwrap();
    let (got_k, got_v) = (&fast[ko..ko + block], &fast[vo..vo + block]);
    // Nothing outside the two regions was written.
    for (i, &v) in fast.iter().enumerate() {
        if !(ko..ko + block).contains(&i) && !(vo..vo + block).contains(&i) {
            assert_eq!(v, -7.0, "{what}: wrote outside the refined block at {i}");
        }
    }
    // Invalid slots and zero gates give the anchor back bit for bit.
    for (s, &slot_valid) in valid.iter().enumerate().take(c.p) {
        for n in 0..c.kv {
            let i = s * c.kv + n;
            if !slot_valid || c.gate_k == 0.0 {
                assert_eq!(
                    got_k[i].to_bits(),
                    anchor_k[i].to_bits(),
                    "{what}: K slot {s} not the anchor"
                );
            }
            if !slot_valid || c.gate_v == 0.0 {
                assert_eq!(
                    got_v[i].to_bits(),
                    anchor_v[i].to_bits(),
                    "{what}: V slot {s} not the anchor"
                );
            }
        }
    }
    let rows: Vec<usize> = sample_rows.map_or((0..c.p).collect(), |r| r.to_vec());
    let pick = |x: &[f32]| -> Vec<f32> {
        rows.iter()
            .flat_map(|&s| x[s * c.kv..(s + 1) * c.kv].to_vec())
            .collect()
    };
    let pick_ref = |x: &[f32]| -> Vec<f32> { pick(x) };
    let sub_valid: Vec<bool> = rows.iter().map(|&s| valid[s]).collect();
    let sub_hidden: Vec<f32> = rows
        .iter()
        .flat_map(|&s| hidden[s * c.m_a..(s + 1) * c.m_a].to_vec())
        .collect();
    let (want_k, want_v) = kv_residual::reference(
        &sub_hidden,
        &w,
        Some(&bias),
        &pick_ref(&anchor_k),
        &pick_ref(&anchor_v),
        &sub_valid,
        c.gate_k,
        c.gate_v,
    );
    // f32 accumulation over m_a terms of size ~1/sqrt(m_a), scaled by tanh(g) ≤ 1.
    let atol = 1e-5 * (c.m_a as f64).sqrt();
    assert_close(&format!("{what}: K_ref"), &pick(got_k), &want_k, atol, 1e-5);
    assert_close(&format!("{what}: V_ref"), &pick(got_v), &want_v, atol, 1e-5);
}

fn all_versions(k: &Kernels) -> Vec<Kernels> {
    [
        GemmVariant::Subgroup,
        GemmVariant::RegisterBlocked,
        GemmVariant::Tiled,
    ]
    .into_iter()
    .filter_map(|v| Kernels::new(k.gpu()).ok()?.with_gemm_variant(v).ok())
    .collect()
}

#[test]
fn fused_residual_matches_the_unfused_reference() {
    let atanh_01 = 0.1f32.atanh(); // the fresh adapter's gates
    for b in backends() {
        for k in all_versions(&b.kernels) {
            let what = format!("{} {:?}", b.name, k.gemm_variant());
            check(
                &k,
                &format!("{what} small f32"),
                &Case {
                    p: 37,
                    m_a: 48,
                    kv: 24,
                    dtype: DType::F32,
                    gate_k: atanh_01,
                    gate_v: -0.7,
                },
                1,
                None,
            );
            check(
                &k,
                &format!("{what} odd bf16"),
                &Case {
                    p: 22,
                    m_a: 33,
                    kv: 8,
                    dtype: DType::BF16,
                    gate_k: 1.3,
                    gate_v: 0.2,
                },
                2,
                None,
            );
            check(
                &k,
                &format!("{what} gates 0"),
                &Case {
                    p: 19,
                    m_a: 40,
                    kv: 16,
                    dtype: DType::F32,
                    gate_k: 0.0,
                    gate_v: 0.0,
                },
                3,
                None,
            );
        }
    }
}

#[test]
fn fused_residual_at_pi05_size() {
    for b in backends() {
        // P = 968 slots, m_a = 4096, kv = nkv·dh = 256; reference on sampled slots.
        let rows = [0usize, 1, 3, 8, 500, 767, 768, 966, 967];
        check(
            &b.kernels,
            &format!("{} pi05", b.name),
            &Case {
                p: 968,
                m_a: 4096,
                kv: 256,
                dtype: DType::BF16,
                gate_k: 0.1f32.atanh(),
                gate_v: 0.1f32.atanh(),
            },
            4,
            Some(&rows),
        );
    }
}
