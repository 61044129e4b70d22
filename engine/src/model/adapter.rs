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
//! obs_proj.bias` per visual row, and `delta_mlp.fc2.bias + delta_embed`.

use d2vla_kernels::gemm::{self, Epilogue, KvResidual, OutSlice};
use d2vla_kernels::mha::{self, MhaArgs};
use d2vla_kernels::{elementwise, kv_residual, norm, Tensor};

use super::{KvRing, Model, Pass};
use crate::error::{EngineError, Result};

pub struct Adapter {
    /// `δ = (t − t_s)/V`, as `[1, 4]` = (δ, 0, 0, 0).
    pub delta: Tensor,
    /// Context validity u32 `[C·T + 1]`: visual tokens of cameras available
    /// in the current call, and the δ token (always valid).
    pub context_valid: Tensor,
    /// The anchor's slot validity u32 `[P]` (`Λ`).
    pub anchor_valid: Tensor,
    pub anchor_slot: usize,
    pub out_slot: usize,
    pass: Pass,
    _scratch: Vec<Tensor>,
}

#[allow(clippy::too_many_arguments)]
fn attend<'a>(
    q: &'a Tensor,
    k: &'a Tensor,
    v: &'a Tensor,
    key_valid: Option<&'a Tensor>,
    nq: usize,
    nk: usize,
    heads: usize,
    width: usize,
    out: &'a Tensor,
) -> MhaArgs<'a> {
    let dh = width / heads;
    MhaArgs {
        q,
        q_offset: 0.into(),
        q_stride: width,
        k,
        k_offset: 0.into(),
        k_stride: width,
        v,
        v_offset: 0.into(),
        v_stride: width,
        key_valid,
        segments: 1,
        nq,
        nk,
        heads,
        head_dim: dh,
        scale: 1.0 / (dh as f32).sqrt(),
        out,
        out_offset: 0.into(),
        out_stride: width,
    }
}

impl Adapter {
    /// Records the refinement of `anchor_ring` slot `anchor_slot` into
    /// `out_ring` slot `out_slot`, from `image_tokens` (`[C·T, W_vlm]`).
    pub fn new(
        model: &Model,
        image_tokens: &Tensor,
        anchor_ring: &KvRing,
        anchor_slot: usize,
        out_ring: &KvRing,
        out_slot: usize,
    ) -> Result<Self> {
        Self::build(
            model,
            image_tokens,
            anchor_ring,
            anchor_slot,
            out_ring,
            out_slot,
            None,
        )
    }

    /// The same adapter for another (anchor slot, FIFO slot) pair, sharing
    /// `other`'s buffers (inputs, constants, scratch): only one runs at a
    /// time, so an episode keeps one set for all its pairs.
    pub fn sharing(
        other: &Adapter,
        model: &Model,
        image_tokens: &Tensor,
        anchor_ring: &KvRing,
        anchor_slot: usize,
        out_ring: &KvRing,
        out_slot: usize,
    ) -> Result<Self> {
        Self::build(
            model,
            image_tokens,
            anchor_ring,
            anchor_slot,
            out_ring,
            out_slot,
            Some(other),
        )
    }

    fn build(
        model: &Model,
        image_tokens: &Tensor,
        anchor_ring: &KvRing,
        anchor_slot: usize,
        out_ring: &KvRing,
        out_slot: usize,
        share: Option<&Adapter>,
    ) -> Result<Self> {
        let cfg = &model.config;
        let k = &model.kernels;
        let gpu = model.gpu();
        let a = cfg
            .adapter
            .as_ref()
            .ok_or_else(|| EngineError::Config("the checkpoint has no adapter".into()))?;
        let (c, t, wv) = (cfg.cameras, cfg.tokens_per_camera(), cfg.vlm.width);
        let (da, p, kv) = (a.width, cfg.block_len(), cfg.kv_width());
        let n_img = c * t;
        let n_ctx = n_img + 1;
        if image_tokens.shape() != [n_img, wv] {
            return Err(EngineError::Input(format!(
                "image tokens must be [{n_img}, {wv}], got {:?}",
                image_tokens.shape()
            )));
        }
        if anchor_slot >= anchor_ring.slots || out_slot >= out_ring.slots {
            return Err(EngineError::Input(format!(
                "slots {anchor_slot} → {out_slot} out of range (rings of {} and {})",
                anchor_ring.slots, out_ring.slots
            )));
        }
        let w = |n: &str| model.w(n);
        let lin = |n: &str| -> Result<(&Tensor, &Tensor)> {
            Ok((w(&format!("{n}.weight"))?, w(&format!("{n}.bias"))?))
        };

        let (nq, queries) = (a.queries, w("adapter.pool.queries")?);
        let (delta, context_valid, anchor_valid, all) = match share {
            Some(o) => (
                o.delta.clone(),
                o.context_valid.clone(),
                o.anchor_valid.clone(),
                o._scratch.clone(),
            ),
            None => {
                // Folded constants.
                let cam = w("adapter.camera_embed")?.to_vec(gpu)?;
                let obs_b = w("adapter.obs_proj.bias")?.to_vec(gpu)?;
                let mut tiled = Vec::with_capacity(n_img * da);
                for ci in 0..c {
                    let row: Vec<f32> = (0..da).map(|j| cam[ci * da + j] + obs_b[j]).collect();
                    for _ in 0..t {
                        tiled.extend_from_slice(&row);
                    }
                }
                let cam_tiled = Tensor::from_f32(gpu, &[n_img, da], &tiled)?;
                let fc2_b = w("adapter.delta_mlp.fc2.bias")?.to_vec(gpu)?;
                let d_emb = w("adapter.delta_embed")?.to_vec(gpu)?;
                let delta_bias = Tensor::from_f32(
                    gpu,
                    &[da],
                    &fc2_b
                        .iter()
                        .zip(&d_emb)
                        .map(|(a, b)| a + b)
                        .collect::<Vec<_>>(),
                )?;

                // δ enters a Linear(1 → d_a): padded to K = 4 (δ, 0, 0, 0) with the
                // weight padded alike, so the GEMM reads X as vec4 rows. (lavapipe
                // grows host memory by ~2 MB per dispatch of the scalar-X GEMM path
                // that K = 1 would take.)
                let delta = model.f32(&[1, 4])?;
                let fc1_w = w("adapter.delta_mlp.fc1.weight")?.to_vec(gpu)?;
                let fc1_w4: Vec<f32> = fc1_w.iter().flat_map(|&v| [v, 0.0, 0.0, 0.0]).collect();
                let fc1_w4 = Tensor::weight(gpu, [da, 4], model.weights.matmul_dtype, &fc1_w4)?;
                let context_valid = model.u32(&[n_ctx])?;
                let anchor_valid = model.u32(&[p])?;
                let ctx = model.f32(&[n_ctx, da])?;
                let h = model.f32(&[n_ctx, da])?;
                let qkv: Vec<Tensor> = (0..3)
                    .map(|_| model.f32(&[n_ctx, da]))
                    .collect::<Result<_>>()?;
                let attn = model.f32(&[n_ctx, da])?;
                let mlp = model.f32(&[n_ctx, a.mlp])?;
                let d1 = model.f32(&[1, da])?;
                let qp = model.f32(&[nq, da])?;
                let pa = model.f32(&[nq, da])?;
                let z = model.f32(&[nq, da])?;
                let zh = model.f32(&[nq, da])?;
                let zm = model.f32(&[nq, a.mlp])?;
                let ka = model.f32(&[p, kv])?;
                let kn = model.f32(&[p, kv])?;
                let kt = model.f32(&[p, da])?;
                let vt = model.f32(&[p, da])?;
                let r = model.f32(&[nq, da])?;
                let dl = model.f32(&[p, da])?;
                let hn = model.f32(&[p, da])?;
                let hm = model.f32(&[p, a.mlp])?;

                let mut all = vec![
                    cam_tiled, delta_bias, fc1_w4, ctx, h, attn, mlp, d1, qp, pa, z, zh, zm, ka,
                    kn, kt, vt, r, dl, hn, hm,
                ];
                all.extend(qkv);
                (delta, context_valid, anchor_valid, all)
            }
        };
        let [cam_tiled, delta_bias, fc1_w4, ctx, h, attn, mlp, d1, qp, pa, z, zh, zm, ka, kn, kt, vt, r, dl, hn, hm, q0, q1, q2]: [Tensor; 24] =
            all.try_into().map_err(|_| EngineError::Input("adapter buffers of another shape".into()))?;
        let qkv = vec![q0, q1, q2];

        let mut pass = Pass::default();
        // Enc: visual rows, then the δ token.
        pass.push(elementwise::copy(k, &cam_tiled, 0, &ctx, 0, n_img * da)?);
        let obs = OutSlice {
            tensor: &ctx,
            offset: 0.into(),
            stride: da,
        };
        pass.extend(gemm::gemm_into(
            k,
            image_tokens,
            w("adapter.obs_proj.weight")?,
            None,
            Epilogue::Residual,
            obs,
        )?);
        let b1 = w("adapter.delta_mlp.fc1.bias")?;
        pass.extend(gemm::gemm(
            k,
            &delta,
            &fc1_w4,
            Some(b1),
            Epilogue::GeluTanh,
            &d1,
        )?);
        let dtok = OutSlice {
            tensor: &ctx,
            offset: (n_img * da).into(),
            stride: da,
        };
        pass.extend(gemm::gemm_into(
            k,
            &d1,
            w("adapter.delta_mlp.fc2.weight")?,
            Some(&delta_bias),
            Epilogue::None,
            dtok,
        )?);
        // Context layers.
        for i in 0..a.context_layers {
            let pre = format!("adapter.context.layers.{i}");
            let (lw, lb) = lin(&format!("{pre}.ln1"))?;
            pass.push(norm::layer_norm(k, &ctx, lw, lb, model.eps(), &h)?);
            for (proj, out) in ["q_proj", "k_proj", "v_proj"].iter().zip(&qkv) {
                let (pw, pb) = lin(&format!("{pre}.attn.{proj}"))?;
                pass.extend(gemm::gemm(k, &h, pw, Some(pb), Epilogue::None, out)?);
            }
            let args = attend(
                &qkv[0],
                &qkv[1],
                &qkv[2],
                Some(&context_valid),
                n_ctx,
                n_ctx,
                a.heads,
                da,
                &attn,
            );
            pass.push(mha::mha(k, &args)?);
            let (ow, ob) = lin(&format!("{pre}.attn.o_proj"))?;
            pass.extend(gemm::gemm(
                k,
                &attn,
                ow,
                Some(ob),
                Epilogue::Residual,
                &ctx,
            )?);
            let (lw, lb) = lin(&format!("{pre}.ln2"))?;
            pass.push(norm::layer_norm(k, &ctx, lw, lb, model.eps(), &h)?);
            let (f1, b1) = lin(&format!("{pre}.mlp.fc1"))?;
            pass.extend(gemm::gemm(k, &h, f1, Some(b1), Epilogue::GeluTanh, &mlp)?);
            let (f2, b2) = lin(&format!("{pre}.mlp.fc2"))?;
            pass.extend(gemm::gemm(k, &mlp, f2, Some(b2), Epilogue::Residual, &ctx)?);
        }
        // Pool: Hq = queries + Attn(queries, context); Z = Hq + mlp(norm(Hq)).
        let (qw, qb) = lin("adapter.pool.attn.q_proj")?;
        pass.extend(gemm::gemm(k, queries, qw, Some(qb), Epilogue::None, &qp)?);
        for (proj, out) in ["k_proj", "v_proj"].iter().zip(&qkv[1..]) {
            let (pw, pb) = lin(&format!("adapter.pool.attn.{proj}"))?;
            pass.extend(gemm::gemm(k, &ctx, pw, Some(pb), Epilogue::None, out)?);
        }
        pass.push(mha::mha(
            k,
            &attend(
                &qp,
                &qkv[1],
                &qkv[2],
                Some(&context_valid),
                nq,
                n_ctx,
                a.heads,
                da,
                &pa,
            ),
        )?);
        pass.push(elementwise::copy(k, queries, 0, &z, 0, nq * da)?);
        let (ow, ob) = lin("adapter.pool.attn.o_proj")?;
        pass.extend(gemm::gemm(k, &pa, ow, Some(ob), Epilogue::Residual, &z)?);
        let (nw, nb) = lin("adapter.pool.norm")?;
        pass.push(norm::layer_norm(k, &z, nw, nb, model.eps(), &zh)?);
        let (f1, b1) = lin("adapter.pool.mlp.fc1")?;
        pass.extend(gemm::gemm(k, &zh, f1, Some(b1), Epilogue::GeluTanh, &zm)?);
        let (f2, b2) = lin("adapter.pool.mlp.fc2")?;
        pass.extend(gemm::gemm(k, &zm, f2, Some(b2), Epilogue::Residual, &z)?);
        // Editor, per VLM layer.
        for l in 0..cfg.vlm.depth {
            let pre = format!("adapter.editor.layers.{l}");
            let ring_a = &anchor_ring.layers[l];
            let (lw, lb) = lin(&format!("{pre}.q_norm"))?;
            pass.push(norm::layer_norm(k, &z, lw, lb, model.eps(), &zh)?);
            let (pw, pb) = lin(&format!("{pre}.q_proj"))?;
            pass.extend(gemm::gemm(k, &zh, pw, Some(pb), Epilogue::None, &qp)?);
            for (src_off, norm_name, proj, out) in [
                (anchor_ring.k_offset(anchor_slot), "k_norm", "k_proj", &kt),
                (anchor_ring.v_offset(anchor_slot), "v_norm", "v_proj", &vt),
            ] {
                pass.push(elementwise::copy(k, ring_a, src_off, &ka, 0, p * kv)?);
                let (lw, lb) = lin(&format!("{pre}.{norm_name}"))?;
                pass.push(norm::layer_norm(k, &ka, lw, lb, model.eps(), &kn)?);
                let (pw, pb) = lin(&format!("{pre}.{proj}"))?;
                pass.extend(gemm::gemm(k, &kn, pw, Some(pb), Epilogue::None, out)?);
            }
            // R = softmax over valid slots (Q̃K̃ᵀ/√d)·Ṽ; Dl = softmax over queries (K̃Rᵀ/√d)·R.
            pass.push(mha::mha(
                k,
                &attend(&qp, &kt, &vt, Some(&anchor_valid), nq, p, 1, da, &r),
            )?);
            pass.push(mha::mha(k, &attend(&kt, &r, &r, None, p, nq, 1, da, &dl))?);
            let (lw, lb) = lin(&format!("{pre}.head.norm"))?;
            pass.push(norm::layer_norm(k, &dl, lw, lb, model.eps(), &hn)?);
            let (f1, b1) = lin(&format!("{pre}.head.fc1"))?;
            pass.extend(gemm::gemm(k, &hn, f1, Some(b1), Epilogue::GeluTanh, &hm)?);
            let (f2, b2) = lin(&format!("{pre}.head.fc2"))?;
            let residual = KvResidual {
                anchor: ring_a,
                anchor_k_offset: anchor_ring.k_offset(anchor_slot).into(),
                anchor_v_offset: anchor_ring.v_offset(anchor_slot).into(),
                valid: &anchor_valid,
                gate_k: model.weights.scalar(&format!("{pre}.gate_k"))?,
                gate_v: model.weights.scalar(&format!("{pre}.gate_v"))?,
                out_k_offset: out_ring.k_offset(out_slot).into(),
                out_v_offset: out_ring.v_offset(out_slot).into(),
            };
            pass.extend(kv_residual::kv_residual(
                k,
                &hm,
                f2,
                Some(b2),
                residual,
                &out_ring.layers[l],
            )?);
        }
        let mut scratch = vec![
            cam_tiled, delta_bias, fc1_w4, ctx, h, attn, mlp, d1, qp, pa, z, zh, zm, ka, kn, kt,
            vt, r, dl, hn, hm,
        ];
        scratch.extend(qkv);
        Ok(Adapter {
            delta,
            context_valid,
            anchor_valid,
            anchor_slot,
            out_slot,
            pass,
            _scratch: scratch,
        })
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.delta.bytes()
            + self.context_valid.bytes()
            + self.anchor_valid.bytes()
            + self._scratch.iter().map(|t| t.bytes()).sum::<u64>()
    }
    /// Writes the call's inputs: δ, the current cameras' availability and the anchor's validity.
    pub fn set_inputs(
        &self,
        model: &Model,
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
        Ok(())
    }

    pub fn run(&self, model: &Model) -> Result<()> {
        self.pass.run(model.gpu())
    }

    /// The recorded dispatches, for a larger pass.
    pub fn dispatch_list(&self) -> impl Iterator<Item = &d2vla_kernels::Dispatch> {
        self.pass.dispatches.iter()
    }
}
