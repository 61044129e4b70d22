//! Attention over a read view at the pi05 sizes (one layer: nh 8, nkv 1,
//! dh 256, P = 968, three historical blocks), at retention ratios 1.0 and
//! 0.7: the prefill (968 queries) and one expert velocity (26 queries), each
//! alone and with the ā statistics pass. The history part of the keys
//! shrinks with the ratio; so should the time.

mod common;

use common::{bench, Cost};
use d2vla::kernels::attention::{self, AttentionArgs, RingLayout};
use d2vla::kernels::{run, DType, Tensor};

const NH: usize = 8;
const DH: usize = 256;
const P: usize = 968;
const VISUAL: usize = 768;

/// Three historical blocks at `ratio` (visual tokens kept by a fixed stride
/// pattern, all 200 instruction slots), plus for the expert the current block.
fn view(ratio: f64, with_current: bool) -> Vec<u32> {
    let keep = (ratio * VISUAL as f64 - 1e-9).ceil() as usize;
    let mut v = Vec::new();
    for slot in [1u32, 2, 3] {
        let mut toks: Vec<u32> = (0..VISUAL as u32)
            .filter(|t| (*t as usize * keep) % VISUAL < keep)
            .collect();
        toks.truncate(keep);
        toks.extend(VISUAL as u32..P as u32);
        v.extend(toks.iter().flat_map(|&t| [slot, t]));
    }
    if with_current {
        v.extend((0..P as u32).flat_map(|t| [0, t]));
    }
    v
}

/// `D2VLA_BENCH_QUICK=n`: instead of criterion, time `n` calls of each case
/// whose id contains every non-flag argument (criterion's sampling would take
/// minutes per case at the prefill size), and print each time.
fn quick(id: &str, cost: Cost, f: &mut dyn FnMut()) {
    let n: usize = std::env::var("D2VLA_BENCH_QUICK")
        .unwrap()
        .parse()
        .expect("D2VLA_BENCH_QUICK: a count");
    let filters: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    if !filters.iter().all(|w| id.contains(w.as_str())) {
        return;
    }
    f(); // pipeline build, first-touch
    let mut times = Vec::new();
    for _ in 0..n {
        let t = std::time::Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64());
    }
    let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let list: Vec<String> = times.iter().map(|t| format!("{:.1}", t * 1e3)).collect();
    println!(
        "{id}: best {:.1} ms, {:.1} GFLOP/s (ms: {})",
        best * 1e3,
        cost.flops / best / 1e9,
        list.join(" ")
    );
}

fn main() {
    let quick_mode = std::env::var_os("D2VLA_BENCH_QUICK").is_some();
    let mut c = common::criterion();
    for (name, k) in common::backends() {
        let gpu = k.gpu();
        let ring_len = 4 * P * DH;
        let ring = Tensor::from_f32(gpu, &[2 * ring_len], &vec![0.01; 2 * ring_len]).unwrap();
        for (call, nq, state_first) in [("prefill", P, false), ("expert", 26, true)] {
            let q = Tensor::from_f32(gpu, &[nq, NH, DH], &vec![0.02; nq * NH * DH]).unwrap();
            let own = Tensor::from_f32(gpu, &[2 * nq * DH], &vec![0.03; 2 * nq * DH]).unwrap();
            let rank =
                Tensor::from_u32(gpu, &[nq], &attention::own_ranks(&vec![true; nq])).unwrap();
            let out = Tensor::zeros(gpu, &[nq, NH, DH], DType::F32).unwrap();
            let lse = Tensor::zeros(gpu, &[nq, NH], DType::F32).unwrap();
            let cap = 4 * P;
            let rope = Tensor::from_f32(
                gpu,
                &[cap + nq, DH],
                &attention::rope_table(10000.0, DH, cap + nq),
            )
            .unwrap();
            let a_sum = Tensor::zeros(gpu, &[cap + nq], DType::F32).unwrap();
            for ratio in [1.0, 0.7] {
                let mut pairs = view(ratio, call == "expert");
                let n_view = pairs.len() / 2;
                pairs.resize(2 * cap, 0);
                let view_t = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
                let len_t = Tensor::from_u32(gpu, &[1], &[n_view as u32]).unwrap();
                let args = AttentionArgs {
                    q: &q,
                    ring: &ring,
                    ring_layout: RingLayout {
                        slots: 4,
                        positions: P,
                        k_offset: 0,
                        v_offset: ring_len,
                    },
                    own: &own,
                    own_k_offset: 0.into(),
                    own_v_offset: (nq * DH).into(),
                    view: &view_t,
                    view_len: &len_t,
                    view_capacity: cap,
                    own_rank: &rank,
                    rope: &rope,
                    heads: NH,
                    kv_heads: 1,
                    head_dim: DH,
                    state_first,
                    out: &out,
                    lse: &lse,
                };
                let keys = n_view + nq;
                let main = attention::attention(&k, &args).unwrap();
                let stats = attention::attention_stats(&k, &args, &a_sum, 0).unwrap();
                // Bytes: each K/V row is read once per tile of 8 query rows.
                let reads = (keys * 2 * DH * 4) as f64 * (nq * NH).div_ceil(8) as f64;
                let cost = Cost {
                    flops: attention::flops(nq, NH, DH, keys),
                    bytes: reads,
                };
                let cost2 = Cost {
                    flops: cost.flops * 1.5,
                    bytes: cost.bytes * 1.5,
                };
                let id = format!("attention/{name}/{call}/ratio{ratio}/keys{keys}");
                let id2 = format!("{id}+stats");
                if quick_mode {
                    quick(&id, cost, &mut || run(gpu, &[&main]).unwrap());
                    quick(&id2, cost2, &mut || run(gpu, &[&main, &stats]).unwrap());
                    continue;
                }
                bench(&mut c, &id, cost, || run(gpu, &[&main]).unwrap());
                bench(&mut c, &id2, cost2, || run(gpu, &[&main, &stats]).unwrap());
            }
        }
    }
    if !quick_mode {
        c.final_summary();
    }
}
