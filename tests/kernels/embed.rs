//! Embedding gather against its f64 reference on every backend: f32 and
//! bf16 tables (odd and even widths, padded rows), tables split into three
//! or more parts, ids on part boundaries, writing at a row offset, ids
//! outside the vocabulary (rejected on the host; zero rows and no stray
//! reads on the GPU), and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::embed::{self, check_ids, embed_reference, upload_ids};
use d2vla::kernels::tensor::round_bf16;
use d2vla::kernels::{run, DType, Error, Gpu, Kernels, RowPadding, Tensor};

// One f32 multiplication of a stored value by the scale: half an ulp.
const RTOL: f64 = 6.0e-8;

/// Random table values, rounded to bf16 when the table is bf16 (the
/// reference computes with what the GPU holds).
fn table_values(rng: &mut Rng, n: usize, dtype: DType) -> Vec<f32> {
    let mut t = rng.vec(n, 1.0);
    if dtype == DType::BF16 {
        t.iter_mut().for_each(|v| *v = round_bf16(*v));
    }
    t
}

/// Gathers `ids` from `table` into rows `out_row..` of an out of `out_rows`
/// rows prefilled with a sentinel, and checks every row of it. The out is
/// allocated on `out_gpu` (the same device as `k`'s, without the lowered
/// binding limit, so that it stays one buffer).
#[allow(clippy::too_many_arguments)]
fn check(
    k: &Kernels,
    out_gpu: &Gpu,
    what: &str,
    table: &Tensor,
    values: &[f32],
    ids: &Tensor,
    id_values: &[u32],
    out_row: usize,
    out_rows: usize,
) {
    let gpu = k.gpu();
    let width = table.shape()[1];
    let scale = (width as f32).sqrt();
    let sentinel = -7.25f32;
    let out = Tensor::from_f32(
        out_gpu,
        &[out_rows, width],
        &vec![sentinel; out_rows * width],
    )
    .unwrap();
    let d = embed::embed(k, ids, table, scale, &out, out_row).unwrap();
    assert_eq!(
        d.len(),
        table.parts().len(),
        "{what}: one dispatch per part"
    );
    // Each part's dispatch must write only its own tokens: run them last
    // part first, so a part writing rows it does not own is not hidden by
    // the owner overwriting them afterwards.
    run(gpu, &d.iter().rev().collect::<Vec<_>>()).unwrap();
    let got = out.to_vec(gpu).unwrap();
    let mut want = vec![sentinel as f64; out_rows * width];
    let rows = embed_reference(id_values, values, width, scale);
    want[out_row * width..(out_row + id_values.len()) * width].copy_from_slice(&rows);
    assert_close(what, &got, &want, 0.0, RTOL);
}

#[test]
fn embed_matches_reference_single_part() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(vocab, width, dtype, padding)) in [
            (50, 29, DType::F32, RowPadding::Dense),
            (50, 29, DType::BF16, RowPadding::Dense),
            (64, 64, DType::BF16, RowPadding::Dense),
            (33, 1, DType::BF16, RowPadding::Dense),
            (40, 13, DType::BF16, RowPadding::Vec4),
            (40, 13, DType::F32, RowPadding::Vec4),
        ]
        .iter()
        .enumerate()
        {
            let mut rng = Rng::new(1 + i as u64);
            let values = table_values(&mut rng, vocab * width, dtype);
            let table = Tensor::upload(gpu, &[vocab, width], dtype, padding, &values).unwrap();
            assert_eq!(table.parts().len(), 1);
            // Odd count, repeats, first and last rows.
            let mut ids: Vec<u32> = (0..37).map(|_| rng.below(vocab) as u32).collect();
            ids[0] = 0;
            ids[1] = vocab as u32 - 1;
            ids[2] = ids[3];
            let idt = upload_ids(gpu, &ids, vocab).unwrap();
            let what = format!("{} embed [{vocab}, {width}] {dtype} {padding:?}", b.name);
            check(k, gpu, &what, &table, &values, &idt, &ids, 0, ids.len());
            // Into rows 5.. of a larger out; the rest must keep the sentinel.
            check(
                k,
                gpu,
                &format!("{what} at row 5"),
                &table,
                &values,
                &idt,
                &ids,
                5,
                ids.len() + 9,
            );
        }
    }
}

#[test]
fn embed_over_a_table_split_into_parts() {
    for b in backends() {
        // A 4 KiB binding limit splits these tables into ≥ 3 parts.
        let small = b.gpu().clone().with_max_binding_size(4096);
        let k = Kernels::new(&small).unwrap();
        for (vocab, width, dtype) in [
            (100, 29, DType::F32),
            (200, 29, DType::BF16),
            (150, 40, DType::BF16),
        ] {
            let mut rng = Rng::new(vocab as u64 + width as u64);
            let values = table_values(&mut rng, vocab * width, dtype);
            let table =
                Tensor::upload(&small, &[vocab, width], dtype, RowPadding::Dense, &values).unwrap();
            let parts = table.parts();
            assert!(
                parts.len() >= 3,
                "{vocab}x{width} {dtype}: only {} parts",
                parts.len()
            );
            // Every part's first and last row, then random ids.
            let mut ids: Vec<u32> = parts
                .iter()
                .flat_map(|p| [p.rows.start as u32, p.rows.end as u32 - 1])
                .collect();
            ids.extend((0..41).map(|_| rng.below(vocab) as u32));
            let idt = upload_ids(&small, &ids, vocab).unwrap();
            let what = format!(
                "{} embed [{vocab}, {width}] {dtype} in {} parts",
                b.name,
                parts.len()
            );
            check(
                &k,
                b.gpu(),
                &what,
                &table,
                &values,
                &idt,
                &ids,
                3,
                ids.len() + 4,
            );
        }
    }
}

#[test]
fn ids_outside_the_vocabulary() {
    let vocab = 100;
    // The host check names the offending id.
    let err = check_ids(&[3, 99, 100, 7], vocab).unwrap_err();
    assert!(
        matches!(&err, Error::Invalid { detail, .. } if detail.contains("100") && detail.contains("position 2")),
        "{err}"
    );
    assert!(check_ids(&[0, 99], vocab).is_ok());
    for b in backends() {
        let gpu = b.gpu();
        assert!(matches!(
            upload_ids(gpu, &[5, u32::MAX], vocab),
            Err(Error::Invalid { .. })
        ));
        let idt = upload_ids(gpu, &[1, 2], vocab).unwrap();
        assert!(embed::write_ids(gpu, &idt, &[1, 100], vocab).is_err());
        assert_eq!(
            idt.to_vec_u32(gpu).unwrap(),
            vec![1, 2],
            "a rejected write must leave the ids"
        );

        // Ids that bypass the check (raw upload): their rows come out zero,
        // the others are right, and nothing outside any part is read.
        let small = gpu.clone().with_max_binding_size(4096);
        let k = Kernels::new(&small).unwrap();
        for dtype in [DType::F32, DType::BF16] {
            let width = 29;
            let mut rng = Rng::new(5);
            let values = table_values(&mut rng, vocab * width, dtype);
            let table =
                Tensor::upload(&small, &[vocab, width], dtype, RowPadding::Dense, &values).unwrap();
            assert!(table.parts().len() >= 2);
            let ids = [7u32, 100, 99, 250, u32::MAX, 0, 64];
            let idt = Tensor::from_u32(&small, &[ids.len()], &ids).unwrap();
            check(
                &k,
                gpu,
                &format!("{} embed with bad ids {dtype}", b.name),
                &table,
                &values,
                &idt,
                &ids,
                0,
                ids.len(),
            );
        }
    }
}

#[test]
fn embed_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let table = Tensor::from_f32(gpu, &[10, 8], &[0.0; 80]).unwrap();
    let table_u32 = Tensor::from_u32(gpu, &[10, 8], &[0; 80]).unwrap();
    let ids = upload_ids(gpu, &[1, 2, 3], 10).unwrap();
    let ids_f32 = Tensor::from_f32(gpu, &[3], &[1.0; 3]).unwrap();
    let out = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let out_narrow = Tensor::zeros(gpu, &[4, 7], DType::F32).unwrap();
    assert!(matches!(
        embed::embed(k, &ids, &table_u32, 1.0, &out, 0),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        embed::embed(k, &ids_f32, &table, 1.0, &out, 0),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        embed::embed(k, &ids, &table, 1.0, &out_narrow, 0),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        embed::embed(k, &ids, &table, 1.0, &out, 2),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        embed::embed(k, &ids, &table, f32::NAN, &out, 0),
        Err(Error::Invalid { .. })
    ));
    assert!(embed::embed(k, &ids, &table, 1.0, &out, 1).is_ok());
}
