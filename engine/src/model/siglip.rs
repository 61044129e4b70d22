//! SigLIP So400m/14 and the PaliGemma projector (SPEC §1): images
//! `[C, 3, side, side]` in [-1, 1] → visual tokens `[C·T, W_vlm]`.
//!
//! The 14×14 stride-14 patch convolution is im2col + GEMM; the learned
//! position embedding is copied into the residual stream first so the patch
//! GEMM adds onto it (residual epilogue). Each camera's tokens attend only to
//! their own image (one attention segment per camera).

use d2vla_kernels::gemm::{self, Epilogue};
use d2vla_kernels::mha::{self, MhaArgs};
use d2vla_kernels::{elementwise, norm, patch, Tensor};

use super::{Model, Pass};
use crate::error::{EngineError, Result};
use crate::layout::{PROJECTOR, VISION};

pub struct Siglip {
    /// Input images `[C, 3, side, side]`.
    pub images: Tensor,
    /// Output tokens `[C·T, W_vlm]`.
    pub tokens: Tensor,
    pass: Pass,
    _scratch: Vec<Tensor>,
}

impl Siglip {
    pub fn new(model: &Model) -> Result<Self> {
        let cfg = &model.config;
        let k = &model.kernels;
        let v = &cfg.vision;
        let (c, t, w) = (cfg.cameras, cfg.tokens_per_camera(), v.width);
        let m = c * t;
        let dh = w / v.heads;
        let images = model.f32(&[c, 3, v.image_size, v.image_size])?;
        let patches = model.f32(&[m, 3 * v.patch_size * v.patch_size])?;
        let x = model.f32(&[m, w])?;
        let h = model.f32(&[m, w])?;
        let qkv: Vec<Tensor> = (0..3).map(|_| model.f32(&[m, w])).collect::<Result<_>>()?;
        let attn = model.f32(&[m, w])?;
        let mlp = model.f32(&[m, v.mlp])?;
        let tokens = model.f32(&[m, cfg.vlm.width])?;

        let mut pass = Pass::default();
        let pos = model.w(&format!("{VISION}.embeddings.position_embedding.weight"))?;
        for cam in 0..c {
            pass.push(elementwise::copy(k, pos, 0, &x, cam * t * w, t * w)?);
        }
        pass.push(patch::im2col(k, &images, v.patch_size, &patches)?);
        let pw = model.w(&format!("{VISION}.embeddings.patch_embedding.weight"))?;
        let pb = model.w(&format!("{VISION}.embeddings.patch_embedding.bias"))?;
        pass.extend(gemm::gemm(
            k,
            &patches,
            pw,
            Some(pb),
            Epilogue::Residual,
            &x,
        )?);
        let lin = |name: &str| -> Result<(&Tensor, &Tensor)> {
            Ok((
                model.w(&format!("{name}.weight"))?,
                model.w(&format!("{name}.bias"))?,
            ))
        };
        for i in 0..v.depth {
            let pre = format!("{VISION}.encoder.layers.{i}");
            let (lw, lb) = lin(&format!("{pre}.layer_norm1"))?;
            pass.push(norm::layer_norm(k, &x, lw, lb, model.eps(), &h)?);
            for (proj, out) in ["q_proj", "k_proj", "v_proj"].iter().zip(&qkv) {
                let (pw, pb) = lin(&format!("{pre}.self_attn.{proj}"))?;
                pass.extend(gemm::gemm(k, &h, pw, Some(pb), Epilogue::None, out)?);
            }
            pass.push(mha::mha(
                k,
                &MhaArgs {
                    q: &qkv[0],
                    q_offset: 0.into(),
                    q_stride: w,
                    k: &qkv[1],
                    k_offset: 0.into(),
                    k_stride: w,
                    v: &qkv[2],
                    v_offset: 0.into(),
                    v_stride: w,
                    key_valid: None,
                    segments: c,
                    nq: t,
                    nk: t,
                    heads: v.heads,
                    head_dim: dh,
                    scale: 1.0 / (dh as f32).sqrt(),
                    out: &attn,
                    out_offset: 0.into(),
                    out_stride: w,
                },
            )?);
            let (ow, ob) = lin(&format!("{pre}.self_attn.out_proj"))?;
            pass.extend(gemm::gemm(k, &attn, ow, Some(ob), Epilogue::Residual, &x)?);
            let (lw, lb) = lin(&format!("{pre}.layer_norm2"))?;
            pass.push(norm::layer_norm(k, &x, lw, lb, model.eps(), &h)?);
            let (f1, b1) = lin(&format!("{pre}.mlp.fc1"))?;
            pass.extend(gemm::gemm(k, &h, f1, Some(b1), Epilogue::GeluTanh, &mlp)?);
            let (f2, b2) = lin(&format!("{pre}.mlp.fc2"))?;
            pass.extend(gemm::gemm(k, &mlp, f2, Some(b2), Epilogue::Residual, &x)?);
        }
        let (lw, lb) = lin(&format!("{VISION}.post_layernorm"))?;
        pass.push(norm::layer_norm(k, &x, lw, lb, model.eps(), &h)?);
        let (jw, jb) = lin(PROJECTOR)?;
        pass.extend(gemm::gemm(k, &h, jw, Some(jb), Epilogue::None, &tokens)?);
        let mut scratch = vec![patches, x, h, attn, mlp];
        scratch.extend(qkv);
        Ok(Siglip {
            images,
            tokens,
            pass,
            _scratch: scratch,
        })
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.images.bytes()
            + self.tokens.bytes()
            + self._scratch.iter().map(|t| t.bytes()).sum::<u64>()
    }
    /// Writes the images (`[C, 3, side, side]`, finite, in [-1, 1]).
    pub fn set_images(&self, model: &Model, images: &[f32]) -> Result<()> {
        let v = &model.config.vision;
        let n = model.config.cameras * 3 * v.image_size * v.image_size;
        if images.len() != n {
            return Err(EngineError::Input(format!(
                "images must be [{}, 3, {s}, {s}] ({n} values), got {}",
                model.config.cameras,
                images.len(),
                s = v.image_size
            )));
        }
        if let Some(i) = images.iter().position(|x| !x.is_finite()) {
            return Err(EngineError::Input(format!(
                "image value {i} is not finite ({})",
                images[i]
            )));
        }
        Ok(self.images.write_f32(model.gpu(), images)?)
    }

    pub fn run(&self, model: &Model) -> Result<()> {
        self.pass.run(model.gpu())
    }

    /// The dispatches of one run, for callers that record SigLIP into a larger pass.
    pub fn pass(&self) -> &Pass {
        &self.pass
    }
}
