//! Tests of the reference model on `ModelConfig::tiny()` with random weights
//! (C = 3 cameras of T = 16 tokens, S = 8 instruction slots, P = 56).

use super::*;
use crate::layout::{SplitMix64, EXPERT, VLM};

fn tiny_weights(seed: u64) -> HostWeights {
    HostWeights::random(&ModelConfig::tiny(), seed).unwrap()
}

fn uniform(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = SplitMix64::new(seed);
    (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
}

fn normal(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = SplitMix64::new(seed);
    (0..n).map(|_| rng.normal()).collect()
}

fn image_len(cfg: &ModelConfig) -> usize {
    3 * cfg.vision.image_size * cfg.vision.image_size
}

/// Images `[C, 3, side, side]` in [-1, 1], camera `c` from seed `seeds[c]`.
fn images(cfg: &ModelConfig, seeds: &[u64]) -> Vec<f32> {
    seeds
        .iter()
        .flat_map(|&s| uniform(s, image_len(cfg)))
        .collect()
}

fn prompt(cfg: &ModelConfig, n: usize) -> Vec<u32> {
    (0..n)
        .map(|i| ((i * 37 + 5) % cfg.vlm.vocab) as u32)
        .collect()
}

/// A whole slow block: SigLIP, embeddings, prefill.
fn slow_block(
    m: &RefModel<'_>,
    image_seeds: &[u64],
    cams: &[bool],
    prompt_len: usize,
    history: &[RefBlock],
    view: &[(usize, usize)],
) -> PrefillOut {
    let cfg = m.config();
    let tokens = m.siglip(&images(cfg, image_seeds)).unwrap();
    let x = m
        .block_embeddings(&tokens, &prompt(cfg, prompt_len))
        .unwrap();
    let valid = m.block_validity(cams, prompt_len);
    m.prefill(&x, &valid, history, view).unwrap()
}

/// Rows `slots` of a `[P, kv]` layer.
fn rows(x: &[f32], slots: impl Iterator<Item = usize>, kv: usize) -> Vec<f32> {
    slots
        .flat_map(|s| x[s * kv..(s + 1) * kv].iter().copied())
        .collect()
}

#[test]
fn shapes_of_every_call() {
    let w = tiny_weights(1);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let (c, t, p, l, kv) = (
        cfg.cameras,
        cfg.tokens_per_camera(),
        cfg.block_len(),
        cfg.vlm.depth,
        cfg.kv_width(),
    );
    let tokens = m.siglip(&images(&cfg, &[1, 2, 3])).unwrap();
    assert_eq!(tokens.len(), c * t * cfg.vlm.width);
    let x = m.block_embeddings(&tokens, &prompt(&cfg, 5)).unwrap();
    assert_eq!(x.len(), p * cfg.vlm.width);
    assert!(
        x[(c * t + 5) * cfg.vlm.width..].iter().all(|&v| v == 0.0),
        "padding slots are zero rows"
    );
    let valid = m.block_validity(&[true, false, true], 5);
    assert_eq!(valid.len(), p);
    assert_eq!(valid.iter().filter(|&&v| v).count(), 2 * t + 5);
    assert!(!valid[t] && valid[2 * t] && valid[c * t + 4] && !valid[c * t + 5]);

    let out = m.prefill(&x, &valid, &[], &[]).unwrap();
    assert_eq!(out.block.valid, valid);
    assert_eq!((out.block.k.len(), out.block.v.len()), (l, l));
    assert!(out
        .block
        .k
        .iter()
        .chain(&out.block.v)
        .all(|x| x.len() == p * kv));
    assert!(out.abar_view.iter().all(|a| a.is_empty()));
    assert!(out.abar_block.iter().all(|a| a.len() == p));

    let blocks = [out.block];
    let view = blocks[0].complete_view(0);
    let cond = Condition {
        blocks: &blocks,
        view: &view,
    };
    let (hd, d) = (cfg.action_horizon, cfg.action_dim);
    let vel = m
        .velocity(&normal(9, hd * d), 0.5, &uniform(4, d), &cond)
        .unwrap();
    assert_eq!(vel.v.len(), hd * d);
    assert!(vel.abar.len() == l && vel.abar.iter().all(|a| a.len() == view.len()));
    let sol = m
        .solve(&normal(9, hd * d), &uniform(4, d), &cond, 3)
        .unwrap();
    assert_eq!(sol.actions.len(), hd * d);
    assert!(sol.abar.len() == l && sol.abar.iter().all(|a| a.len() == view.len()));
    assert!(sol.actions.iter().all(|a| a.is_finite()));

    let refined = m
        .refine(&blocks[0], &tokens, &[true, true, false], 1.0 / 3.0)
        .unwrap();
    assert_eq!(refined.valid, blocks[0].valid);
    assert!(
        refined.k.len() == l
            && refined
                .k
                .iter()
                .chain(&refined.v)
                .all(|x| x.len() == p * kv)
    );
}

#[test]
fn fresh_adapter_returns_the_anchor_exactly() {
    let w = tiny_weights(2);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let anchor = slow_block(&m, &[1, 2, 3], &[true, false, true], 6, &[], &[]).block;
    let now = m.siglip(&images(&cfg, &[11, 12, 13])).unwrap();
    for (cams, delta) in [
        ([true, true, true], 1.0 / 3.0),
        ([false, true, true], 2.0 / 3.0),
    ] {
        let refined = m.refine(&anchor, &now, &cams, delta).unwrap();
        assert_eq!(
            refined, anchor,
            "head.fc2 = 0 must give the anchor bit for bit"
        );
    }
}

#[test]
fn perturbed_adapter_edits_valid_slots_only() {
    let mut w = tiny_weights(2);
    w.perturb_adapter_heads(5, 1.0);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let kv = cfg.kv_width();
    let anchor = slow_block(&m, &[1, 2, 3], &[true, false, true], 6, &[], &[]).block;
    let now = m.siglip(&images(&cfg, &[11, 12, 13])).unwrap();
    let refined = m
        .refine(&anchor, &now, &[true, true, true], 1.0 / 3.0)
        .unwrap();
    assert_eq!(refined.valid, anchor.valid);
    for l in 0..cfg.vlm.depth {
        for s in 0..cfg.block_len() {
            let r = s * kv..(s + 1) * kv;
            let same = refined.k[l][r.clone()] == anchor.k[l][r.clone()]
                && refined.v[l][r.clone()] == anchor.v[l][r];
            if anchor.valid[s] {
                assert!(!same, "layer {l} valid slot {s} was not refined");
            } else {
                assert!(same, "layer {l} invalid slot {s} was changed");
            }
        }
    }
    // δ and the available cameras' images matter.
    let other_delta = m
        .refine(&anchor, &now, &[true, true, true], 2.0 / 3.0)
        .unwrap();
    assert_ne!(other_delta, refined);
    let other_images = m.siglip(&images(&cfg, &[11, 99, 13])).unwrap();
    assert_ne!(
        m.refine(&anchor, &other_images, &[true, true, true], 1.0 / 3.0)
            .unwrap(),
        refined
    );
}

#[test]
fn adapter_ignores_cameras_unavailable_now() {
    let mut w = tiny_weights(3);
    w.perturb_adapter_heads(6, 1.0);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let anchor = slow_block(&m, &[1, 2, 3], &[true, true, true], 8, &[], &[]).block;
    let a = m.siglip(&images(&cfg, &[11, 12, 13])).unwrap();
    let b = m.siglip(&images(&cfg, &[11, 77, 13])).unwrap();
    assert_ne!(a, b);
    let cams = [true, false, true];
    assert_eq!(
        m.refine(&anchor, &a, &cams, 0.5).unwrap(),
        m.refine(&anchor, &b, &cams, 0.5).unwrap()
    );
}

#[test]
fn masked_camera_image_does_not_reach_valid_slots() {
    let w = tiny_weights(4);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let (t, kv, l) = (cfg.tokens_per_camera(), cfg.kv_width(), cfg.vlm.depth);
    let cams = [true, false, true];
    let history = [slow_block(&m, &[7, 8, 9], &[true, true, true], 4, &[], &[]).block];
    let view = history[0].complete_view(0);
    let a = slow_block(&m, &[1, 2, 3], &cams, 5, &history, &view);
    let b = slow_block(&m, &[1, 42, 3], &cams, 5, &history, &view);
    let valid = &a.block.valid;
    let valid_slots = || (0..cfg.block_len()).filter(|&s| valid[s]);
    for li in 0..l {
        assert_eq!(
            rows(&a.block.k[li], valid_slots(), kv),
            rows(&b.block.k[li], valid_slots(), kv)
        );
        assert_eq!(
            rows(&a.block.v[li], valid_slots(), kv),
            rows(&b.block.v[li], valid_slots(), kv)
        );
        assert_eq!(a.abar_block[li], b.abar_block[li]);
        assert_eq!(a.abar_view[li], b.abar_view[li]);
    }
    // The masked camera's own slots do hold different (unread) values.
    assert_ne!(
        rows(&a.block.k[0], t..2 * t, kv),
        rows(&b.block.k[0], t..2 * t, kv)
    );
}

#[test]
fn compact_positions_ignore_where_invalid_slots_sit() {
    let w = tiny_weights(5);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let (t, kv, p, l) = (
        cfg.tokens_per_camera(),
        cfg.kv_width(),
        cfg.block_len(),
        cfg.vlm.depth,
    );
    // Same valid tokens in the same order: images 1 and 2 on cameras (0, 2) or (0, 1).
    let a = slow_block(&m, &[1, 50, 2], &[true, false, true], 5, &[], &[]);
    let b = slow_block(&m, &[1, 2, 60], &[true, true, false], 5, &[], &[]);
    let a_slots: Vec<usize> = (0..t)
        .chain(2 * t..p)
        .filter(|&s| a.block.valid[s])
        .collect();
    let b_slots: Vec<usize> = (0..2 * t)
        .chain(3 * t..p)
        .filter(|&s| b.block.valid[s])
        .collect();
    assert_eq!(a_slots.len(), b_slots.len());
    for li in 0..l {
        assert_eq!(
            rows(&a.block.k[li], a_slots.iter().copied(), kv),
            rows(&b.block.k[li], b_slots.iter().copied(), kv)
        );
        assert_eq!(
            rows(&a.block.v[li], a_slots.iter().copied(), kv),
            rows(&b.block.v[li], b_slots.iter().copied(), kv)
        );
        let pick = |x: &[f64], s: &[usize]| s.iter().map(|&i| x[i]).collect::<Vec<_>>();
        assert_eq!(
            pick(&a.abar_block[li], &a_slots),
            pick(&b.abar_block[li], &b_slots)
        );
    }

    // As history: the same current block reads either one through its complete view.
    let (ha, hb) = ([a.block], [b.block]);
    let (va, vb) = (ha[0].complete_view(0), hb[0].complete_view(0));
    assert_eq!(va.len(), vb.len());
    let ca = slow_block(&m, &[3, 4, 5], &[true, true, true], 8, &ha, &va);
    let cb = slow_block(&m, &[3, 4, 5], &[true, true, true], 8, &hb, &vb);
    assert_eq!(ca.block, cb.block);
    assert_eq!(ca.abar_view, cb.abar_view);
    assert_eq!(ca.abar_block, cb.abar_block);

    // And the expert reads either one alike.
    let d = cfg.action_dim;
    let x = normal(3, cfg.action_horizon * d);
    let state = uniform(8, d);
    let va_ = m
        .velocity(
            &x,
            0.7,
            &state,
            &Condition {
                blocks: &ha,
                view: &va,
            },
        )
        .unwrap();
    let vb_ = m
        .velocity(
            &x,
            0.7,
            &state,
            &Condition {
                blocks: &hb,
                view: &vb,
            },
        )
        .unwrap();
    assert_eq!(va_.v, vb_.v);
    assert_eq!(va_.abar, vb_.abar);
}

#[test]
fn prefill_with_an_empty_view() {
    let w = tiny_weights(6);
    let m = RefModel::new(&w);
    let out = slow_block(&m, &[1, 2, 3], &[false, true, true], 3, &[], &[]);
    for (a, block) in out.abar_view.iter().zip(&out.abar_block) {
        assert!(a.is_empty());
        assert!((block.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(block.iter().zip(&out.block.valid).all(|(&x, &v)| if v {
            x > 0.0
        } else {
            x == 0.0
        }));
    }
}

#[test]
fn abar_is_a_probability_over_the_keys() {
    let w = tiny_weights(7);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let h0 = slow_block(&m, &[1, 2, 3], &[true, true, false], 4, &[], &[]).block;
    let h1 = slow_block(&m, &[4, 5, 6], &[true, true, true], 4, &[], &[]).block;
    let history = [h0, h1];
    // A compressed view: every third valid slot of block 0, all of block 1.
    let mut view: Vec<_> = history[0].complete_view(0).into_iter().step_by(3).collect();
    view.extend(history[1].complete_view(1));
    let out = slow_block(&m, &[7, 8, 9], &[true, false, true], 6, &history, &view);
    for (av, ab) in out.abar_view.iter().zip(&out.abar_block) {
        assert_eq!(av.len(), view.len());
        let total: f64 = av.iter().sum::<f64>() + ab.iter().sum::<f64>();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        assert!(av.iter().all(|&a| a > 0.0));
    }

    let blocks = [history[0].clone(), history[1].clone(), out.block];
    let mut cview = view.clone();
    cview.extend(blocks[2].complete_view(2));
    let cond = Condition {
        blocks: &blocks,
        view: &cview,
    };
    let (hz, d) = (cfg.action_horizon, cfg.action_dim);
    let vel = m
        .velocity(&normal(1, hz * d), 0.4, &uniform(2, d), &cond)
        .unwrap();
    let sol = m
        .solve(&normal(1, hz * d), &uniform(2, d), &cond, 4)
        .unwrap();
    for a in vel.abar.iter().chain(&sol.abar) {
        let s: f64 = a.iter().sum();
        assert!(
            s > 0.0 && s < 1.0,
            "the suffix's own keys take the rest: {s}"
        );
        assert!(a.iter().all(|&x| x > 0.0));
    }
}

#[test]
fn pi05_mode_has_no_state_token() {
    let mut cfg = ModelConfig::tiny();
    cfg.state_token = false;
    let w = HostWeights::random(&cfg, 8).unwrap();
    assert!(w.get("state_proj.weight").is_err());
    let m = RefModel::new(&w);
    let block = [slow_block(&m, &[1, 2, 3], &[true, true, true], 8, &[], &[]).block];
    let view = block[0].complete_view(0);
    let cond = Condition {
        blocks: &block,
        view: &view,
    };
    let (hz, d) = (cfg.action_horizon, cfg.action_dim);
    let x = normal(2, hz * d);
    let a = m.velocity(&x, 0.9, &[], &cond).unwrap();
    let b = m.velocity(&x, 0.9, &uniform(3, d), &cond).unwrap();
    assert_eq!(a.v.len(), hz * d);
    assert_eq!(a.v, b.v, "π0.5 mode ignores the state");
    let sol = m.solve(&x, &[], &cond, 2).unwrap();
    assert!(sol.actions.iter().all(|v| v.is_finite()));
}

#[test]
fn state_token_changes_the_velocity() {
    let w = tiny_weights(9);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let block = [slow_block(&m, &[1, 2, 3], &[true, true, true], 8, &[], &[]).block];
    let view = block[0].complete_view(0);
    let cond = Condition {
        blocks: &block,
        view: &view,
    };
    let x = normal(2, cfg.action_horizon * cfg.action_dim);
    let a = m
        .velocity(&x, 0.9, &uniform(3, cfg.action_dim), &cond)
        .unwrap();
    let b = m
        .velocity(&x, 0.9, &uniform(4, cfg.action_dim), &cond)
        .unwrap();
    assert_ne!(a.v, b.v);
}

#[test]
fn one_euler_step_is_noise_minus_velocity() {
    let w = tiny_weights(10);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let block = [slow_block(&m, &[1, 2, 3], &[true, false, true], 5, &[], &[]).block];
    let view = block[0].complete_view(0);
    let cond = Condition {
        blocks: &block,
        view: &view,
    };
    let noise = normal(5, cfg.action_horizon * cfg.action_dim);
    let state = uniform(6, cfg.action_dim);
    let sol = m.solve(&noise, &state, &cond, 1).unwrap();
    let vel = m.velocity(&noise, 1.0, &state, &cond).unwrap();
    let expect: Vec<f32> = noise.iter().zip(&vel.v).map(|(x, v)| x - v).collect();
    assert_eq!(sol.actions, expect);
    assert_eq!(sol.abar, vel.abar);

    // Two steps: τ = 1 then 1/2, ā the plain mean.
    let sol2 = m.solve(&noise, &state, &cond, 2).unwrap();
    let x1: Vec<f32> = noise.iter().zip(&vel.v).map(|(x, v)| x - 0.5 * v).collect();
    let vel2 = m.velocity(&x1, 0.5, &state, &cond).unwrap();
    let x2: Vec<f32> = x1.iter().zip(&vel2.v).map(|(x, v)| x - 0.5 * v).collect();
    assert_eq!(sol2.actions, x2);
    for (l, a) in sol2.abar.iter().enumerate() {
        for (i, &x) in a.iter().enumerate() {
            assert!((x - (vel.abar[l][i] + vel2.abar[l][i]) / 2.0).abs() < 1e-15);
        }
    }
}

#[test]
fn everything_is_deterministic() {
    let run = || {
        let mut w = tiny_weights(11);
        w.perturb_adapter_heads(3, 0.5);
        let m = RefModel::new(&w);
        let cfg = m.config().clone();
        let h = [slow_block(
            &m,
            &[1, 2, 3],
            &[true, false, true],
            5,
            &[],
            &[],
        )];
        let hb = [h[0].block.clone()];
        let view = hb[0].complete_view(0);
        let cur = slow_block(&m, &[4, 5, 6], &[true, true, true], 5, &hb, &view);
        let now = m.siglip(&images(&cfg, &[7, 8, 9])).unwrap();
        let refined = m
            .refine(&cur.block, &now, &[true, true, false], 0.5)
            .unwrap();
        let blocks = [hb[0].clone(), refined.clone()];
        let mut cv = view.clone();
        cv.extend(blocks[1].complete_view(1));
        let sol = m
            .solve(
                &normal(1, cfg.action_horizon * cfg.action_dim),
                &uniform(2, cfg.action_dim),
                &Condition {
                    blocks: &blocks,
                    view: &cv,
                },
                3,
            )
            .unwrap();
        (
            cur.block,
            cur.abar_view,
            cur.abar_block,
            refined,
            sol.actions,
            sol.abar,
        )
    };
    assert!(run() == run());
}

#[test]
fn bad_arguments_are_input_errors() {
    let w = tiny_weights(12);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let is_input = |r: Result<()>, word: &str| match r {
        Err(EngineError::Input(msg)) => assert!(msg.contains(word), "{msg:?} should name {word:?}"),
        Err(e) => panic!("expected an input error naming {word:?}, got {e}"),
        Ok(()) => panic!("expected an input error naming {word:?}, got a result"),
    };
    let (p, wv) = (cfg.block_len(), cfg.vlm.width);
    let n_img = cfg.cameras * cfg.tokens_per_camera();
    is_input(
        m.siglip(&vec![0.0; image_len(&cfg) * 2]).map(drop),
        "images",
    );
    let tokens = vec![0.0; n_img * wv];
    is_input(
        m.block_embeddings(&tokens[1..], &[]).map(drop),
        "image tokens",
    );
    is_input(
        m.block_embeddings(&tokens, &prompt(&cfg, cfg.instruction_slots + 1))
            .map(drop),
        "instruction slots",
    );
    is_input(
        m.block_embeddings(&tokens, &[1, cfg.vlm.vocab as u32])
            .map(drop),
        "vocabulary",
    );

    let x = vec![0.1; p * wv];
    let valid = m.block_validity(&[true, false, true], 4);
    is_input(
        m.prefill(&x[1..], &valid, &[], &[]).map(drop),
        "prefill input",
    );
    is_input(m.prefill(&x, &valid[1..], &[], &[]).map(drop), "validity");
    let block = m.prefill(&x, &valid, &[], &[]).unwrap().block;
    let t = cfg.tokens_per_camera();
    let history = [block.clone()];
    is_input(
        m.prefill(&x, &valid, &history, &[(0, t)]).map(drop),
        "invalid",
    );
    is_input(
        m.prefill(&x, &valid, &history, &[(1, 0)]).map(drop),
        "block 1",
    );
    is_input(
        m.prefill(&x, &valid, &history, &[(0, p)]).map(drop),
        "past P",
    );
    let mut short = block.clone();
    short.k.pop();
    is_input(
        m.prefill(&x, &valid, &[short.clone()], &[]).map(drop),
        "layers",
    );

    let (hz, d) = (cfg.action_horizon, cfg.action_dim);
    let view = history[0].complete_view(0);
    let cond = Condition {
        blocks: &history,
        view: &view,
    };
    let xa = vec![0.0; hz * d];
    is_input(
        m.velocity(&xa[1..], 1.0, &[0.0; 32], &cond).map(drop),
        "actions",
    );
    is_input(m.velocity(&xa, 1.0, &[0.0; 31], &cond).map(drop), "state");
    is_input(m.velocity(&xa, f32::NAN, &[0.0; 32], &cond).map(drop), "τ");
    is_input(m.solve(&xa, &[0.0; 32], &cond, 0).map(drop), "step");
    is_input(m.solve(&xa[1..], &[0.0; 32], &cond, 2).map(drop), "noise");
    let bad_cond = Condition {
        blocks: &history,
        view: &[(0, t)],
    };
    is_input(
        m.velocity(&xa, 1.0, &[0.0; 32], &bad_cond).map(drop),
        "invalid",
    );

    is_input(
        m.refine(&block, &tokens, &[true, true], 0.5).map(drop),
        "camera",
    );
    is_input(
        m.refine(&block, &tokens[1..], &[true; 3], 0.5).map(drop),
        "image tokens",
    );
    is_input(
        m.refine(&short, &tokens, &[true; 3], 0.5).map(drop),
        "anchor",
    );
    is_input(
        m.refine(&block, &tokens, &[true; 3], f32::INFINITY)
            .map(drop),
        "δ",
    );
    let mut no_adapter = ModelConfig::tiny();
    no_adapter.adapter = None;
    let w2 = HostWeights::random(&no_adapter, 1).unwrap();
    is_input(
        RefModel::new(&w2)
            .refine(&block, &tokens, &[true; 3], 0.5)
            .map(drop),
        "adapter",
    );

    // A missing weight is a tensor error naming it.
    let mut w3 = tiny_weights(12);
    w3.tensors
        .remove(&format!("{VLM}.layers.0.mlp.up_proj.weight"));
    match RefModel::new(&w3).prefill(&x, &valid, &[], &[]) {
        Err(EngineError::Tensor { tensor, .. }) => assert!(tensor.contains("layers.0.mlp.up_proj")),
        Err(e) => panic!("expected a tensor error, got {e}"),
        Ok(_) => panic!("expected a tensor error, got a result"),
    }
}

// ------------------------------------------------ dense cross-checks, written out

fn f64s(x: &[f32]) -> Vec<f64> {
    x.iter().map(|&v| v as f64).collect()
}

/// `x · Wᵀ (+ b)`, `x` `[rows, inp]`, `W` `[out, inp]`.
fn matmul(x: &[f64], w: &[f32], b: Option<&[f32]>, inp: usize, out: usize) -> Vec<f64> {
    let rows = x.len() / inp;
    let mut y = vec![0.0; rows * out];
    for r in 0..rows {
        for o in 0..out {
            let mut s = b.map_or(0.0, |b| b[o] as f64);
            for i in 0..inp {
                s += x[r * inp + i] * w[o * inp + i] as f64;
            }
            y[r * out + o] = s;
        }
    }
    y
}

fn rmsnorm(
    x: &[f64],
    scale: &dyn Fn(usize) -> f64,
    shift: &dyn Fn(usize) -> f64,
    width: usize,
) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (row, out) in x.chunks(width).zip(y.chunks_mut(width)) {
        let r = 1.0 / (row.iter().map(|v| v * v).sum::<f64>() / width as f64 + 1e-6).sqrt();
        for j in 0..width {
            out[j] = row[j] * r * (1.0 + scale(j)) + shift(j);
        }
    }
    y
}

fn rotate_half(x: &[f64], pos: usize, theta: f64) -> Vec<f64> {
    let dh = x.len();
    let half = dh / 2;
    let mut y = vec![0.0; dh];
    for i in 0..half {
        let a = pos as f64 / theta.powf(2.0 * i as f64 / dh as f64);
        y[i] = x[i] * a.cos() - x[i + half] * a.sin();
        y[i + half] = x[i + half] * a.cos() + x[i] * a.sin();
    }
    y
}

fn gelu(v: f64) -> f64 {
    0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh())
}

fn silu(v: f64) -> f64 {
    v / (1.0 + (-v).exp())
}

/// One key of a dense attention: raw key and value rows (all KV heads) and
/// its position.
struct Key {
    k: Vec<f64>,
    v: Vec<f64>,
    pos: usize,
}

/// Dense attention for one query token `q` (all heads) at `pos` over `keys`:
/// returns the output (all heads) and adds the per-key probabilities summed
/// over heads into `acc`.
#[allow(clippy::too_many_arguments)]
fn dense_attend(
    q: &[f64],
    pos: usize,
    keys: &[&Key],
    nh: usize,
    nkv: usize,
    dh: usize,
    theta: f64,
    acc: &mut [f64],
) -> Vec<f64> {
    let mut out = vec![0.0; nh * dh];
    for h in 0..nh {
        let g = h / (nh / nkv);
        let qr = rotate_half(&q[h * dh..(h + 1) * dh], pos, theta);
        let s: Vec<f64> = keys
            .iter()
            .map(|k| {
                let kr = rotate_half(&k.k[g * dh..(g + 1) * dh], k.pos, theta);
                qr.iter().zip(&kr).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt()
            })
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
        for (i, k) in keys.iter().enumerate() {
            let p = (s[i] - m).exp() / z;
            acc[i] += p;
            for d in 0..dh {
                out[h * dh + d] += p * k.v[g * dh + d];
            }
        }
    }
    out
}

fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * scale,
            "{what}[{i}]: {g} vs {w} (scale {scale})"
        );
    }
}

/// Layer 0 of the prefill written out densely (RMSNorm, projections, RoPE at
/// compact positions, softmax over the view and the valid own tokens, o_proj,
/// GeGLU) must give the prefill's stored K/V of layers 0 and 1 and its ā of
/// layer 0.
#[test]
fn prefill_attention_matches_a_dense_computation() {
    let w = tiny_weights(13);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let g = &cfg.vlm;
    let (p, wd, kv, nh, nkv, dh) = (
        cfg.block_len(),
        g.width,
        cfg.kv_width(),
        g.heads,
        g.kv_heads,
        g.head_dim,
    );
    let history = [slow_block(&m, &[1, 2, 3], &[true, true, false], 3, &[], &[]).block];
    let view: Vec<_> = history[0]
        .complete_view(0)
        .into_iter()
        .filter(|&(_, s)| s % 3 != 1)
        .collect();
    let tokens = m.siglip(&images(&cfg, &[4, 5, 6])).unwrap();
    let xin = m.block_embeddings(&tokens, &prompt(&cfg, 6)).unwrap();
    let valid = m.block_validity(&[false, true, true], 6);
    let out = m.prefill(&xin, &valid, &history, &view).unwrap();

    let t = |name: String| &w.get(&name).unwrap().data;
    let l0 = format!("{VLM}.layers.0");
    let x = f64s(&xin);
    let nw = t(format!("{l0}.input_layernorm.weight"));
    let y = rmsnorm(&x, &|j| nw[j] as f64, &|_| 0.0, wd);
    let q = matmul(
        &y,
        t(format!("{l0}.self_attn.q_proj.weight")),
        None,
        wd,
        nh * dh,
    );
    let k = matmul(&y, t(format!("{l0}.self_attn.k_proj.weight")), None, wd, kv);
    let v = matmul(&y, t(format!("{l0}.self_attn.v_proj.weight")), None, wd, kv);
    assert_close("layer 0 raw K", &f64s(&out.block.k[0]), &k, 1e-5);
    assert_close("layer 0 raw V", &f64s(&out.block.v[0]), &v, 1e-5);

    let mut keys: Vec<Key> = view
        .iter()
        .enumerate()
        .map(|(i, &(b, s))| Key {
            k: f64s(&history[b].k[0][s * kv..(s + 1) * kv]),
            v: f64s(&history[b].v[0][s * kv..(s + 1) * kv]),
            pos: i,
        })
        .collect();
    let own: Vec<usize> = (0..p).filter(|&s| valid[s]).collect();
    for (rank, &s) in own.iter().enumerate() {
        keys.push(Key {
            k: k[s * kv..(s + 1) * kv].to_vec(),
            v: v[s * kv..(s + 1) * kv].to_vec(),
            pos: view.len() + rank,
        });
    }
    let key_refs: Vec<&Key> = keys.iter().collect();
    let mut acc = vec![0.0; keys.len()];
    let mut att = vec![0.0; p * nh * dh];
    for (rank, &s) in own.iter().enumerate() {
        let o = dense_attend(
            &q[s * nh * dh..(s + 1) * nh * dh],
            view.len() + rank,
            &key_refs,
            nh,
            nkv,
            dh,
            g.rope_theta,
            &mut acc,
        );
        att[s * nh * dh..(s + 1) * nh * dh].copy_from_slice(&o);
    }
    let n = (nh * own.len()) as f64;
    let want_view: Vec<f64> = acc[..view.len()].iter().map(|a| a / n).collect();
    let mut want_block = vec![0.0; p];
    for (i, &s) in own.iter().enumerate() {
        want_block[s] = acc[view.len() + i] / n;
    }
    assert_close("layer 0 ā of the view", &out.abar_view[0], &want_view, 1e-5);
    assert_close(
        "layer 0 ā of the block",
        &out.abar_block[0],
        &want_block,
        1e-5,
    );

    let mut h = x.clone();
    let o = matmul(
        &att,
        t(format!("{l0}.self_attn.o_proj.weight")),
        None,
        nh * dh,
        wd,
    );
    h.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
    let pw = t(format!("{l0}.post_attention_layernorm.weight"));
    let y = rmsnorm(&h, &|j| pw[j] as f64, &|_| 0.0, wd);
    let gate = matmul(&y, t(format!("{l0}.mlp.gate_proj.weight")), None, wd, g.mlp);
    let up = matmul(&y, t(format!("{l0}.mlp.up_proj.weight")), None, wd, g.mlp);
    let act: Vec<f64> = gate.iter().zip(&up).map(|(a, b)| gelu(*a) * b).collect();
    let down = matmul(
        &act,
        t(format!("{l0}.mlp.down_proj.weight")),
        None,
        g.mlp,
        wd,
    );
    h.iter_mut().zip(&down).for_each(|(a, b)| *a += b);
    let l1 = format!("{VLM}.layers.1");
    let nw = t(format!("{l1}.input_layernorm.weight"));
    let y = rmsnorm(&h, &|j| nw[j] as f64, &|_| 0.0, wd);
    let k1 = matmul(&y, t(format!("{l1}.self_attn.k_proj.weight")), None, wd, kv);
    let v1 = matmul(&y, t(format!("{l1}.self_attn.v_proj.weight")), None, wd, kv);
    assert_close("layer 1 raw K", &f64s(&out.block.k[1]), &k1, 1e-4);
    assert_close("layer 1 raw V", &f64s(&out.block.v[1]), &v1, 1e-4);
}

/// Layer 0 of the expert written out densely (time MLP, adaptive RMSNorm,
/// the state-token mask, compact positions after the view) must give the
/// velocity's ā of layer 0.
#[test]
fn expert_attention_matches_a_dense_computation() {
    let w = tiny_weights(14);
    let m = RefModel::new(&w);
    let cfg = m.config().clone();
    let e = &cfg.expert;
    let (we, kv, nh, nkv, dh, d, hz) = (
        e.width,
        cfg.kv_width(),
        e.heads,
        e.kv_heads,
        e.head_dim,
        cfg.action_dim,
        cfg.action_horizon,
    );
    let b0 = slow_block(&m, &[1, 2, 3], &[true, false, true], 4, &[], &[]).block;
    let v0 = b0.complete_view(0);
    let b1 = slow_block(
        &m,
        &[4, 5, 6],
        &[true, true, true],
        7,
        std::slice::from_ref(&b0),
        &v0,
    )
    .block;
    let blocks = [b0, b1];
    let mut view: Vec<_> = blocks[0].complete_view(0).into_iter().step_by(2).collect();
    view.extend(blocks[1].complete_view(1));
    let cond = Condition {
        blocks: &blocks,
        view: &view,
    };
    let (xa, state, tau) = (normal(3, hz * d), uniform(4, d), 0.3f32);
    let out = m.velocity(&xa, tau, &state, &cond).unwrap();

    let t = |name: &str| &w.get(name).unwrap().data;
    let half = we / 2;
    let mut emb = vec![0.0; we];
    for i in 0..half {
        let period = 4e-3 * (4.0f64 / 4e-3).powf(i as f64 / (half - 1) as f64);
        let a = 2.0 * std::f64::consts::PI * tau as f64 / period;
        emb[i] = a.sin();
        emb[half + i] = a.cos();
    }
    let c1: Vec<f64> = matmul(
        &emb,
        t("time_mlp_in.weight"),
        Some(t("time_mlp_in.bias")),
        we,
        we,
    )
    .into_iter()
    .map(silu)
    .collect();
    let c: Vec<f64> = matmul(
        &c1,
        t("time_mlp_out.weight"),
        Some(t("time_mlp_out.bias")),
        we,
        we,
    )
    .into_iter()
    .map(silu)
    .collect();
    let mut x = matmul(
        &f64s(&state),
        t("state_proj.weight"),
        Some(t("state_proj.bias")),
        d,
        we,
    );
    x.extend(matmul(
        &f64s(&xa),
        t("action_in_proj.weight"),
        Some(t("action_in_proj.bias")),
        d,
        we,
    ));
    let l0 = format!("{EXPERT}.layers.0");
    let md = matmul(
        &c,
        t(&format!("{l0}.input_layernorm.dense.weight")),
        Some(t(&format!("{l0}.input_layernorm.dense.bias"))),
        we,
        3 * we,
    );
    let y = rmsnorm(&x, &|j| md[j], &|j| md[we + j], we);
    let q = matmul(
        &y,
        t(&format!("{l0}.self_attn.q_proj.weight")),
        None,
        we,
        nh * dh,
    );
    let k = matmul(
        &y,
        t(&format!("{l0}.self_attn.k_proj.weight")),
        None,
        we,
        kv,
    );
    let v = matmul(
        &y,
        t(&format!("{l0}.self_attn.v_proj.weight")),
        None,
        we,
        kv,
    );

    let n = hz + 1;
    let mut keys: Vec<Key> = view
        .iter()
        .enumerate()
        .map(|(i, &(b, s))| Key {
            k: f64s(&blocks[b].k[0][s * kv..(s + 1) * kv]),
            v: f64s(&blocks[b].v[0][s * kv..(s + 1) * kv]),
            pos: i,
        })
        .collect();
    for j in 0..n {
        keys.push(Key {
            k: k[j * kv..(j + 1) * kv].to_vec(),
            v: v[j * kv..(j + 1) * kv].to_vec(),
            pos: view.len() + j,
        });
    }
    let mut acc = vec![0.0; keys.len()];
    for j in 0..n {
        // The state token (j = 0) sees the view and itself; actions see everything.
        let visible: Vec<&Key> = keys
            .iter()
            .take(view.len() + if j == 0 { 1 } else { n })
            .collect();
        let mut a = vec![0.0; visible.len()];
        dense_attend(
            &q[j * nh * dh..(j + 1) * nh * dh],
            view.len() + j,
            &visible,
            nh,
            nkv,
            dh,
            cfg.vlm.rope_theta,
            &mut a,
        );
        acc.iter_mut().zip(&a).for_each(|(s, x)| *s += x);
    }
    let want: Vec<f64> = acc[..view.len()]
        .iter()
        .map(|a| a / (nh * n) as f64)
        .collect();
    assert_close("expert layer 0 ā of the view", &out.abar[0], &want, 1e-5);
}
