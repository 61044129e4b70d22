//! `E_img`: SigLIP + post-LayerNorm + the multi-modal projector (SPEC §1),
//! the same for the VLM's input and the adapter's.
//!
//! Per camera: a p×p stride-p patch convolution with bias, plus the learned
//! position embedding; `depth` pre-LN layers
//! `x += out_proj(MHA(layer_norm1(x)))`, `x += fc2(gelu_tanh(fc1(layer_norm2(x))))`
//! (biases everywhere, `heads` heads, scale `1/sqrt(width/heads)`, no mask,
//! each camera's `T` tokens attending among themselves); `post_layernorm`;
//! the projector `Linear(width → W_vlm)` with bias. Image tokens are not
//! scaled by `sqrt(W)` (SPEC §1).

use d2vla_kernels::patch::{self, PatchGeometry};

use super::{check_len, mha, Act, RefModel};
use crate::error::Result;
use crate::layout::{PROJECTOR, VISION};

impl RefModel<'_> {
    /// SigLIP + post-LN + projector: images `[C, 3, side, side]` (f32 in
    /// [-1, 1]) → `[C·T, W_vlm]`; every camera is computed, available or not.
    pub fn siglip(&self, images: &[f32]) -> Result<Vec<f32>> {
        let cfg = self.cfg;
        let v = &cfg.vision;
        let (c, side, p) = (cfg.cameras, v.image_size, v.patch_size);
        check_len(
            &format!("images ([C = {c}, 3, {side}, {side}])"),
            images.len(),
            c * 3 * side * side,
        )?;
        let t = cfg.tokens_per_camera();
        let width = v.width;
        let g = PatchGeometry {
            images: c,
            channels: 3,
            height: side,
            width: side,
            patch: p,
        };

        let weight = self.tensor(
            &format!("{VISION}.embeddings.patch_embedding.weight"),
            &[width, 3, p, p],
        )?;
        let bias = self.tensor(
            &format!("{VISION}.embeddings.patch_embedding.bias"),
            &[width],
        )?;
        let pos = self.tensor(
            &format!("{VISION}.embeddings.position_embedding.weight"),
            &[t, width],
        )?;
        let conv = patch::conv_reference(images, g, weight, Some(bias), width);
        // The position embedding is added in f64, before the one rounding.
        let mut x: Vec<f32> = conv
            .iter()
            .enumerate()
            .map(|(i, &s)| (s + pos[((i / width) % t) * width + i % width] as f64) as f32)
            .collect();

        let rows = c * t;
        for i in 0..v.depth {
            let pre = format!("{VISION}.encoder.layers.{i}");
            let y = self.layer_norm(&format!("{pre}.layer_norm1"), &x, width)?;
            let q = self.linear(
                &format!("{pre}.self_attn.q_proj"),
                &y,
                rows,
                width,
                width,
                true,
                Act::None,
            )?;
            let k = self.linear(
                &format!("{pre}.self_attn.k_proj"),
                &y,
                rows,
                width,
                width,
                true,
                Act::None,
            )?;
            let val = self.linear(
                &format!("{pre}.self_attn.v_proj"),
                &y,
                rows,
                width,
                width,
                true,
                Act::None,
            )?;
            let mut att = Vec::with_capacity(rows * width);
            for cam in 0..c {
                let r = cam * t * width..(cam + 1) * t * width;
                att.extend(mha(
                    &q[r.clone()],
                    &k[r.clone()],
                    &val[r],
                    t,
                    t,
                    v.heads,
                    width,
                    None,
                ));
            }
            self.linear_residual(
                &format!("{pre}.self_attn.out_proj"),
                &att,
                rows,
                width,
                width,
                true,
                None,
                &mut x,
            )?;
            let y = self.layer_norm(&format!("{pre}.layer_norm2"), &x, width)?;
            let h = self.linear(
                &format!("{pre}.mlp.fc1"),
                &y,
                rows,
                width,
                v.mlp,
                true,
                Act::Gelu,
            )?;
            self.linear_residual(
                &format!("{pre}.mlp.fc2"),
                &h,
                rows,
                v.mlp,
                width,
                true,
                None,
                &mut x,
            )?;
        }
        let y = self.layer_norm(&format!("{VISION}.post_layernorm"), &x, width)?;
        self.linear(PROJECTOR, &y, rows, width, cfg.vlm.width, true, Act::None)
    }
}
