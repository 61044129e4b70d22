//! GEMM against its CPU reference on every backend and every variant the
//! adapter can run.

use crate::common;

use common::{assert_close, backends, Backend, Rng};
use d2vla::kernels::gemm::quant::{quant_weight, QuantRows, Scheme};
use d2vla::kernels::gemm::{self, RefEpilogue};
use d2vla::kernels::{run, DType, Epilogue, GemmVariant, Gpu, Kernels, Tensor};

/// The variants this backend can run: always the register-blocked and tiled
/// ones, the subgroup one where subgroups are 8 wide.
fn variants(k: &Kernels) -> Vec<Kernels> {
    let gpu = k.gpu();
    [
        GemmVariant::Subgroup,
        GemmVariant::RegisterBlocked,
        GemmVariant::Tiled,
    ]
    .into_iter()
    .filter_map(|v| k.on_gpu(gpu).ok()?.with_gemm_variant(v).ok())
    .collect()
}

/// Every variant's kernels, on the backend's device as it is and with 4 KiB
/// storage bindings (so that a weight is split into parts).
fn both_bindings(b: &Backend) -> Vec<(Gpu, Kernels)> {
    let small = b.gpu().clone().with_max_binding_size(4096);
    [b.gpu().clone(), small]
        .into_iter()
        .flat_map(|gpu| {
            variants(&b.kernels)
                .into_iter()
                .map(move |k| (gpu.clone(), k.on_gpu(&gpu).unwrap()))
        })
        .collect()
}

#[derive(Clone, Copy, Debug)]
enum Epi {
    None,
    Gelu,
    Silu,
    Residual,
    Gated,
    GeGlu,
    /// Row 0 copied from the gate vector (the expert's state token).
    FirstRow,
}

#[derive(Clone, Copy)]
struct Case {
    m: usize,
    n: usize,
    k: usize,
    bias: bool,
    dtype: DType,
    epi: Epi,
}

/// Checks one GEMM against the reference; returns the parts of the W under
/// test and the dispatches the GEMM took.
fn check(kernels: &Kernels, backend: &str, c: &Case, seed: u64) -> (usize, usize) {
    let gpu = kernels.gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(c.m * c.k, 1.0);
    let (wt, w) = match Scheme::of(c.dtype) {
        Some((scheme, group)) => quantized(gpu, c.n, c.k, scheme, group, &mut rng),
        None => {
            let mut w = rng.vec(c.n * c.k, 1.0 / (c.k as f32).sqrt());
            if c.dtype == DType::BF16 {
                // The reference computes with the values the GPU holds.
                w.iter_mut()
                    .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
            }
            (Tensor::weight(gpu, [c.n, c.k], c.dtype, &w).unwrap(), w)
        }
    };
    let bias = c.bias.then(|| rng.vec(c.n, 0.5));
    let n_out = if matches!(c.epi, Epi::GeGlu) {
        c.n / 2
    } else {
        c.n
    };
    let y0 = rng.vec(c.m * n_out, 1.0);
    let gate = rng.vec(3 + c.n, 1.0); // one broadcast row at offset 3

    let xt = Tensor::from_f32(gpu, &[c.m, c.k], &x).unwrap();
    let bt = bias
        .as_ref()
        .map(|b| Tensor::from_f32(gpu, &[c.n], b).unwrap());
    let gt = Tensor::from_f32(gpu, &[gate.len()], &gate).unwrap();
    let yt = Tensor::from_f32(gpu, &[c.m, n_out], &y0).unwrap();
    let (epi, repi) = match c.epi {
        Epi::None => (Epilogue::None, RefEpilogue::None),
        Epi::Gelu => (Epilogue::GeluTanh, RefEpilogue::GeluTanh),
        Epi::Silu => (Epilogue::Silu, RefEpilogue::Silu),
        Epi::Residual => (Epilogue::Residual, RefEpilogue::Residual),
        Epi::Gated => (
            Epilogue::GatedResidual {
                gate: &gt,
                offset: 3,
                row_stride: 0,
            },
            RefEpilogue::GatedResidual {
                gate: &gate,
                offset: 3,
                row_stride: 0,
            },
        ),
        Epi::GeGlu => (Epilogue::GeGlu, RefEpilogue::GeGlu),
        Epi::FirstRow => (
            Epilogue::FirstRowFrom {
                row: &gt,
                offset: 3,
            },
            RefEpilogue::FirstRowFrom {
                row: &gate,
                offset: 3,
            },
        ),
    };
    let d = gemm::gemm(kernels, &xt, &wt, bt.as_ref(), epi, &yt).unwrap();
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    let got = yt.to_vec(gpu).unwrap();
    let mut want = y0.clone();
    gemm::reference(&x, &w, bias.as_deref(), c.m, c.n, c.k, repi, &mut want);
    let want: Vec<f64> = want.iter().map(|&v| v as f64).collect();
    // f32 accumulation over K terms of size ~1/sqrt(K): error grows like sqrt(K)·eps.
    let atol = 1e-5 * (c.k as f64).sqrt() + 1e-6;
    assert_close(
        &format!(
            "{backend} {:?} {}x{}x{} {} {:?} bias={}",
            kernels.gemm_variant(),
            c.m,
            c.n,
            c.k,
            c.dtype,
            c.epi,
            c.bias
        ),
        &got,
        &want,
        atol,
        1e-5,
    );
    (wt.parts().len(), d.len())
}

#[test]
fn gemm_matches_reference_on_odd_sizes_and_every_epilogue() {
    let cases = [
        Case {
            m: 1,
            n: 1,
            k: 1,
            bias: false,
            dtype: DType::BF16,
            epi: Epi::None,
        },
        Case {
            m: 13,
            n: 37,
            k: 29,
            bias: true,
            dtype: DType::F32,
            epi: Epi::None,
        },
        Case {
            m: 9,
            n: 130,
            k: 67,
            bias: true,
            dtype: DType::BF16,
            epi: Epi::Gelu,
        },
        Case {
            m: 33,
            n: 65,
            k: 16,
            bias: false,
            dtype: DType::F32,
            epi: Epi::Silu,
        },
        Case {
            m: 17,
            n: 129,
            k: 41,
            bias: true,
            dtype: DType::F32,
            epi: Epi::Residual,
        },
        Case {
            m: 7,
            n: 70,
            k: 33,
            bias: true,
            dtype: DType::F32,
            epi: Epi::Gated,
        },
        Case {
            m: 26,
            n: 70,
            k: 48,
            bias: true,
            dtype: DType::BF16,
            epi: Epi::GeGlu,
        },
        Case {
            m: 11,
            n: 70,
            k: 33,
            bias: true,
            dtype: DType::F32,
            epi: Epi::FirstRow,
        },
        Case {
            m: 41,
            n: 600,
            k: 64,
            bias: true,
            dtype: DType::F32,
            epi: Epi::FirstRow,
        },
    ];
    for b in backends() {
        let vs = variants(&b.kernels);
        eprintln!(
            "{}: variants {:?}",
            b.name,
            vs.iter().map(|k| k.gemm_variant()).collect::<Vec<_>>()
        );
        for k in vs {
            for (i, c) in cases.iter().enumerate() {
                check(&k, &b.name, c, 100 + i as u64);
            }
        }
    }
}

/// A GEMM writing into a slice of a larger tensor (row offset and stride, as
/// the prefill writes K into a ring slot): the slice gets the reference, every
/// other element keeps its value.
#[test]
fn gemm_into_a_slice_leaves_the_rest_untouched() {
    for b in backends() {
        for k in variants(&b.kernels) {
            let gpu = k.gpu();
            for (i, (epi, m, n, kd, offset, stride, dtype)) in [
                (Epi::None, 13, 37, 29, 5, 41, DType::F32),
                (Epi::Residual, 9, 20, 17, 64, 20, DType::F32),
                (Epi::GeGlu, 6, 34, 24, 3, 30, DType::BF16),
            ]
            .into_iter()
            .enumerate()
            {
                let mut rng = Rng::new(300 + i as u64);
                let x = rng.vec(m * kd, 1.0);
                let mut w = rng.vec(n * kd, 0.3);
                if dtype == DType::BF16 {
                    w.iter_mut()
                        .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
                }
                let bias = rng.vec(n, 0.5);
                let n_out = if matches!(epi, Epi::GeGlu) { n / 2 } else { n };
                let total = offset + (m - 1) * stride + n_out + 7;
                let y0 = rng.vec(total, 1.0);
                let xt = Tensor::from_f32(gpu, &[m, kd], &x).unwrap();
                let wt = Tensor::weight(gpu, [n, kd], dtype, &w).unwrap();
                let bt = Tensor::from_f32(gpu, &[n], &bias).unwrap();
                let yt = Tensor::from_f32(gpu, &[total], &y0).unwrap();
                let (e, re) = match epi {
                    Epi::None => (Epilogue::None, RefEpilogue::None),
                    Epi::Residual => (Epilogue::Residual, RefEpilogue::Residual),
                    _ => (Epilogue::GeGlu, RefEpilogue::GeGlu),
                };
                let out = gemm::OutSlice {
                    tensor: &yt,
                    offset: offset.into(),
                    stride,
                };
                let d = gemm::gemm_into(&k, &xt, &wt, Some(&bt), e, out).unwrap();
                run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                let got = yt.to_vec(gpu).unwrap();
                let mut want: Vec<f64> = y0.iter().map(|&v| v as f64).collect();
                for r in 0..m {
                    for j in 0..n_out {
                        let at = offset + r * stride + j;
                        want[at] = gemm::reference_entry(&x, &w, Some(&bias), kd, re, r, j, y0[at]);
                    }
                }
                assert_close(
                    &format!("{} {:?} slice {epi:?} {dtype}", b.name, k.gemm_variant()),
                    &got,
                    &want,
                    1e-4,
                    1e-5,
                );
                // A slice that does not fit is an error, not a write out of bounds.
                let bad = gemm::OutSlice {
                    tensor: &yt,
                    offset: (total - n_out + 1).into(),
                    stride,
                };
                assert!(gemm::gemm_into(&k, &xt, &wt, Some(&bt), Epilogue::None, bad).is_err());
            }
        }
    }
}

/// A first row that cannot cover Y's columns is a clear error, not a read
/// past its end.
#[test]
fn a_first_row_too_short_is_an_error() {
    for b in backends() {
        let gpu = b.gpu();
        let mut rng = Rng::new(77);
        let xt = Tensor::from_f32(gpu, &[3, 8], &rng.vec(24, 1.0)).unwrap();
        let wt = Tensor::weight(gpu, [5, 8], DType::F32, &rng.vec(40, 1.0)).unwrap();
        let yt = Tensor::zeros(gpu, &[3, 5], DType::F32).unwrap();
        let row = Tensor::from_f32(gpu, &[5], &rng.vec(5, 1.0)).unwrap();
        let short = Tensor::from_f32(gpu, &[4], &rng.vec(4, 1.0)).unwrap();
        let first = |row, offset| Epilogue::FirstRowFrom { row, offset };
        for (row, offset) in [(&short, 0), (&row, 1)] {
            let e = gemm::gemm(&b.kernels, &xt, &wt, None, first(row, offset), &yt).unwrap_err();
            assert!(e.to_string().contains("first row of"), "{}: {e}", b.name);
        }
        assert!(gemm::gemm(&b.kernels, &xt, &wt, None, first(&row, 0), &yt).is_ok());
    }
}

/// A joined Q|K|V projection with a split output (as the Gemma attentions
/// record it): Q columns into a slice of one tensor, K and V into blocks of
/// another at ring-slot offsets read per call, on odd sizes, with and
/// without bias and Q columns, f32 and bf16 W, and W split into parts. Each
/// destination gets the reference, bit for bit the plain GEMM's value, and
/// every other element keeps its value.
#[test]
fn gemm_split_sends_q_k_v_to_their_places() {
    use d2vla::kernels::{Offset, SlotOffset};
    for b in backends() {
        for (gpu, k) in both_bindings(b) {
            let variant = k.gemm_variant();
            for (i, (m, q_cols, kv, kd, bias, dtype)) in [
                (13, 40, 9, 29, true, DType::F32),
                (1, 0, 11, 21, false, DType::BF16),
            ]
            .into_iter()
            .enumerate()
            {
                let label = format!(
                    "{} {:?} split {m}x({q_cols}+2x{kv})x{kd} {dtype} bias={bias} bindings {}",
                    b.name,
                    variant,
                    gpu.max_binding_size()
                );
                let mut rng = Rng::new(700 + i as u64);
                let n = q_cols + 2 * kv;
                let x = rng.vec(m * kd, 1.0);
                let mut w = rng.vec(n * kd, 0.3);
                if dtype == DType::BF16 {
                    w.iter_mut()
                        .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
                }
                let bias = bias.then(|| rng.vec(n, 0.5));
                // Q: rows at offset 3, stride q_cols + 5; K/V: a ring of 3
                // slots of [m, kv] K then V, slot 2 named by the table.
                let (q_off, q_stride) = (3, q_cols + 5);
                let q_len = q_off + m * q_stride + 2;
                let slot_len = 2 * m * kv;
                let ring_len = 1 + 3 * slot_len;
                if gpu.max_binding_size() == 4096 && i != 0 {
                    continue; // 4 KiB bindings: the case whose W is split
                }
                let q0 = rng.vec(q_len, 1.0);
                let r0 = rng.vec(ring_len, 1.0);
                let xt = Tensor::from_f32(&gpu, &[m, kd], &x).unwrap();
                let wt = Tensor::weight(&gpu, [n, kd], dtype, &w).unwrap();
                let bt = bias
                    .as_ref()
                    .map(|b| Tensor::from_f32(&gpu, &[n], b).unwrap());
                let qt = Tensor::from_f32(&gpu, &[q_len], &q0).unwrap();
                let rt = Tensor::from_f32(&gpu, &[ring_len], &r0).unwrap();
                let table = Tensor::from_u32(&gpu, &[1], &[2]).unwrap();
                let at = |base: usize| {
                    Offset::Slot(SlotOffset {
                        table: &table,
                        word: 0,
                        stride: slot_len,
                        base,
                        slots: 3,
                    })
                };
                let out = gemm::SplitOut {
                    q: (q_cols > 0).then_some(gemm::OutSlice {
                        tensor: &qt,
                        offset: q_off.into(),
                        stride: q_stride,
                    }),
                    q_cols,
                    kv_tensor: &rt,
                    kv,
                    k_offset: at(1),
                    v_offset: at(1 + m * kv),
                };
                let d = gemm::gemm_split(&k, &xt, &wt, bt.as_ref(), out).unwrap();
                assert_eq!(
                    d.len(),
                    wt.parts().len(),
                    "{label}: one dispatch a part of W"
                );
                if i == 0 && gpu.max_binding_size() == 4096 {
                    assert!(wt.parts().len() > 1, "{label}: W was not split");
                }
                run(&gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                // The plain GEMM over the same operands, for the bits.
                let yt = Tensor::zeros(&gpu, &[m, n], DType::F32).unwrap();
                let dp = gemm::gemm(&k, &xt, &wt, bt.as_ref(), Epilogue::None, &yt).unwrap();
                run(&gpu, &dp.iter().collect::<Vec<_>>()).unwrap();
                let plain = yt.to_vec(&gpu).unwrap();
                let (got_q, got_r) = (qt.to_vec(&gpu).unwrap(), rt.to_vec(&gpu).unwrap());
                let mut want_q: Vec<f64> = q0.iter().map(|&v| v as f64).collect();
                let mut want_r: Vec<f64> = r0.iter().map(|&v| v as f64).collect();
                let (mut bits_q, mut bits_r) = (got_q.clone(), got_r.clone());
                let slot = 1 + 2 * slot_len;
                for r in 0..m {
                    for j in 0..n {
                        let a = gemm::reference_entry(
                            &x,
                            &w,
                            bias.as_deref(),
                            kd,
                            RefEpilogue::None,
                            r,
                            j,
                            0.0,
                        );
                        let (dst, at, bits) = if j < q_cols {
                            (&mut want_q, q_off + r * q_stride + j, &mut bits_q)
                        } else if j < q_cols + kv {
                            (&mut want_r, slot + r * kv + (j - q_cols), &mut bits_r)
                        } else {
                            (
                                &mut want_r,
                                slot + m * kv + r * kv + (j - q_cols - kv),
                                &mut bits_r,
                            )
                        };
                        dst[at] = a;
                        bits[at] = plain[r * n + j];
                    }
                }
                assert_close(&format!("{label}: Q"), &got_q, &want_q, 1e-4, 1e-5);
                assert_close(&format!("{label}: K/V"), &got_r, &want_r, 1e-4, 1e-5);
                assert_eq!(
                    got_q, bits_q,
                    "{label}: Q bits differ from the plain GEMM's"
                );
                assert_eq!(
                    got_r, bits_r,
                    "{label}: K/V bits differ from the plain GEMM's"
                );
            }
            // Column counts that do not add up, and a block that does not fit, are errors.
            let (xt, wt) = (
                Tensor::zeros(&gpu, &[4, 8], DType::F32).unwrap(),
                Tensor::weight(&gpu, [10, 8], DType::F32, &[0.0; 80]).unwrap(),
            );
            let (qt, rt) = (
                Tensor::zeros(&gpu, &[4, 6], DType::F32).unwrap(),
                Tensor::zeros(&gpu, &[15], DType::F32).unwrap(),
            );
            let split = |q_cols: usize, kv: usize| gemm::SplitOut {
                q: Some(gemm::OutSlice {
                    tensor: &qt,
                    offset: 0.into(),
                    stride: 6,
                }),
                q_cols,
                kv_tensor: &rt,
                kv,
                k_offset: 0.into(),
                v_offset: 8.into(),
            };
            assert!(
                gemm::gemm_split(&k, &xt, &wt, None, split(5, 3)).is_err(),
                "11 columns for 10 W rows"
            );
            assert!(
                gemm::gemm_split(&k, &xt, &wt, None, split(6, 2)).is_err(),
                "V block past the end"
            );
        }
    }
}

/// An RMSNorm fused into the GEMM (`gemm_normed`, `gemm_split_normed`)
/// against the reference norm-then-GEMM: every version, f32, bf16, int8 and int4 W,
/// odd sizes (a masked last K step, a partial tile, one row), rows whose
/// magnitudes differ by 10⁴ (each row has its own scale), the gain and the
/// bias table read at offsets, the epilogues the engine uses; the split
/// output's values are the plain normed GEMM's, bit for bit. A weight
/// split into parts (4 KiB bindings) normalizes every part by the whole row.
#[test]
fn a_fused_norm_matches_norm_then_gemm() {
    for b in backends() {
        for (gpu, k) in both_bindings(b) {
            let variant = k.gemm_variant();
            for (i, (m, n, kd, dtype, epi, with_bias)) in [
                (10, 48, 64, DType::F32, Epi::None, false),
                (11, 40, 67, DType::BF16, Epi::GeGlu, true),
                (1, 7, 5, DType::F32, Epi::Gated, true),
                (3, 34, 16, DType::BF16, Epi::Residual, false),
                // Quantized W (SPEC §11): the norm's gain and Σ X² per chunk of a load.
                (26, 48, 45, DType::Int8 { group: 16 }, Epi::None, false),
                (1, 40, 67, DType::Int4 { group: 32 }, Epi::GeGlu, true),
            ]
            .into_iter()
            .enumerate()
            {
                let label = format!(
                        "{} {variant:?} normed {m}x{n}x{kd} {dtype} {epi:?} bias={with_bias} bindings {}",
                        b.name,
                        gpu.max_binding_size()
                    );
                let mut rng = Rng::new(900 + i as u64);
                let mut x = rng.vec(m * kd, 1.0);
                for (r, row) in x.chunks_mut(kd).enumerate() {
                    let s = 10f32.powi(r as i32 % 5 - 2);
                    row.iter_mut().for_each(|v| *v *= s);
                }
                let (w, quant) = match Scheme::of(dtype) {
                    Some((scheme, group)) => {
                        let q = quant_rows(n, kd, scheme, group, &mut rng);
                        (q.dequantize(), Some(q))
                    }
                    None => {
                        let mut w = rng.vec(n * kd, 1.0 / (kd as f32).sqrt());
                        if dtype == DType::BF16 {
                            w.iter_mut()
                                .for_each(|v| *v = d2vla::kernels::tensor::round_bf16(*v));
                        }
                        (w, None)
                    }
                };
                let gain = rng.vec(3 + kd + 2, 0.5); // read from offset 3
                let table = rng.vec(5 + 2 * n, 0.5); // the bias row at offset 5 + n
                let n_out = if matches!(epi, Epi::GeGlu) { n / 2 } else { n };
                let y0 = rng.vec(m * n_out, 1.0);
                let gate = rng.vec(n, 1.0);
                if gpu.max_binding_size() == 4096 && i != 0 {
                    continue; // 4 KiB bindings: the case whose W is split
                }
                let wt = match &quant {
                    Some(q) => quant_weight(&gpu, q).unwrap(),
                    None => Tensor::weight(&gpu, [n, kd], dtype, &w).unwrap(),
                };
                let xt = Tensor::from_f32(&gpu, &[m, kd], &x).unwrap();
                let gt = Tensor::from_f32(&gpu, &[gain.len()], &gain).unwrap();
                let tt = Tensor::from_f32(&gpu, &[table.len()], &table).unwrap();
                let gate_t = Tensor::from_f32(&gpu, &[n], &gate).unwrap();
                let yt = Tensor::from_f32(&gpu, &[m, n_out], &y0).unwrap();
                let norm = gemm::RowNorm {
                    gain: &gt,
                    gain_offset: 3,
                    eps: 1e-6,
                    bias: with_bias.then_some((&tt, 5 + n)),
                };
                let (e, re) = match epi {
                    Epi::None => (Epilogue::None, RefEpilogue::None),
                    Epi::GeGlu => (Epilogue::GeGlu, RefEpilogue::GeGlu),
                    Epi::Residual => (Epilogue::Residual, RefEpilogue::Residual),
                    _ => (
                        Epilogue::GatedResidual {
                            gate: &gate_t,
                            offset: 0,
                            row_stride: 0,
                        },
                        RefEpilogue::GatedResidual {
                            gate: &gate,
                            offset: 0,
                            row_stride: 0,
                        },
                    ),
                };
                let out = gemm::OutSlice {
                    tensor: &yt,
                    offset: 0.into(),
                    stride: n_out,
                };
                let d = gemm::gemm_normed(&k, &xt, norm, &wt, e, out).unwrap();
                assert_eq!(d.len(), wt.parts().len(), "{label}: one dispatch a part");
                if i == 0 && gpu.max_binding_size() == 4096 {
                    assert!(wt.parts().len() > 1, "{label}: W was not split");
                }
                run(&gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                let got = yt.to_vec(&gpu).unwrap();
                let mut want = y0.clone();
                let rnorm = gemm::RefNorm {
                    gain: &gain[3..3 + kd],
                    eps: 1e-6,
                    bias: with_bias.then(|| &table[5 + n..5 + 2 * n]),
                };
                gemm::reference_normed(&x, rnorm, &w, m, n, kd, re, &mut want);
                let want: Vec<f64> = want.iter().map(|&v| v as f64).collect();
                let atol = 1e-5 * (kd as f64).sqrt() + 1e-6;
                assert_close(&label, &got, &want, atol, 1e-5);

                // The split output: Q | K | V of the same values.
                if matches!(epi, Epi::None) && n % 2 == 0 {
                    let (q_cols, kv) = (n - 2 * (n / 4), n / 4);
                    let qt = Tensor::zeros(&gpu, &[m, q_cols], DType::F32).unwrap();
                    let rt = Tensor::zeros(&gpu, &[2 * m * kv], DType::F32).unwrap();
                    let split = gemm::SplitOut {
                        q: Some(gemm::OutSlice {
                            tensor: &qt,
                            offset: 0.into(),
                            stride: q_cols,
                        }),
                        q_cols,
                        kv_tensor: &rt,
                        kv,
                        k_offset: 0.into(),
                        v_offset: (m * kv).into(),
                    };
                    let d = gemm::gemm_split_normed(&k, &xt, norm, &wt, split).unwrap();
                    run(&gpu, &d.iter().collect::<Vec<_>>()).unwrap();
                    let (q, r) = (qt.to_vec(&gpu).unwrap(), rt.to_vec(&gpu).unwrap());
                    for row in 0..m {
                        for j in 0..n {
                            let v = if j < q_cols {
                                q[row * q_cols + j]
                            } else if j < q_cols + kv {
                                r[row * kv + j - q_cols]
                            } else {
                                r[m * kv + row * kv + j - q_cols - kv]
                            };
                            assert_eq!(
                                v.to_bits(),
                                got[row * n + j].to_bits(),
                                "{label}: split column {j} of row {row}"
                            );
                        }
                    }
                }
            }
            // A gain or bias table too short, a second bias, and a norm
            // with the KV residual are errors that name the problem.
            let xt = Tensor::zeros(&gpu, &[2, 8], DType::F32).unwrap();
            let wt = Tensor::weight(&gpu, [4, 8], DType::F32, &[0.0; 32]).unwrap();
            let yt = Tensor::zeros(&gpu, &[2, 4], DType::F32).unwrap();
            let short = Tensor::zeros(&gpu, &[7], DType::F32).unwrap();
            let ok = Tensor::zeros(&gpu, &[8], DType::F32).unwrap();
            let out = gemm::OutSlice {
                tensor: &yt,
                offset: 0.into(),
                stride: 4,
            };
            let norm = |gain, bias| gemm::RowNorm {
                gain,
                gain_offset: 0,
                eps: 1e-6,
                bias,
            };
            let err = |n| gemm::gemm_normed(&k, &xt, n, &wt, Epilogue::None, out).unwrap_err();
            assert!(err(norm(&short, None)).to_string().contains("gain"));
            assert!(err(norm(&ok, Some((&ok, 5)))).to_string().contains("bias"));
            let mut bad_eps = norm(&ok, None);
            bad_eps.eps = f32::NAN;
            assert!(err(bad_eps).to_string().contains("eps"));
            assert!(gemm::gemm_normed(&k, &xt, norm(&ok, None), &wt, Epilogue::None, out).is_ok());
        }
    }
}

/// A fused norm with the KV residual epilogue (which binds the norm's gain
/// slot as validity) is refused with an error that names it.
#[test]
fn a_fused_norm_refuses_the_kv_residual() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        let xt = Tensor::zeros(gpu, &[2, 8], DType::F32).unwrap();
        let wt = Tensor::weight(gpu, [8, 8], DType::F32, &[0.0; 64]).unwrap();
        let yt = Tensor::zeros(gpu, &[64], DType::F32).unwrap();
        let gain = Tensor::zeros(gpu, &[8], DType::F32).unwrap();
        let valid = Tensor::from_u32(gpu, &[2], &[1, 1]).unwrap();
        let r = gemm::KvResidual {
            anchor: &yt,
            anchor_k_offset: 0.into(),
            anchor_v_offset: 8.into(),
            valid: &valid,
            gate_k: 0.5,
            gate_v: 0.5,
            out_k_offset: 16.into(),
            out_v_offset: 24.into(),
        };
        let norm = gemm::RowNorm {
            gain: &gain,
            gain_offset: 0,
            eps: 1e-6,
            bias: None,
        };
        let out = gemm::OutSlice {
            tensor: &yt,
            offset: 0.into(),
            stride: 8,
        };
        let e = gemm::gemm_normed(k, &xt, norm, &wt, Epilogue::KvResidual(r), out).unwrap_err();
        assert!(e.to_string().contains("fused norm"), "{}: {e}", b.name);
    }
}

/// A weight larger than the storage-binding limit is split into parts and the
/// GEMM dispatches once per part; forced here with a 4 KiB limit (X and Y
/// are kept small enough to stay whole).
#[test]
fn gemm_with_weight_split_across_binding_limit() {
    for b in backends() {
        let gpu = b.gpu().clone().with_max_binding_size(4096);
        for k in variants(&b.kernels) {
            let k = k.on_gpu(&gpu).unwrap();
            for (i, c) in [
                Case {
                    m: 3,
                    n: 301,
                    k: 41,
                    bias: true,
                    dtype: DType::F32,
                    epi: Epi::None,
                },
                Case {
                    m: 4,
                    n: 402,
                    k: 72,
                    bias: true,
                    dtype: DType::BF16,
                    epi: Epi::GeGlu,
                },
                Case {
                    m: 3,
                    n: 333,
                    k: 33,
                    bias: true,
                    dtype: DType::F32,
                    epi: Epi::Gated,
                },
            ]
            .iter()
            .enumerate()
            {
                let (parts, dispatches) = check(
                    &k,
                    &format!("{} (4 KiB bindings)", b.name),
                    c,
                    200 + i as u64,
                );
                // The weight under test itself was split, one dispatch a part.
                assert!(parts >= 3, "{}: W was not split ({parts} parts)", b.name);
                assert_eq!(dispatches, parts, "{}: dispatches per part of W", b.name);
            }
        }
    }
}

/// Tensors round-trip through split storage in f32 and bf16, odd row lengths included.
#[test]
fn tensors_round_trip_through_split_storage() {
    for b in backends() {
        let gpu = b.gpu().clone().with_max_binding_size(256);
        let mut rng = Rng::new(7);
        for (shape, dtype) in [
            (vec![37usize, 13usize], DType::F32),
            (vec![41, 7], DType::BF16),
            (vec![5], DType::F32),
        ] {
            let n: usize = shape.iter().product();
            let data = rng.vec(n, 3.0);
            let t = Tensor::upload(
                &gpu,
                &shape,
                dtype,
                d2vla::kernels::RowPadding::Dense,
                &data,
            )
            .unwrap();
            if shape.len() > 1 {
                assert!(t.parts().len() > 1, "{}: {shape:?} not split", b.name);
            }
            let back = t.to_vec(&gpu).unwrap();
            let want: Vec<f32> = match dtype {
                DType::BF16 => data
                    .iter()
                    .map(|&v| d2vla::kernels::tensor::round_bf16(v))
                    .collect(),
                _ => data.clone(),
            };
            assert_eq!(back, want, "{}: {shape:?} {dtype}", b.name);
        }
        // A row larger than the limit cannot be split: a clear error, not a panic.
        let err = Tensor::from_f32(&gpu, &[2, 100], &vec![0.0; 200]).unwrap_err();
        assert!(
            matches!(err, d2vla::kernels::Error::TooLarge { .. }),
            "{err}"
        );
    }
}

/// Weight parts of 512 rows or more take the wide lane blocks: eight W rows
/// a lane in the subgroup version (`gemm_sg8`, four below: `gemm_sg4`) and,
/// for f32 weights, 16 × 16 outputs a lane in the register-blocked one
/// (`gemm_rb16`, else 8 × 8: `gemm_rb`). Here only the 600-row case of
/// the first test reaches them (the `pi05` shapes are checked against the
/// reference by `benches/gemm.rs` before it times them). Run every other
/// test of this file again with the wide blocks for every part (through
/// `Kernels::with_choice`): odd sizes, every epilogue, the norms, the split,
/// bf16. `gemm=sg8` on the backends whose rule runs the subgroup GEMM
/// (lavapipe) and `gemm=rb16` on the others (llvmpipe through GL, where the
/// register-blocked one is the rule), so each backend compiles one wide
/// version; a backend alone runs both (`gemm=rb16,gemm=sg8` where it has
/// subgroups, else `gemm=sg8,gemm=rb16`: the last entry is the version).
/// `test` again with the wide lane blocks forced for every weight part:
/// `sg8` on the backends with 8-lane subgroups, `rb16` on the others (on
/// every backend when none lacks subgroups, so that rb16 always runs; sg8
/// where none has them runs rb16 too). One `#[test]` per pair, below, so
/// that they spread over both backends.
fn wide(version: &str, name: &str, test: fn()) {
    let sg = |b: &Backend| b.kernels.gemm_variant() == GemmVariant::Subgroup;
    let all = common::peek();
    let (any_sg, any_other) = (all.iter().any(sg), all.iter().any(|b| !sg(b)));
    let tests = [(name, test)];
    match (version, any_sg, any_other) {
        ("sg8", true, _) => common::with_choice("gemm=sg8", sg, &tests),
        (_, _, true) => common::with_choice("gemm=rb16", |b| !sg(b), &tests),
        _ => common::with_choice("gemm=rb16", |_| true, &tests),
    }
}

/// The tests [`wide`] runs again, each a `#[test]` per version
/// (`gemm::wide_sg8::…`, `gemm::wide_rb16::…`).
macro_rules! wide_tests {
    ($($version:ident),+: $names:tt) => {
        $(wide_tests!(@one $version $names);)+
    };
    (@one $version:ident [$($name:ident),* $(,)?]) => {
        mod $version {
            $(
                #[test]
                fn $name() {
                    let version = stringify!($version).trim_start_matches("wide_");
                    super::wide(version, stringify!($name), super::$name);
                }
            )*
        }
    };
}

wide_tests!(wide_sg8, wide_rb16: [
    gemm_matches_reference_on_odd_sizes_and_every_epilogue,
    gemm_into_a_slice_leaves_the_rest_untouched,
    a_first_row_too_short_is_an_error,
    gemm_split_sends_q_k_v_to_their_places,
    a_fused_norm_matches_norm_then_gemm,
    a_fused_norm_refuses_the_kv_residual,
    gemm_with_weight_split_across_binding_limit,
]);

/// A quantized weight `[n, k]` of random values with the edges in it: each
/// row holds the scheme's extremes (−127 and 127, or −8 and 7), row 0's
/// second group has scale 0 (its values must not count); the values it
/// stands for, `q · scale`, for the reference.
fn quantized(
    gpu: &Gpu,
    n: usize,
    k: usize,
    scheme: Scheme,
    group: u32,
    rng: &mut Rng,
) -> (Tensor, Vec<f32>) {
    let w = quant_rows(n, k, scheme, group, rng);
    (quant_weight(gpu, &w).unwrap(), w.dequantize())
}

/// The values of [`quantized`]'s weight.
fn quant_rows(n: usize, k: usize, scheme: Scheme, group: u32, rng: &mut Rng) -> QuantRows {
    let (lo, hi) = scheme.q_range();
    let span = (hi as i32 - lo as i32 + 1) as usize;
    let mut q: Vec<i8> = (0..n * k)
        .map(|_| (lo as i32 + rng.below(span) as i32) as i8)
        .collect();
    for r in 0..n {
        q[r * k] = lo;
        q[r * k + k - 1] = hi;
    }
    let groups = k.div_ceil(group as usize);
    let base = 1.0 / (scheme.qmax() * (k as f32).sqrt());
    let mut scales: Vec<f32> = (0..n * groups)
        .map(|_| base * (1.0 + 0.5 * rng.uniform()))
        .collect();
    if groups > 1 {
        scales[1] = 0.0;
    }
    QuantRows {
        rows: n,
        k,
        scheme,
        group,
        q,
        scales,
    }
}

/// Every GEMM version with int8 and int4 weights (SPEC §11) against the
/// reference over the dequantized values: odd K (a last group shorter than
/// G, an odd K for int4's two a byte), a K of whole loads, odd N, M of 1 and
/// of the expert's 26–51 rows, the extremes, a group of scale 0, every
/// epilogue once across the versions; and each version's first case again
/// with 4 KiB bindings, W split into parts (each row carries its scales).
#[test]
fn quantized_gemm_matches_reference_in_every_version() {
    let i8g = |group| DType::Int8 { group };
    let i4g = |group| DType::Int4 { group };
    let case = |m, n, k, bias, dtype, epi| Case {
        m,
        n,
        k,
        bias,
        dtype,
        epi,
    };
    let versions = [
        (
            "sg4",
            [
                case(26, 101, 45, true, i8g(16), Epi::None),
                case(1, 37, 45, false, i4g(32), Epi::Gelu),
            ],
        ),
        (
            "sg8",
            [
                case(51, 70, 45, true, i8g(16), Epi::GeGlu),
                case(33, 37, 64, true, i4g(32), Epi::Silu),
            ],
        ),
        (
            "rb8",
            [
                case(26, 101, 45, true, i8g(16), Epi::Residual),
                case(9, 37, 45, false, i4g(32), Epi::FirstRow),
            ],
        ),
        (
            "rb16",
            [
                case(33, 101, 45, true, i4g(32), Epi::Gated),
                case(1, 37, 64, false, i8g(32), Epi::None),
            ],
        ),
        (
            "tiled",
            [
                case(51, 70, 45, true, i8g(16), Epi::GeGlu),
                case(26, 37, 45, true, i4g(32), Epi::Residual),
            ],
        ),
    ];
    for b in backends() {
        let small = b.gpu().clone().with_max_binding_size(4096);
        for (name, cases) in &versions {
            let Ok(k) = b
                .kernels
                .on_gpu(b.gpu())
                .unwrap()
                .with_choice(&format!("gemm={name}"))
            else {
                eprintln!("{}: no {name}", b.name);
                continue;
            };
            for (i, c) in cases.iter().enumerate() {
                check(&k, &format!("{} {name}", b.name), c, 1100 + i as u64);
                // The first case of each version has a W over 4 KiB (on 3 rows,
                // so that X and Y stay whole).
                if i == 0 {
                    let few = Case { m: 3, ..*c };
                    let (parts, dispatches) = check(
                        &k.on_gpu(&small).unwrap(),
                        &format!("{} {name} 4 KiB bindings", b.name),
                        &few,
                        1100,
                    );
                    assert!(
                        parts > 1 && dispatches == parts,
                        "{name}: W in {parts} parts"
                    );
                }
            }
        }
    }
}

/// A quantized weight whose group the GEMM cannot load (not a multiple of
/// the values one load holds) or whose rows are not the quantized layout is
/// an error, not a wrong result.
#[test]
fn a_quantized_weight_the_gemm_cannot_read_is_an_error() {
    for b in backends() {
        let gpu = b.gpu();
        let xt = Tensor::zeros(gpu, &[2, 40], DType::F32).unwrap();
        let yt = Tensor::zeros(gpu, &[2, 3], DType::F32).unwrap();
        let bad = DType::Int4 { group: 16 };
        let words = vec![0u32; 3 * bad.words(40).next_multiple_of(4)];
        let wt = Tensor::weight_from_words(gpu, [3, 40], bad, &words).unwrap();
        let e = gemm::gemm(&b.kernels, &xt, &wt, None, Epilogue::None, &yt).unwrap_err();
        assert!(e.to_string().contains("group 16"), "{e}");
        let dense = Tensor::weight(gpu, [3, 40], DType::U32, &[0.0; 120]);
        assert!(dense.is_err(), "u32 is not a weight");
    }
}
