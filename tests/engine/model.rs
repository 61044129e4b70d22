//! The model's GPU blocks against the CPU reference model on `tiny`, on both
//! software backends: SigLIP, every layer's prefill K/V and its `ā`, one
//! velocity, the whole Euler solve, and the adapter's refined block.
//!
//! Tolerances. With f32 weights the GPU and the reference compute the same
//! f32-rounded operations and differ by accumulation order only: ~1e-6
//! relative per operation, grown through a few layers, so 2e-4 of the
//! output's scale is generous yet catches any wiring mistake (a wrong weight,
//! position or mask moves outputs by O(1) of their scale). With bf16 weights
//! the reference reads the same bf16-rounded weights, so the bound is the
//! same.

use crate::common;

use common::{backends, Rng};
use d2vla::engine::config::ModelConfig;
use d2vla::engine::layout::{tensor_specs, token_table_names, HostWeights, Role};
use d2vla::engine::model::adapter::Adapter;
use d2vla::engine::model::expert::ExpertSolve;
use d2vla::engine::model::prefill::Prefill;
use d2vla::engine::model::siglip::Siglip;
use d2vla::engine::model::{KvRing, Model, ModelOptions};
use d2vla::engine::reference::{Condition, RefBlock, RefModel};
use d2vla::kernels::attention::AttentionVariant;
use d2vla::kernels::{DType, Tensor};

/// Max |got − want| over max |want|, and where.
fn check(what: &str, got: &[f32], want: &[f32], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want
        .iter()
        .fold(0.0f64, |m, &v| m.max(v.abs() as f64))
        .max(1e-6);
    let (mut worst, mut at) = (0.0f64, 0);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let e = (g as f64 - w as f64).abs();
        if e.is_nan() || e > worst {
            worst = if e.is_nan() { f64::INFINITY } else { e };
            at = i;
        }
    }
    assert!(
        worst <= tol * scale,
        "{what}: max error {worst:.3e} at {at} (got {}, want {}), scale {scale:.3e}, tolerance {:.1e}",
        got[at],
        want[at],
        tol
    );
}

fn check64(what: &str, got: &[f32], want: &[f64], tol: f64) {
    let want: Vec<f32> = want.iter().map(|&v| v as f32).collect();
    check(what, got, &want, tol);
}

const TOL: f64 = 2e-4;

fn weights(cfg: &ModelConfig, seed: u64, dtype: DType) -> HostWeights {
    let mut w = HostWeights::random(cfg, seed).unwrap();
    w.perturb_adapter_heads(seed + 1, 1.0);
    if dtype == DType::BF16 {
        // The GPU holds matmul weights and the token table in bf16: the
        // reference reads the same values.
        let before = w.clone();
        w.round_matmul_to_bf16();
        // Rounded: every matmul weight (else the reference would read
        // values the GPU does not hold), and only those (vectors stay f32).
        let mut changed = 0;
        for spec in tensor_specs(cfg) {
            let (old, new) = (
                &before.tensors[&spec.name].data,
                &w.tensors[&spec.name].data,
            );
            match spec.role {
                Role::Matmul => {
                    let exact = new.iter().all(|&v| half::bf16::from_f32(v).to_f32() == v);
                    assert!(exact, "{}: a matmul weight not rounded to bf16", spec.name);
                    changed += usize::from(old != new);
                }
                Role::Vector => assert_eq!(old, new, "{}: a vector rounded", spec.name),
            }
        }
        assert!(changed > 0, "no matmul weight changed by rounding to bf16");
        let [table, _] = token_table_names();
        for v in &mut w.tensors.get_mut(&table).unwrap().data {
            *v = half::bf16::from_f32(*v).to_f32();
        }
    }
    w
}

fn random_block(cfg: &ModelConfig, rng: &mut Rng, valid: Vec<bool>) -> RefBlock {
    let n = cfg.block_len() * cfg.kv_width();
    RefBlock {
        k: (0..cfg.vlm.depth).map(|_| rng.vec(n, 1.0)).collect(),
        v: (0..cfg.vlm.depth).map(|_| rng.vec(n, 1.0)).collect(),
        valid,
    }
}

/// Valid slots of a block with camera flags and a prompt length.
fn validity(cfg: &ModelConfig, cams: &[bool], prompt: usize) -> Vec<bool> {
    let t = cfg.tokens_per_camera();
    let mut v: Vec<bool> = cams
        .iter()
        .flat_map(|&c| std::iter::repeat_n(c, t))
        .collect();
    v.extend((0..cfg.instruction_slots).map(|i| i < prompt));
    v
}

/// A view with holes: every other valid slot of `blocks[i]`, all of `full`.
fn view_of(blocks: &[RefBlock], holes: &[usize], full: &[usize]) -> Vec<(usize, usize)> {
    let mut view = Vec::new();
    for &b in holes {
        view.extend(
            blocks[b]
                .complete_view(b)
                .into_iter()
                .enumerate()
                .filter(|(i, _)| i % 2 == 0)
                .map(|(_, e)| e),
        );
    }
    for &b in full {
        view.extend(blocks[b].complete_view(b));
    }
    view
}

/// View tensors: u32 (slot, token) pairs padded to `cap`, and the length.
fn view_tensors(
    model: &Model,
    view: &[(usize, usize)],
    slot_of: &[usize],
    cap: usize,
) -> (Tensor, Tensor) {
    let mut pairs: Vec<u32> = view
        .iter()
        .flat_map(|&(b, s)| [slot_of[b] as u32, s as u32])
        .collect();
    pairs.resize(2 * cap, u32::MAX);
    let gpu = model.gpu();
    (
        Tensor::from_u32(gpu, &[cap, 2], &pairs).unwrap(),
        Tensor::from_u32(gpu, &[1], &[view.len() as u32]).unwrap(),
    )
}

fn valid_rows(x: &[f32], valid: &[bool], width: usize) -> Vec<f32> {
    x.chunks(width)
        .zip(valid)
        .filter(|(_, &v)| v)
        .flat_map(|(r, _)| r.to_vec())
        .collect()
}

#[test]
fn siglip_matches_reference() {
    let cfg = ModelConfig::tiny();
    for b in backends() {
        for dtype in [DType::F32, DType::BF16] {
            let w = weights(&cfg, 11, dtype);
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype: dtype,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let v = &cfg.vision;
            let mut rng = Rng::new(5);
            let images = rng.vec(cfg.cameras * 3 * v.image_size * v.image_size, 1.0);
            let mut s = Siglip::new(&model).unwrap();
            s.set_images(&model, &images).unwrap();
            s.run(&model).unwrap();
            let got = s.tokens.to_vec(model.gpu()).unwrap();
            let want = RefModel::new(&w).siglip(&images).unwrap();
            check(&format!("{} {dtype} siglip", b.name), &got, &want, TOL);
        }
    }
}

/// Two stored blocks (one read with holes, one whole, one camera masked)
/// and a current block with a masked camera and padded instruction slots.
#[test]
fn prefill_matches_reference_kv_and_abar() {
    let every = [(DType::F32, true), (DType::BF16, true), (DType::F32, false)];
    prefill_case(&ModelConfig::tiny(), &every);
    // At head dim 40 the lane attention on lavapipe stores its scores for
    // the statistics instead of computing them again (f32 with history: the
    // case that reads a view; each other case would only add pipelines for
    // CI to compile).
    let mut wide = ModelConfig::tiny();
    wide.vlm.head_dim = 40;
    wide.expert.head_dim = 40;
    prefill_case(&wide, &every[..1]);
}

fn prefill_case(cfg: &ModelConfig, cases: &[(DType, bool)]) {
    let (g, p, kv) = (&cfg.vlm, cfg.block_len(), cfg.kv_width());
    for b in backends() {
        for &(dtype, with_history) in cases {
            let w = weights(cfg, 21, dtype);
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype: dtype,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let rm = RefModel::new(&w);
            let mut rng = Rng::new(7);
            let history = if with_history {
                vec![
                    random_block(cfg, &mut rng, validity(cfg, &[true, false, true], 5)),
                    random_block(cfg, &mut rng, validity(cfg, &[true, true, true], 3)),
                ]
            } else {
                Vec::new()
            };
            let view = if with_history {
                view_of(&history, &[0], &[1])
            } else {
                Vec::new()
            };
            // Ring slots 3 and 0 hold the history; the block goes into slot 1.
            let ring = KvRing::new(model.gpu(), cfg, 4).unwrap();
            let slot_of = [3, 0];
            for (i, h) in history.iter().enumerate() {
                ring.write_slot(model.gpu(), slot_of[i], &h.k, &h.v)
                    .unwrap();
            }
            let cap = 2 * p;
            let (vt, vl) = view_tensors(&model, &view, &slot_of, cap);
            let valid = validity(cfg, &[true, true, false], 6);
            let image_tokens = rng.vec(cfg.cameras * cfg.tokens_per_camera() * g.width, 1.0);
            let prompt: Vec<u32> = (0..6).map(|i| (i * 37 + 5) % g.vocab as u32).collect();
            let x = rm.block_embeddings(&image_tokens, &prompt).unwrap();

            let pre = Prefill::new(&model, &ring, &vt, &vl, cap, None, true).unwrap();
            let v = model.kernels.variants();
            let sg_lane = v.attention == AttentionVariant::SubgroupLane && v.stored_scores;
            assert_eq!(
                pre.stores_scores(),
                sg_lane && g.head_dim > 32,
                "{}: head dim {} stores scores",
                b.name,
                g.head_dim
            );
            pre.set_block(&model, 1, &valid, &prompt).unwrap();
            pre.x.write_f32(model.gpu(), &x).unwrap();
            pre.run(&model).unwrap();
            let want = rm.prefill(&x, &valid, &history, &view).unwrap();
            let (gk, gv) = ring.read_slot(model.gpu(), 1).unwrap();
            let label = format!("{} {dtype} history={with_history}", b.name);
            for l in 0..g.depth {
                check(
                    &format!("{label} layer {l} K"),
                    &valid_rows(&gk[l], &valid, kv),
                    &valid_rows(&want.block.k[l], &valid, kv),
                    TOL,
                );
                check(
                    &format!("{label} layer {l} V"),
                    &valid_rows(&gv[l], &valid, kv),
                    &valid_rows(&want.block.v[l], &valid, kv),
                    TOL,
                );
            }
            // History slots are never rewritten by a read.
            for (i, h) in history.iter().enumerate() {
                let (hk, _) = ring.read_slot(model.gpu(), slot_of[i]).unwrap();
                assert_eq!(hk, h.k, "{label}: stored block {i} changed");
            }
            let a_sum = pre.a_sum.to_vec(model.gpu()).unwrap();
            let n_valid = valid.iter().filter(|&&v| v).count();
            let norm = (g.heads * n_valid) as f32;
            let keys = cap + p;
            for l in 0..g.depth {
                let row: Vec<f32> = a_sum[l * keys..(l + 1) * keys]
                    .iter()
                    .map(|v| v / norm)
                    .collect();
                check64(
                    &format!("{label} layer {l} ā view"),
                    &row[..view.len()],
                    &want.abar_view[l],
                    1e-3,
                );
                let own: Vec<f32> = row[cap..].to_vec();
                check64(
                    &format!("{label} layer {l} ā block"),
                    &own,
                    &want.abar_block[l],
                    1e-3,
                );
            }
        }
    }
}

/// SigLIP → block embedding (image tokens, scaled instruction embeddings) →
/// prefill, recorded as one chain, against the reference chain.
#[test]
fn embedding_chain_matches_reference() {
    let cfg = ModelConfig::tiny();
    for b in backends() {
        let w = weights(&cfg, 31, DType::F32);
        let model = Model::load(
            b.gpu(),
            &w,
            ModelOptions {
                matmul_dtype: DType::F32,
                fuse_norms: None,
            },
        )
        .unwrap();
        let rm = RefModel::new(&w);
        let mut rng = Rng::new(8);
        let v = &cfg.vision;
        let images = rng.vec(cfg.cameras * 3 * v.image_size * v.image_size, 1.0);
        let mut s = Siglip::new(&model).unwrap();
        let ring = KvRing::new(model.gpu(), &cfg, 1).unwrap();
        let (vt, vl) = view_tensors(&model, &[], &[], 4);
        let pre = Prefill::new(&model, &ring, &vt, &vl, 4, Some(&s.tokens), true).unwrap();
        let valid = validity(&cfg, &[true, true, true], 4);
        let prompt = [1u32, 2, 3, (cfg.vlm.vocab - 1) as u32];
        s.set_images(&model, &images).unwrap();
        pre.set_block(&model, 0, &valid, &prompt).unwrap();
        s.run(&model).unwrap();
        pre.run(&model).unwrap();
        let x = rm
            .block_embeddings(&rm.siglip(&images).unwrap(), &prompt)
            .unwrap();
        let want = rm.prefill(&x, &valid, &[], &[]).unwrap();
        let (gk, _) = ring.read_slot(model.gpu(), 0).unwrap();
        let kv = cfg.kv_width();
        assert_eq!(gk.len(), cfg.vlm.depth, "{}: layers", b.name);
        for (l, (got_k, want_k)) in gk.iter().zip(&want.block.k).enumerate() {
            check(
                &format!("{} chain layer {l} K", b.name),
                &valid_rows(got_k, &valid, kv),
                &valid_rows(want_k, &valid, kv),
                TOL,
            );
        }
        // A prompt longer than the slots, or an id outside the vocabulary, is an error.
        assert!(pre
            .set_block(&model, 0, &valid, &vec![1; cfg.instruction_slots + 1])
            .is_err());
        assert!(pre
            .set_block(&model, 0, &valid, &[cfg.vlm.vocab as u32])
            .is_err());
    }
}

/// A condition over a slow-memory-like ring: one historical block with holes
/// and the current block complete.
fn expert_case(cfg: &ModelConfig, rng: &mut Rng) -> (Vec<RefBlock>, Vec<(usize, usize)>) {
    let blocks = vec![
        random_block(cfg, rng, validity(cfg, &[true, false, true], 4)),
        random_block(cfg, rng, validity(cfg, &[true, true, true], 4)),
    ];
    let view = view_of(&blocks, &[0], &[1]);
    (blocks, view)
}

#[test]
fn expert_velocity_and_solve_match_reference() {
    for state_token in [true, false] {
        let mut cfg = ModelConfig::tiny();
        cfg.state_token = state_token;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        for b in backends() {
            let w = weights(&cfg, 41, DType::F32);
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype: DType::F32,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let rm = RefModel::new(&w);
            let mut rng = Rng::new(9);
            let (blocks, view) = expert_case(&cfg, &mut rng);
            let ring = KvRing::new(model.gpu(), &cfg, 2).unwrap();
            let slot_of = [1, 0];
            for (i, blk) in blocks.iter().enumerate() {
                ring.write_slot(model.gpu(), slot_of[i], &blk.k, &blk.v)
                    .unwrap();
            }
            let cap = 2 * cfg.block_len();
            let (vt, vl) = view_tensors(&model, &view, &slot_of, cap);
            let noise = rng.vec(h * d, 1.0);
            let state = rng.vec(d, 1.0);
            let cond = Condition {
                blocks: &blocks,
                view: &view,
            };
            let label = format!("{} state_token={state_token}", b.name);
            for steps in [1, 10] {
                let solve = ExpertSolve::new(&model, &ring, &vt, &vl, cap, steps, true).unwrap();
                solve.set_inputs(&model, &noise, &state).unwrap();
                solve.run(&model).unwrap();
                let got = solve.actions(&model).unwrap();
                let want = rm.solve(&noise, &state, &cond, steps).unwrap();
                if steps == 1 {
                    // One step from τ = 1: the velocity itself, X₀ − X₁.
                    let v_got: Vec<f32> = noise.iter().zip(&got).map(|(a, b)| a - b).collect();
                    let v_want = rm.velocity(&noise, 1.0, &state, &cond).unwrap();
                    check(&format!("{label} velocity"), &v_got, &v_want.v, TOL);
                }
                check(
                    &format!("{label} {steps}-step actions"),
                    &got,
                    &want.actions,
                    TOL,
                );
                let a_sum = solve.a_sum.to_vec(model.gpu()).unwrap();
                let keys = cap + cfg.suffix_len();
                let norm = (cfg.expert.heads * cfg.suffix_len() * steps) as f32;
                for l in 0..cfg.expert.depth {
                    let row: Vec<f32> = a_sum[l * keys..l * keys + view.len()]
                        .iter()
                        .map(|v| v / norm)
                        .collect();
                    check64(
                        &format!("{label} {steps}-step layer {l} ā"),
                        &row,
                        &want.abar[l],
                        1e-3,
                    );
                }
            }
        }
    }
}

#[test]
fn adapter_refines_the_anchor_like_the_reference() {
    let cfg = ModelConfig::tiny();
    let kv = cfg.kv_width();
    for b in backends() {
        for identity in [false, true] {
            let mut w = HostWeights::random(&cfg, 51).unwrap();
            if !identity {
                w.perturb_adapter_heads(52, 1.0);
            }
            let model = Model::load(
                b.gpu(),
                &w,
                ModelOptions {
                    matmul_dtype: DType::F32,
                    fuse_norms: None,
                },
            )
            .unwrap();
            let rm = RefModel::new(&w);
            let mut rng = Rng::new(10);
            let anchor = random_block(&cfg, &mut rng, validity(&cfg, &[true, false, true], 3));
            let slow = KvRing::new(model.gpu(), &cfg, 3).unwrap();
            let fast = KvRing::new(model.gpu(), &cfg, 2).unwrap();
            slow.write_slot(model.gpu(), 2, &anchor.k, &anchor.v)
                .unwrap();
            let image_tokens = rng.vec(cfg.cameras * cfg.tokens_per_camera() * cfg.vlm.width, 1.0);
            let tokens = Tensor::from_f32(
                model.gpu(),
                &[cfg.cameras * cfg.tokens_per_camera(), cfg.vlm.width],
                &image_tokens,
            )
            .unwrap();
            let cams = [true, true, false];
            let ad = Adapter::new(&model, &tokens, &slow, &fast).unwrap();
            ad.set_inputs(&model, (2, 1), 1.0 / 3.0, &cams, &anchor.valid)
                .unwrap();
            ad.run(&model).unwrap();
            let (gk, gv) = fast.read_slot(model.gpu(), 1).unwrap();
            let want = rm.refine(&anchor, &image_tokens, &cams, 1.0 / 3.0).unwrap();
            let label = format!("{} identity={identity}", b.name);
            for l in 0..cfg.vlm.depth {
                if identity {
                    // A fresh adapter gives the anchor back exactly.
                    assert_eq!(gk[l], anchor.k[l], "{label} layer {l} K");
                    assert_eq!(gv[l], anchor.v[l], "{label} layer {l} V");
                } else {
                    check(&format!("{label} layer {l} K"), &gk[l], &want.k[l], TOL);
                    check(&format!("{label} layer {l} V"), &gv[l], &want.v[l], TOL);
                    assert_ne!(
                        gk[l], anchor.k[l],
                        "{label}: the refinement changed nothing"
                    );
                    // Invalid slots keep the anchor exactly.
                    for (s, &ok) in anchor.valid.iter().enumerate() {
                        if !ok {
                            assert_eq!(
                                gk[l][s * kv..(s + 1) * kv],
                                anchor.k[l][s * kv..(s + 1) * kv],
                                "{label} slot {s}"
                            );
                        }
                    }
                }
            }
            // The anchor is never rewritten.
            assert_eq!(slow.read_slot(model.gpu(), 2).unwrap().0, anchor.k);
        }
    }
}

/// The `pi05` plan, sized without running it: every whole-bound buffer fits
/// each software adapter's binding limit (128 MiB on lavapipe), and a limit
/// too small is an error naming the buffer.
#[test]
fn pi05_plan_fits_the_adapters_limits() {
    use d2vla::engine::model::plan::{flops, Plan, PlanOptions};
    let cfg = ModelConfig::pi05();
    let opts = PlanOptions::default();
    let plan = Plan::new(&cfg, &opts).unwrap();
    for b in backends() {
        plan.check(&cfg, &opts, b.gpu().limits())
            .unwrap_or_else(|e| panic!("{}: {e}", b.name));
    }
    let largest = plan.largest_binding().unwrap();
    assert_eq!(
        (largest.block, largest.name.as_str()),
        ("prefill", "mlp"),
        "{largest:?}"
    );
    assert_eq!(largest.bytes, 968 * 16384 * 4);
    let small = wgpu::Limits {
        max_storage_buffer_binding_size: 32 << 20,
        ..Default::default()
    };
    let err = plan.check(&cfg, &opts, &small).unwrap_err().to_string();
    assert!(err.contains("prefill buffer mlp"), "{err}");
    // The weights: ~3.3 B parameters, bf16 matmul weights and token table.
    let weights: u64 = plan
        .buffers
        .iter()
        .filter(|b| b.block == "weights")
        .map(|b| b.bytes)
        .sum();
    assert!((6.0e9..8.0e9).contains(&(weights as f64)), "{weights}");
    for (block, bytes) in plan.bytes_by_block() {
        eprintln!("pi05 plan: {block}: {:.1} MB", bytes as f64 / 1e6);
    }
    eprintln!(
        "pi05 flops: siglip {:.1} G, prefill(3 blocks) {:.1} G, velocity(4 blocks) {:.2} G, adapter {:.1} G",
        flops::siglip(&cfg) / 1e9,
        flops::prefill(&cfg, 3 * 968) / 1e9,
        flops::velocity(&cfg, 4 * 968) / 1e9,
        flops::adapter(&cfg) / 1e9
    );
    // The fast call's adapter costs a fraction of the slow call's prefill.
    assert!(flops::adapter(&cfg) < 0.5 * flops::prefill(&cfg, 3 * 968));
}

/// A checkpoint written by `d2vla init`'s library function loads onto the GPU
/// and runs a block like the same weights from the host.
#[test]
fn init_checkpoint_loads_on_the_gpu() {
    use d2vla::engine::{init_checkpoint, Checkpoint, StoreDType};
    let cfg = ModelConfig::tiny();
    let path = std::env::temp_dir().join(format!(
        "d2vla-model-test-{}.safetensors",
        std::process::id()
    ));
    init_checkpoint(&cfg, 3, &path, StoreDType::F32).unwrap();
    let ckpt = Checkpoint::open(&path, None).unwrap();
    let host = HostWeights::random(&cfg, 3).unwrap();
    for b in backends() {
        let opts = ModelOptions {
            matmul_dtype: DType::F32,
            fuse_norms: None,
        };
        let from_file = Model::load(b.gpu(), &ckpt, opts).unwrap();
        let from_host = Model::load(b.gpu(), &host, opts).unwrap();
        let v = &cfg.vision;
        let images = Rng::new(4).vec(cfg.cameras * 3 * v.image_size * v.image_size, 1.0);
        let out: Vec<Vec<f32>> = [&from_file, &from_host]
            .iter()
            .map(|m| {
                let mut s = Siglip::new(m).unwrap();
                s.set_images(m, &images).unwrap();
                s.run(m).unwrap();
                s.tokens.to_vec(m.gpu()).unwrap()
            })
            .collect();
        assert_eq!(out[0], out[1], "{}", b.name);
    }
    std::fs::remove_file(&path).ok();
}

/// Without `adapter.*` the model loads with the fast path off: the adapter
/// block is a clear error, the other blocks build. Without `state_proj.*`
/// (π0.5 mode) the expert runs without a state token.
#[test]
fn models_without_adapter_or_state_token_load() {
    let mut cfg = ModelConfig::tiny();
    cfg.adapter = None;
    cfg.state_token = false;
    let w = HostWeights::random(&cfg, 61).unwrap();
    assert!(!w
        .tensors
        .keys()
        .any(|n| n.starts_with("adapter.") || n.starts_with("state_proj.")));
    for b in backends() {
        let model = Model::load(b.gpu(), &w, ModelOptions::default()).unwrap();
        let slow = KvRing::new(model.gpu(), &cfg, 2).unwrap();
        let fast = KvRing::new(model.gpu(), &cfg, 2).unwrap();
        let tokens = Tensor::zeros(
            model.gpu(),
            &[cfg.cameras * cfg.tokens_per_camera(), cfg.vlm.width],
            DType::F32,
        )
        .unwrap();
        let err = Adapter::new(&model, &tokens, &slow, &fast)
            .err()
            .expect("no adapter to build");
        assert!(err.to_string().contains("no adapter"), "{err}");
        let (vt, vl) = view_tensors(&model, &[], &[], 4);
        let solve = ExpertSolve::new(&model, &slow, &vt, &vl, 4, 2, true).unwrap();
        assert_eq!(solve.junk, 0);
        solve
            .set_inputs(
                &model,
                &vec![0.3; cfg.action_horizon * cfg.action_dim],
                &vec![0.0; cfg.action_dim],
            )
            .unwrap();
        solve.run(&model).unwrap();
        assert!(solve.actions(&model).unwrap().iter().all(|v| v.is_finite()));
        // Bad inputs are errors, and the block stays usable.
        assert!(solve
            .set_inputs(&model, &[0.0; 3], &vec![0.0; cfg.action_dim])
            .is_err());
        assert!(ExpertSolve::new(&model, &slow, &vt, &vl, 4, 0, true).is_err());
        solve.run(&model).unwrap();
    }
}
