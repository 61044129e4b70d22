//! Embedding gather at the `pi05` shape: the 200 instruction slots from
//! Gemma's [257152, 2048] bf16 token table (1 GiB, nine parts at a 128 MiB
//! binding limit), scaled by sqrt(2048). `D2VLA_EMBED_VOCAB` shrinks the
//! vocabulary where uploading 1 GiB is too slow; the width stays 2048.
//! Bytes counted: the gathered rows read (bf16) and written (f32), the ids.

mod common;

use common::{bench, Cost};
use d2vla::kernels::embed::{embed, upload_ids};
use d2vla::kernels::{run, DType, RowPadding, Tensor};

fn main() {
    let mut c = common::criterion();
    let vocab: usize = std::env::var("D2VLA_EMBED_VOCAB")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(257152);
    let (width, n) = (2048, 200);
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let values: Vec<f32> = (0..vocab * width)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 13.0)
            .collect();
        let table = Tensor::upload(
            gpu,
            &[vocab, width],
            DType::BF16,
            RowPadding::Dense,
            &values,
        )
        .unwrap();
        drop(values);
        let ids: Vec<u32> = (0..n).map(|i| ((i * 7919 + 13) % vocab) as u32).collect();
        let ids = upload_ids(gpu, &ids, vocab).unwrap();
        let out = Tensor::zeros(gpu, &[968, width], DType::F32).unwrap();
        let d = embed(&k, &ids, &table, (width as f32).sqrt(), &out, 768).unwrap();
        let refs: Vec<_> = d.iter().collect();
        let cost = Cost {
            flops: (n * width) as f64,
            bytes: (n * width * (2 + 4) + 4 * n) as f64,
        };
        // The table's upload is copied at the first submission: keep it out
        // of the timing.
        run(gpu, &refs).unwrap();
        let id = format!(
            "embed/{name}/bf16/{n}_of_{vocab}x{width}/{}_parts",
            table.parts().len()
        );
        bench(&mut c, &id, cost, || run(gpu, &refs).unwrap());
    }
    c.final_summary();
}
