//! Attention over a read view, one layer, every version the adapter runs
//! (`sg`, `sg-split`, `sg-free`, `sg-lane`, `lane`, `portable`; see kernels/src/attention.rs), at three
//! model sizes:
//! - `pi05`: nh 8, nkv 1, dh 256, P = 968, three historical blocks at
//!   retention ratios 1.0 and 0.7; the prefill (968 queries) and one expert
//!   velocity (26 queries), each alone and with the ā statistics pass. The
//!   history part of the keys shrinks with the ratio; so should the time.
//! - `openpi-tiny`: openpi's own tiny π0.5 (`shared/bench/openpi-tiny.config.json`):
//!   nh 8, nkv 1, dh 16, P = 800, single-frame (no history): the prefill
//!   and one velocity of its 10 action tokens.
//! - `mid`: dh 64, nh 4, nkv 1, P = 400, two historical blocks.
//!
//! After each expert case, the input gradient (real-time chunking's
//! backward) in every dQ version the adapter and head dim take:
//! `attention/<backend>/backward-<version>/<size>/expert/keys<n>`.
//!
//! Case ids are `attention/<backend>/<version>/<size>/<call>/ratio<r>/keys<n>[+stats]`;
//! filter with words of the id. `D2VLA_BENCH_QUICK=n` times n calls each.

mod common;

use common::{bench, Cost};
use d2vla::kernels::attention::{self, AttentionArgs, RingLayout};
use d2vla::kernels::{run, DType, Kernels, Tensor};

/// One model size: heads, head dim, block length and its visual part, and
/// the historical blocks the view holds.
struct Size {
    name: &'static str,
    nh: usize,
    dh: usize,
    p: usize,
    visual: usize,
    history: usize,
    /// The expert's action tokens (plus the state token when `state_first`).
    expert_q: usize,
    state_first: bool,
}

const SIZES: [Size; 3] = [
    Size {
        name: "pi05",
        nh: 8,
        dh: 256,
        p: 968,
        visual: 768,
        history: 3,
        expert_q: 26,
        state_first: true,
    },
    Size {
        name: "openpi-tiny",
        nh: 8,
        dh: 16,
        p: 800,
        visual: 784,
        history: 0,
        expert_q: 10,
        state_first: false,
    },
    Size {
        name: "mid",
        nh: 4,
        dh: 64,
        p: 400,
        visual: 384,
        history: 2,
        expert_q: 26,
        state_first: true,
    },
];

/// `history` blocks at `ratio` (visual tokens kept by a fixed stride
/// pattern, every instruction slot), plus for the expert the current block.
fn view(z: &Size, ratio: f64, with_current: bool) -> Vec<u32> {
    let keep = (ratio * z.visual as f64 - 1e-9).ceil() as usize;
    let mut v = Vec::new();
    for slot in 1..=z.history as u32 {
        let mut toks: Vec<u32> = (0..z.visual as u32)
            .filter(|t| (*t as usize * keep) % z.visual < keep)
            .collect();
        toks.truncate(keep);
        toks.extend(z.visual as u32..z.p as u32);
        v.extend(toks.iter().flat_map(|&t| [slot, t]));
    }
    if with_current {
        v.extend((0..z.p as u32).flat_map(|t| [0, t]));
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

/// The input gradient of the expert's attention (real-time chunking's
/// backward, `attention::backward`) in every dQ version this adapter and
/// head dim take, beside the forward cases of the same run: its FLOPs are
/// 1.5× the forward's (scores, dO·V and the dQ sum per query and key; the
/// own tokens' dK and dV are a few keys).
fn backward(
    c: &mut criterion::Criterion,
    (name, k, z): (&str, &Kernels, &Size),
    args: &AttentionArgs<'_>,
    keys: usize,
    forward: Cost,
    quick_mode: bool,
) {
    use attention::backward::{attention_backward_with, AttentionGrads, DqVersion};
    let gpu = k.gpu();
    let (nq, nh, dh) = (args.q.shape()[0], z.nh, z.dh);
    let grad = |shape: &[usize]| Tensor::zeros(gpu, shape, DType::F32).unwrap();
    let dout = Tensor::from_f32(gpu, &[nq, nh, dh], &vec![0.01; nq * nh * dh]).unwrap();
    let (dq, dk, dv) = (grad(&[nq, nh, dh]), grad(&[nq, 1, dh]), grad(&[nq, 1, dh]));
    let grads = AttentionGrads {
        dout: &dout,
        dq: &dq,
        dk: &dk,
        dv: &dv,
    };
    let cost = Cost {
        flops: forward.flops * 1.5,
        bytes: forward.bytes,
    };
    for version in [DqVersion::SgLane, DqVersion::Lane, DqVersion::Row] {
        let Ok(d) = attention_backward_with(k, args, &grads, version) else {
            continue; // not on this adapter, or not at this head dim
        };
        let refs: Vec<_> = d.iter().collect();
        let id = format!(
            "attention/{name}/backward-{version:?}/{}/expert/keys{keys}",
            z.name
        );
        match quick_mode {
            true => quick(&id, cost, &mut || run(gpu, &refs).unwrap()),
            false => {
                bench(c, &id, cost, || run(gpu, &refs).unwrap());
            }
        }
    }
}

fn main() {
    let quick_mode = std::env::var_os("D2VLA_BENCH_QUICK").is_some();
    let mut c = common::criterion();
    for (name, base) in common::backends() {
        let gpu = base.gpu();
        let versions: Vec<(&str, Kernels)> = attention::ATTENTION_VARIANTS
            .into_iter()
            .filter(|v| v.check(gpu).is_ok())
            .map(|v| {
                let k = Kernels::new(gpu)
                    .unwrap()
                    .with_attention_variant(v)
                    .unwrap();
                (v.name(), k)
            })
            .collect();
        for z in &SIZES {
            let (nh, dh, p) = (z.nh, z.dh, z.p);
            let slots = z.history + 1;
            let ring_len = slots * p * dh;
            let ring = Tensor::from_f32(gpu, &[2 * ring_len], &vec![0.01; 2 * ring_len]).unwrap();
            let ratios: &[f64] = if z.history == 0 { &[1.0] } else { &[1.0, 0.7] };
            for (call, nq, state_first) in
                [("prefill", p, false), ("expert", z.expert_q, z.state_first)]
            {
                let q = Tensor::from_f32(gpu, &[nq, nh, dh], &vec![0.02; nq * nh * dh]).unwrap();
                let own = Tensor::from_f32(gpu, &[2 * nq * dh], &vec![0.03; 2 * nq * dh]).unwrap();
                let rank =
                    Tensor::from_u32(gpu, &[nq], &attention::own_ranks(&vec![true; nq])).unwrap();
                let out = Tensor::zeros(gpu, &[nq, nh, dh], DType::F32).unwrap();
                let lse = Tensor::zeros(gpu, &[nq, nh], DType::F32).unwrap();
                let cap = slots * p;
                let rope = Tensor::from_f32(
                    gpu,
                    &[cap + nq, dh],
                    &attention::rope_table(10000.0, dh, cap + nq),
                )
                .unwrap();
                let a_sum = Tensor::zeros(gpu, &[cap + nq], DType::F32).unwrap();
                for &ratio in ratios {
                    let mut pairs = view(z, ratio, call == "expert");
                    let n_view = pairs.len() / 2;
                    pairs.resize(2 * cap, 0);
                    let view_t = Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap();
                    let len_t = Tensor::from_u32(gpu, &[1], &[n_view as u32]).unwrap();
                    let args = AttentionArgs {
                        q: &q,
                        ring: &ring,
                        ring_layout: RingLayout {
                            slots,
                            positions: p,
                            k_offset: 0,
                            v_offset: ring_len,
                        },
                        own: &own,
                        own_k_offset: 0.into(),
                        own_v_offset: (nq * dh).into(),
                        view: &view_t,
                        view_len: &len_t,
                        // The engine sizes a view for its ratio: this one.
                        view_capacity: n_view,
                        own_rank: &rank,
                        rope: &rope,
                        heads: nh,
                        kv_heads: 1,
                        head_dim: dh,
                        state_first,
                        out: &out,
                        lse: &lse,
                        scores: None,
                    };
                    let keys = n_view + nq;
                    // Bytes: each K/V row is read once per tile of 16 query rows.
                    let reads = (keys * 2 * dh * 4) as f64 * (nq * nh).div_ceil(16) as f64;
                    let cost = Cost {
                        flops: attention::flops(nq, nh, dh, keys),
                        bytes: reads,
                    };
                    let cost2 = Cost {
                        flops: cost.flops * 1.5,
                        bytes: cost.bytes * 1.5,
                    };
                    for (version, k) in &versions {
                        let main = attention::attention(k, &args).unwrap();
                        let stats = attention::attention_stats(k, &args, &a_sum, 0).unwrap();
                        let id = format!(
                            "attention/{name}/{version}/{}/{call}/ratio{ratio}/keys{keys}",
                            z.name
                        );
                        let id2 = format!("{id}+stats");
                        // Where this version stores its scores: the pair that
                        // reads them back instead of computing them again.
                        let scores = attention::score_layout(k, nq, nh, 1, dh, n_view)
                            .map(|l| Tensor::zeros(gpu, &[l.len()], DType::F32).unwrap());
                        let stored = scores.as_ref().map(|t| {
                            let a = AttentionArgs {
                                scores: Some(t),
                                ..args
                            };
                            (
                                attention::attention(k, &a).unwrap(),
                                attention::attention_stats(k, &a, &a_sum, 0).unwrap(),
                            )
                        });
                        // The attention alone while it stores them, then with
                        // the statistics that read them.
                        let id4 = format!("{id}+storing");
                        let id3 = format!("{id}+stats-stored");
                        if quick_mode {
                            quick(&id, cost, &mut || run(gpu, &[&main]).unwrap());
                            quick(&id2, cost2, &mut || run(gpu, &[&main, &stats]).unwrap());
                            if let Some((m, st)) = &stored {
                                quick(&id4, cost, &mut || run(gpu, &[m]).unwrap());
                                quick(&id3, cost2, &mut || run(gpu, &[m, st]).unwrap());
                            }
                            continue;
                        }
                        bench(&mut c, &id, cost, || run(gpu, &[&main]).unwrap());
                        bench(&mut c, &id2, cost2, || run(gpu, &[&main, &stats]).unwrap());
                        if let Some((m, st)) = &stored {
                            bench(&mut c, &id4, cost, || run(gpu, &[m]).unwrap());
                            bench(&mut c, &id3, cost2, || run(gpu, &[m, st]).unwrap());
                        }
                    }
                    if call == "expert" {
                        backward(&mut c, (&name, &base, z), &args, keys, cost, quick_mode);
                    }
                }
            }
        }
    }
    if !quick_mode {
        c.final_summary();
    }
}
