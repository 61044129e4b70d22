//! SigLIP So400m/14 and the PaliGemma projector (SPEC §1): images
//! `[C, 3, side, side]` in [-1, 1] → visual tokens `[C·T, W_vlm]`.
//!
//! The 14×14 stride-14 patch convolution is im2col + GEMM; the learned
//! position embedding (repeated per camera once, when SigLIP is built) is
//! copied into the residual stream first, one copy, so the patch GEMM adds
//! onto it (residual epilogue). Each camera's tokens attend only to
//! their own image (one attention segment per camera).

use d2vla_kernels::gemm::Epilogue;
use d2vla_kernels::resize::Resize;
use d2vla_kernels::{elementwise, patch, Dispatch, Tensor};

use super::parts::{EncoderLayer, EncoderScratch, LayerNorm, Linear, Segments, SIGLIP_NAMES};
use super::{Model, Pass};
use crate::call::Frame;
use crate::error::{EngineError, Result};
use crate::layout::{PROJECTOR, VISION};

pub struct Siglip {
    /// Input images `[C, 3, side, side]`.
    pub images: Tensor,
    /// Output tokens `[C·T, W_vlm]`.
    pub tokens: Tensor,
    pass: Pass,
    scratch: SiglipScratch,
    /// Per camera, the GPU resize of its frames (openpi's
    /// `resize_with_pad` into its place in `images`), kept while the
    /// camera's frame size stays the same.
    resizes: Vec<Option<Resize>>,
    /// The cameras whose frame the next submission resizes.
    resizing: Vec<bool>,
}

/// SigLIP's buffers besides its input and output.
struct SiglipScratch {
    /// The position embedding repeated per camera, `[C·T, W]` (constant).
    pos: Tensor,
    patches: Tensor,
    /// The residual stream `[C·T, W]`.
    x: Tensor,
    layer: EncoderScratch,
}

impl Siglip {
    pub fn new(model: &Model) -> Result<Self> {
        let cfg = &model.config;
        let k = &model.kernels;
        let v = &cfg.vision;
        let (c, t, w) = (cfg.cameras, cfg.tokens_per_camera(), v.width);
        let images = model.f32(&[c, 3, v.image_size, v.image_size])?;
        let tokens = model.f32(&[c * t, cfg.vlm.width])?;
        let pos = model.w(&format!("{VISION}.embeddings.position_embedding.weight"))?;
        let pos = pos.to_vec(model.gpu())?.repeat(c);
        let s = SiglipScratch {
            pos: Tensor::from_f32(model.gpu(), &[c * t, w], &pos)?,
            patches: model.f32(&[c * t, 3 * v.patch_size * v.patch_size])?,
            x: model.f32(&[c * t, w])?,
            layer: EncoderScratch::new(model, c * t, w, v.mlp)?,
        };

        let mut pass = Pass::default();
        // Embeddings: the position embedding of every camera, then the
        // patch GEMM adds onto it.
        pass.push(elementwise::copy(k, &s.pos, 0, &s.x, 0, c * t * w)?);
        pass.push(patch::im2col(k, &images, v.patch_size, &s.patches)?);
        let patch_embedding = Linear::load(model, &format!("{VISION}.embeddings.patch_embedding"))?;
        pass.extend(patch_embedding.record(k, &s.patches, Epilogue::Residual, &s.x)?);
        // Each camera's tokens attend to their own image only.
        let shape = Segments {
            segments: c,
            rows: t,
            heads: v.heads,
        };
        for i in 0..v.depth {
            let layer = EncoderLayer::load(
                model,
                &format!("{VISION}.encoder.layers.{i}"),
                &SIGLIP_NAMES,
            )?;
            pass.extend(layer.record(model, &s.x, shape, None, &s.layer)?);
        }
        let post_layernorm = LayerNorm::load(model, &format!("{VISION}.post_layernorm"))?;
        pass.push(post_layernorm.record(k, &s.x, model.eps(), &s.layer.h)?);
        let projector = Linear::load(model, PROJECTOR)?;
        pass.extend(projector.record(k, &s.layer.h, Epilogue::None, &tokens)?);
        Ok(Siglip {
            images,
            tokens,
            pass,
            scratch: s,
            resizes: (0..c).map(|_| None).collect(),
            resizing: vec![false; c],
        })
    }

    /// Device bytes of the block's own buffers (inputs, outputs, scratch).
    pub fn bytes(&self) -> u64 {
        self.images.bytes()
            + self.tokens.bytes()
            + self.scratch.pos.bytes()
            + self.scratch.patches.bytes()
            + self.scratch.x.bytes()
            + self.scratch.layer.bytes()
    }
    /// Writes the images (`[C, 3, side, side]`, finite, in [-1, 1]).
    pub fn set_images(&mut self, model: &Model, images: &[f32]) -> Result<()> {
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
        self.resizing.fill(false);
        Ok(self.images.write_f32(model.gpu(), images)?)
    }

    /// Camera frames (checked by the episode: one per camera, uint8 HWC),
    /// uploaded as bytes; the submission resizes each into its place in
    /// the images as openpi's server does (SPEC §7). An absent frame (an
    /// unavailable camera) is black: −1, as openpi's zero image.
    pub fn set_frames(&mut self, model: &Model, frames: &[Frame<'_>]) -> Result<()> {
        let side = model.config.vision.image_size;
        let n = 3 * side * side;
        for (c, f) in frames.iter().enumerate() {
            self.resizing[c] = false;
            if f.is_absent() {
                self.images
                    .write_f32_at(model.gpu(), c * n, &vec![-1.0; n])?;
                continue;
            }
            let fits = self.resizes[c]
                .as_ref()
                .is_some_and(|r| (r.plan().height, r.plan().width) == (f.height, f.width));
            if !fits {
                let r = Resize::new(&model.kernels, f.height, f.width, side, &self.images, c * n)
                    .map_err(|e| EngineError::Input(format!("camera {c}: {e}")))?;
                self.resizes[c] = Some(r);
            }
            if let Some(r) = &self.resizes[c] {
                r.write(model.gpu(), f.data)?;
            }
            self.resizing[c] = true;
        }
        Ok(())
    }

    /// A call's dispatches: the resize of each camera frame given, then
    /// the encoder.
    pub fn dispatches(&self) -> impl Iterator<Item = &Dispatch> {
        self.resizes
            .iter()
            .zip(&self.resizing)
            .filter(|(_, &on)| on)
            .filter_map(|(r, _)| r.as_ref())
            .flat_map(|r| r.dispatches())
            .chain(self.pass.dispatches.iter())
    }

    pub fn run(&self, model: &Model) -> Result<()> {
        self.pass.run(model.gpu())
    }

    /// The dispatches of one run, for callers that record SigLIP into a larger pass.
    pub fn pass(&self) -> &Pass {
        &self.pass
    }
}
