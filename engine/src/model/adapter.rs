//! The dynamic feature adapter (SPEC §6): from the current images' SigLIP
//! tokens and the *complete* slow anchor block, the refined block `Z̃_t`,
//! written straight into a fast-memory slot.
//!
//! `Enc` (obs_proj + camera embedding, the δ token after the visual tokens,
//! two pre-LN context layers with tokens of unavailable cameras masked as
//! keys) → `Pool` (learned queries attend to the context) → per VLM layer the
//! editor on the anchor's raw K/V (`R` over valid slots, `Dl` back over the
//! queries, the head MLP) whose last linear layer is fused with the gated
//! residual `K + tanh(g_K)·ΔK`, `V + tanh(g_V)·ΔV` (zero at invalid slots).
//!
//! Constant terms are folded when the adapter is built: `camera_embed[c] +
//! obs_proj.bias` per visual row, `delta_mlp.fc2.bias + delta_embed`, and
//! the pooler's query projection `q_proj(queries)` (its input is a weight).

use d2vla_kernels::gemm::{Epilogue, KvResidual, OutSlice};
use d2vla_kernels::{elementwise, kv_residual, mha, Tensor};

use super::parts::{
    mha_args, EncoderLayer, EncoderScratch, GeluMlp, LayerNorm, Linear, Segments, ADAPTER_NAMES,
};
use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};

/// Words of the adapter's slot table.
const OUT: u32 = 0;
const ANCHOR: u32 = 1;

pub struct Adapter {
    /// `δ = (t − t_s)/V`, as `[1, 4]` = (δ, 0, 0, 0).
    pub delta: Tensor,
    /// Context validity u32 `[C·T + 1]`: visual tokens of cameras available
    /// in the current call, and the δ token (always valid).
    pub context_valid: Tensor,
    /// The anchor's slot validity u32 `[P]` (`Λ`).
    pub anchor_valid: Tensor,
    /// u32 `[2]`: the FIFO slot the refined block goes into ([`OUT`]) and
    /// the anchor's slot ([`ANCHOR`]), set with the inputs: one recording
    /// serves every pair.
    slot_table: Tensor,
    /// Slots of the anchor's ring and of the FIFO.
    rings: (usize, usize),
    pass: Pass,
    folded: Folded,
    scratch: AdapterScratch,
}

/// Constant terms folded when the adapter is built.
struct Folded {
    /// `camera_embed[c] + obs_proj.bias` per visual row, `[C·T, d_a]`.
    camera_rows: Tensor,
    /// `delta_mlp.fc2.bias + delta_embed`, `[d_a]`.
    delta_bias: Tensor,
    /// `delta_mlp.fc1.weight` padded from K = 1 to K = 4 (δ, 0, 0, 0), so
    /// the GEMM reads X as vec4 rows (lavapipe grows host memory by ~2 MB
    /// per dispatch of the scalar-X GEMM path that K = 1 would take).
    delta_fc1: Linear,
    /// The pooler's queries projected, `q_proj(queries)` `[nq, d_a]`.
    pool_q: Tensor,
}

impl Folded {
    fn new(model: &Model) -> Result<Self> {
        let (cfg, gpu) = (&model.config, model.gpu());
        let da = adapter_config(model)?.width;
        let host = |n: &str| -> Result<Vec<f32>> { Ok(model.w(n)?.to_vec(gpu)?) };
        let (cam, obs_b) = (
            host("adapter.camera_embed")?,
            host("adapter.obs_proj.bias")?,
        );
        let t = cfg.tokens_per_camera();
        let mut rows = Vec::with_capacity(cfg.cameras * t * da);
        for ci in 0..cfg.cameras {
            let row: Vec<f32> = (0..da).map(|j| cam[ci * da + j] + obs_b[j]).collect();
            for _ in 0..t {
                rows.extend_from_slice(&row);
            }
        }
        let (fc2_b, d_emb) = (
            host("adapter.delta_mlp.fc2.bias")?,
            host("adapter.delta_embed")?,
        );
        let delta_bias: Vec<f32> = fc2_b.iter().zip(&d_emb).map(|(a, b)| a + b).collect();
        let fc1_w4: Vec<f32> = host("adapter.delta_mlp.fc1.weight")?
            .iter()
            .flat_map(|&v| [v, 0.0, 0.0, 0.0])
            .collect();
        // q_proj(queries) once, by the GEMM every call would have run.
        let queries = model.w("adapter.pool.queries")?;
        let pool_q = model.f32(&[queries.shape()[0], da])?;
        let q_proj = Linear::load(model, "adapter.pool.attn.q_proj")?;
        let mut setup = Pass::default();
        setup.extend(q_proj.record(&model.kernels, queries, Epilogue::None, &pool_q)?);
        setup.run(gpu)?;
        Ok(Folded {
            pool_q,
            camera_rows: Tensor::from_f32(gpu, &[cfg.cameras * t, da], &rows)?,
            delta_bias: Tensor::from_f32(gpu, &[da], &delta_bias)?,
            delta_fc1: Linear {
                weight: Tensor::weight(gpu, [da, 4], model.weights.matmul_dtype, &fc1_w4)?,
                bias: Some(model.w("adapter.delta_mlp.fc1.bias")?.clone()),
            },
        })
    }

    fn bytes(&self) -> u64 {
        self.camera_rows.bytes()
            + self.delta_bias.bytes()
            + self.delta_fc1.weight.bytes()
            + self.pool_q.bytes()
    }
}

/// The adapter's buffers besides its inputs: the context stream and its
/// layer scratch, the pooled queries, and the editor's per-layer rows.
struct AdapterScratch {
    /// The context `[C·T + 1, d_a]`: visual rows, then the δ token.
    ctx: Tensor,
    context: EncoderScratch,
    /// δ's hidden row `[1, d_a]`.
    d1: Tensor,
    /// Query rows `[nq, d_a]`: projections, pooled attention, `Z`, its norm, its MLP.
    qp: Tensor,
    pa: Tensor,
    z: Tensor,
    zh: Tensor,
    zm: Tensor,
    /// The anchor's raw K (then V) `[P, kv]`, normed, projected to `K̃`, `Ṽ`.
    ka: Tensor,
    kn: Tensor,
    kt: Tensor,
    vt: Tensor,
    /// `R` `[nq, d_a]`, `Dl` `[P, d_a]`, the head's norm and MLP rows.
    r: Tensor,
    dl: Tensor,
    hn: Tensor,
    hm: Tensor,
}

impl AdapterScratch {
    fn new(model: &Model) -> Result<Self> {
        let cfg = &model.config;
        let a = adapter_config(model)?;
        let (da, p, kv, nq) = (a.width, cfg.block_len(), cfg.kv_width(), a.queries);
        let n_ctx = cfg.cameras * cfg.tokens_per_camera() + 1;
        Ok(AdapterScratch {
            ctx: model.f32(&[n_ctx, da])?,
            context: EncoderScratch::new(model, n_ctx, da, a.mlp)?,
            d1: model.f32(&[1, da])?,
            qp: model.f32(&[nq, da])?,
            pa: model.f32(&[nq, da])?,
            z: model.f32(&[nq, da])?,
            zh: model.f32(&[nq, da])?,
            zm: model.f32(&[nq, a.mlp])?,
            ka: model.f32(&[p, kv])?,
            kn: model.f32(&[p, kv])?,
            kt: model.f32(&[p, da])?,
            vt: model.f32(&[p, da])?,
            r: model.f32(&[nq, da])?,
            dl: model.f32(&[p, da])?,
            hn: model.f32(&[p, da])?,
            hm: model.f32(&[p, a.mlp])?,
        })
    }

    fn bytes(&self) -> u64 {
        let rows = [
            &self.ctx, &self.d1, &self.qp, &self.pa, &self.z, &self.zh, &self.zm, &self.ka,
            &self.kn, &self.kt, &self.vt, &self.r, &self.dl, &self.hn, &self.hm,
        ];
        rows.iter().map(|t| t.bytes()).sum::<u64>() + self.context.bytes()
    }
}

fn adapter_config(model: &Model) -> Result<&crate::config::AdapterConfig> {
    model
        .config
        .adapter
        .as_ref()
        .ok_or_else(|| EngineError::Config("the checkpoint has no adapter".into()))
}

/// `Pool`: learned queries attend to the context, `Z = Hq + mlp(norm(Hq))`.
struct Pool {
    queries: Tensor,
    /// `k_proj | v_proj` joined ([`super::weights::joined_name`]).
    kv_proj: Linear,
    o_proj: Linear,
    norm: LayerNorm,
    mlp: GeluMlp,
}

impl Pool {
    fn load(model: &Model) -> Result<Self> {
        let proj = |p: &str| Linear::load(model, &format!("adapter.pool.attn.{p}"));
        Ok(Pool {
            queries: model.w("adapter.pool.queries")?.clone(),
            kv_proj: proj("kv")?,
            o_proj: proj("o_proj")?,
            norm: LayerNorm::load(model, "adapter.pool.norm")?,
            mlp: GeluMlp::load(model, "adapter.pool.mlp")?,
        })
    }
}

/// The editor of one VLM layer: `R` over the anchor's valid slots, `Dl`
/// back over the queries, and the head whose `fc2` is fused with the gated
/// KV residual.
struct Editor {
    q_norm: LayerNorm,
    q_proj: Linear,
    k_norm: LayerNorm,
    k_proj: Linear,
    v_norm: LayerNorm,
    v_proj: Linear,
    head_norm: LayerNorm,
    head_fc1: Linear,
    head_fc2: Linear,
    gate_k: f32,
    gate_v: f32,
}

impl Editor {
    fn load(model: &Model, l: usize) -> Result<Self> {
        let pre = format!("adapter.editor.layers.{l}");
        let ln = |n: &str| LayerNorm::load(model, &format!("{pre}.{n}"));
        let lin = |n: &str| Linear::load(model, &format!("{pre}.{n}"));
        Ok(Editor {
            q_norm: ln("q_norm")?,
            q_proj: lin("q_proj")?,
            k_norm: ln("k_norm")?,
            k_proj: lin("k_proj")?,
            v_norm: ln("v_norm")?,
            v_proj: lin("v_proj")?,
            head_norm: ln("head.norm")?,
            head_fc1: lin("head.fc1")?,
            head_fc2: lin("head.fc2")?,
            gate_k: model.weights.scalar(&format!("{pre}.gate_k"))?,
            gate_v: model.weights.scalar(&format!("{pre}.gate_v"))?,
        })
    }
}

impl Adapter {
    /// Records, once, the refinement of an `anchor_ring` slot into an
    /// `out_ring` slot (both chosen per call by [`Adapter::set_inputs`]),
    /// from `image_tokens` (`[C·T, W_vlm]`).
    pub fn new(
        model: &Model,
        image_tokens: &Tensor,
        anchor_ring: &KvRing,
        out_ring: &KvRing,
    ) -> Result<Self> {
        let cfg = &model.config;
        let n_img = cfg.cameras * cfg.tokens_per_camera();
        adapter_config(model)?;
        if image_tokens.shape() != [n_img, cfg.vlm.width] {
            return Err(EngineError::Input(format!(
                "image tokens must be [{n_img}, {}], got {:?}",
                cfg.vlm.width,
                image_tokens.shape()
            )));
        }
        let mut ad = Adapter {
            delta: model.f32(&[1, 4])?,
            context_valid: model.u32(&[n_img + 1])?,
            anchor_valid: model.u32(&[cfg.block_len()])?,
            slot_table: model.u32(&[2])?,
            rings: (anchor_ring.slots, out_ring.slots),
            pass: Pass::default(),
            folded: Folded::new(model)?,
            scratch: AdapterScratch::new(model)?,
        };
        let mut pass = ad.record_enc(model, image_tokens)?;
        pass.append(ad.record_pool(model)?);
        for l in 0..cfg.vlm.depth {
            pass.append(ad.record_editor(model, l, anchor_ring, out_ring)?);
        }
        ad.pass = pass;
        Ok(ad)
    }

    /// `Enc`: the visual rows (obs_proj onto the folded camera rows) and the
    /// δ token, then the pre-LN context layers, unavailable cameras masked.
    fn record_enc(&self, model: &Model, image_tokens: &Tensor) -> Result<Pass> {
        let (cfg, k) = (&model.config, &model.kernels);
        let a = adapter_config(model)?;
        let (s, f, da) = (&self.scratch, &self.folded, a.width);
        let n_img = cfg.cameras * cfg.tokens_per_camera();
        let mut pass = Pass::default();
        pass.push(elementwise::copy(
            k,
            &f.camera_rows,
            0,
            &s.ctx,
            0,
            n_img * da,
        )?);
        let visual = OutSlice {
            tensor: &s.ctx,
            offset: 0.into(),
            stride: da,
        };
        let obs_proj = Linear::load_no_bias(model, "adapter.obs_proj")?;
        pass.extend(obs_proj.record_into(k, image_tokens, Epilogue::Residual, visual)?);
        pass.extend(
            f.delta_fc1
                .record(k, &self.delta, Epilogue::GeluTanh, &s.d1)?,
        );
        let delta_token = OutSlice {
            tensor: &s.ctx,
            offset: (n_img * da).into(),
            stride: da,
        };
        let delta_fc2 = Linear {
            weight: model.w("adapter.delta_mlp.fc2.weight")?.clone(),
            bias: Some(f.delta_bias.clone()),
        };
        pass.extend(delta_fc2.record_into(k, &s.d1, Epilogue::None, delta_token)?);
        let shape = Segments {
            segments: 1,
            rows: n_img + 1,
            heads: a.heads,
        };
        for i in 0..a.context_layers {
            let layer = EncoderLayer::load(
                model,
                &format!("adapter.context.layers.{i}"),
                &ADAPTER_NAMES,
            )?;
            pass.extend(layer.record(
                model,
                &s.ctx,
                shape,
                Some(&self.context_valid),
                &s.context,
            )?);
        }
        Ok(pass)
    }

    /// `Pool`: `Hq = queries + Attn(queries, context)`, `Z = Hq + mlp(norm(Hq))`.
    fn record_pool(&self, model: &Model) -> Result<Pass> {
        let k = &model.kernels;
        let a = adapter_config(model)?;
        let (s, pool) = (&self.scratch, Pool::load(model)?);
        let c = &s.context;
        let (nq, n_ctx) = (a.queries, s.ctx.shape()[0]);
        let mut pass = Pass::default();
        // K | V of the context into the first 2·d_a columns of the context
        // layers' (now free) Q|K|V scratch.
        let da = a.width;
        let kv = OutSlice {
            tensor: &c.qkv,
            offset: 0.into(),
            stride: 3 * da,
        };
        pass.extend(pool.kv_proj.record_into(k, &s.ctx, Epilogue::None, kv)?);
        let mut args = mha_args(
            &self.folded.pool_q,
            &c.qkv,
            &c.qkv,
            Some(&self.context_valid),
            1,
            nq,
            n_ctx,
            a.heads,
            da,
            &s.pa,
        );
        (args.k_stride, args.v_stride, args.v_offset) = (3 * da, 3 * da, da.into());
        pass.push(mha::mha(k, &args)?);
        pass.push(elementwise::copy(
            k,
            &pool.queries,
            0,
            &s.z,
            0,
            nq * a.width,
        )?);
        pass.extend(pool.o_proj.record(k, &s.pa, Epilogue::Residual, &s.z)?);
        pass.push(pool.norm.record(k, &s.z, model.eps(), &s.zh)?);
        pass.extend(pool.mlp.record(k, &s.zh, &s.zm, Epilogue::Residual, &s.z)?);
        Ok(pass)
    }

    /// The editor of VLM layer `l` on the anchor's raw K/V: `R = softmax over
    /// valid slots (Q̃K̃ᵀ/√d)·Ṽ`, `Dl = softmax over queries (K̃Rᵀ/√d)·R`, the
    /// head, and its `fc2` fused with `K + tanh(g_K)·ΔK`, `V + tanh(g_V)·ΔV`
    /// into the FIFO slot.
    fn record_editor(
        &self,
        model: &Model,
        l: usize,
        anchor_ring: &KvRing,
        out_ring: &KvRing,
    ) -> Result<Pass> {
        let (cfg, k, eps) = (&model.config, &model.kernels, model.eps());
        let a = adapter_config(model)?;
        let (s, ed, table) = (&self.scratch, Editor::load(model, l)?, &self.slot_table);
        let (p, kv, nq, da) = (cfg.block_len(), cfg.kv_width(), a.queries, a.width);
        let anchor = &anchor_ring.layers[l];
        let (anchor_k, anchor_v) = (
            anchor_ring.k_at(table, ANCHOR),
            anchor_ring.v_at(table, ANCHOR),
        );
        let mut pass = Pass::default();
        pass.push(ed.q_norm.record(k, &s.z, eps, &s.zh)?);
        pass.extend(ed.q_proj.record(k, &s.zh, Epilogue::None, &s.qp)?);
        for (offset, norm, proj, out) in [
            (anchor_k, &ed.k_norm, &ed.k_proj, &s.kt),
            (anchor_v, &ed.v_norm, &ed.v_proj, &s.vt),
        ] {
            pass.push(elementwise::copy_at(
                k,
                anchor,
                offset,
                &s.ka,
                0.into(),
                p * kv,
            )?);
            pass.push(norm.record(k, &s.ka, eps, &s.kn)?);
            pass.extend(proj.record(k, &s.kn, Epilogue::None, out)?);
        }
        let r = mha_args(
            &s.qp,
            &s.kt,
            &s.vt,
            Some(&self.anchor_valid),
            1,
            nq,
            p,
            1,
            da,
            &s.r,
        );
        pass.push(mha::mha(k, &r)?);
        pass.push(mha::mha(
            k,
            &mha_args(&s.kt, &s.r, &s.r, None, 1, p, nq, 1, da, &s.dl),
        )?);
        pass.push(ed.head_norm.record(k, &s.dl, eps, &s.hn)?);
        pass.extend(ed.head_fc1.record(k, &s.hn, Epilogue::GeluTanh, &s.hm)?);
        let residual = KvResidual {
            anchor,
            anchor_k_offset: anchor_k,
            anchor_v_offset: anchor_v,
            valid: &self.anchor_valid,
            gate_k: ed.gate_k,
            gate_v: ed.gate_v,
            out_k_offset: out_ring.k_at(table, OUT),
            out_v_offset: out_ring.v_at(table, OUT),
        };
        let fc2 = &ed.head_fc2;
        pass.extend(kv_residual::kv_residual(
            k,
            &s.hm,
            &fc2.weight,
            fc2.bias.as_ref(),
            residual,
            &out_ring.layers[l],
        )?);
        Ok(pass)
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.delta.bytes()
            + self.context_valid.bytes()
            + self.anchor_valid.bytes()
            + self.slot_table.bytes()
            + self.folded.bytes()
            + self.scratch.bytes()
    }
    /// Writes the call's inputs: the (anchor slot, FIFO slot) pair, δ, the
    /// current cameras' availability and the anchor's validity.
    pub fn set_inputs(
        &self,
        model: &Model,
        (anchor_slot, out_slot): (usize, usize),
        delta: f32,
        camera_available: &[bool],
        anchor_valid: &[bool],
    ) -> Result<()> {
        let cfg = &model.config;
        if camera_available.len() != cfg.cameras {
            return Err(EngineError::Input(format!(
                "{} camera flags for {} cameras",
                camera_available.len(),
                cfg.cameras
            )));
        }
        if anchor_valid.len() != cfg.block_len() {
            return Err(EngineError::Input(format!(
                "anchor validity has {} slots, the block has {}",
                anchor_valid.len(),
                cfg.block_len()
            )));
        }
        if !delta.is_finite() {
            return Err(EngineError::Input(format!("δ = {delta} is not finite")));
        }
        let (anchors, outs) = self.rings;
        if anchor_slot >= anchors || out_slot >= outs {
            return Err(EngineError::Internal(format!(
                "slots {anchor_slot} → {out_slot} out of range (rings of {anchors} and {outs})"
            )));
        }
        let t = cfg.tokens_per_camera();
        let mut ctx: Vec<u32> = camera_available
            .iter()
            .flat_map(|&on| std::iter::repeat_n(on as u32, t))
            .collect();
        ctx.push(1);
        self.delta.write_f32(model.gpu(), &[delta, 0.0, 0.0, 0.0])?;
        self.context_valid.write_u32(model.gpu(), &ctx)?;
        self.anchor_valid.write_u32(
            model.gpu(),
            &anchor_valid.iter().map(|&v| v as u32).collect::<Vec<_>>(),
        )?;
        let mut words = [0; 2];
        words[OUT as usize] = out_slot as u32;
        words[ANCHOR as usize] = anchor_slot as u32;
        self.slot_table.write_u32(model.gpu(), &words)?;
        Ok(())
    }

    pub fn run(&self, model: &Model) -> Result<()> {
        self.pass.run(model.gpu())
    }

    /// The recorded dispatches, for a larger pass.
    pub fn dispatch_list(&self) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.pass.dispatches.iter()
    }

    /// Dispatches per run.
    pub fn dispatches(&self) -> usize {
        self.pass.len()
    }
}
