//! SigLIP's patch embedding (shader `patch.wgsl`): a p×p convolution with
//! stride p and no padding over images `[C, ch, H, W]`, as patch extraction
//! ([`im2col`], into `[C·T, ch·p²]`) followed by one GEMM with the conv
//! weight `[width, ch, p, p]` read as `[width, ch·p²]` ([`patch_embed`]).
//!
//! Patch rows are in row-major `(py, px)` order per image, images in order
//! (camera 0's T tokens, then camera 1's, …, as the observation block lays
//! them out); within a row the order is `(channel, ky, kx)`, PyTorch's
//! flattening of the conv weight, so the checkpoint's weight needs no
//! reordering. `T = (H/p)·(W/p)`, floored as Conv2d floors.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gemm::{gemm, Epilogue};
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

const WG: u32 = 64;

uniform! {
    pub(crate) struct Params {
        n: u32,
        channels: u32,
        height: u32,
        width: u32,
        psize: u32,
        grid_w: u32,
        tokens: u32,
        _pad: u32,
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// The shape of a patch embedding over images `[C, ch, H, W]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatchGeometry {
    pub images: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub patch: usize,
}

impl PatchGeometry {
    /// Reads `[C, ch, H, W]` from the images tensor.
    pub fn of(images: &Tensor, patch: usize) -> Result<Self> {
        const OP: &str = "im2col";
        let &[c, ch, h, w] = images.shape() else {
            return Err(Error::shape(
                OP,
                format!("images must be [C, ch, H, W], got {:?}", images.shape()),
            ));
        };
        if patch == 0 || patch > h || patch > w {
            return Err(Error::shape(
                OP,
                format!("patch {patch} does not fit images of {h}×{w}"),
            ));
        }
        Ok(PatchGeometry {
            images: c,
            channels: ch,
            height: h,
            width: w,
            patch,
        })
    }
    /// Patches per image, `T`.
    pub fn tokens(&self) -> usize {
        (self.height / self.patch) * (self.width / self.patch)
    }
    /// Values per patch, `ch·p²`.
    pub fn patch_len(&self) -> usize {
        self.channels * self.patch * self.patch
    }
    /// Rows of the patch matrix, `C·T`.
    pub fn rows(&self) -> usize {
        self.images * self.tokens()
    }
}

/// Extracts the p×p patches of `images` (f32 `[C, ch, H, W]`) into
/// `patches` (f32 `[C·T, ch·p²]`).
pub fn im2col(k: &Kernels, images: &Tensor, patch: usize, patches: &Tensor) -> Result<Dispatch> {
    const OP: &str = "im2col";
    for (what, t) in [("images", images), ("patches", patches)] {
        if t.dtype() != DType::F32 {
            return Err(Error::DType {
                op: OP,
                expected: format!("f32 {what}"),
                found: t.dtype().to_string(),
            });
        }
    }
    let g = PatchGeometry::of(images, patch)?;
    if patches.shape() != [g.rows(), g.patch_len()] || patches.row_words() != g.patch_len() {
        return Err(Error::shape(
            OP,
            format!(
                "patches must be dense [{}, {}], got {:?}",
                g.rows(),
                g.patch_len(),
                patches.shape()
            ),
        ));
    }
    let gpu = k.gpu();
    let n = g.rows() * g.channels * g.patch;
    let params = Params {
        n: u32_of(OP, n)?,
        channels: u32_of(OP, g.channels)?,
        height: u32_of(OP, g.height)?,
        width: u32_of(OP, g.width)?,
        psize: u32_of(OP, g.patch)?,
        grid_w: u32_of(OP, g.width / g.patch)?,
        tokens: u32_of(OP, g.tokens())?,
        _pad: 0,
    };
    let pipeline = k.pipeline(&PATCH, "im2col", &[("WG", WG as f64)])?;
    let groups = u32_of(OP, n.div_ceil(WG as usize))?;
    dispatch(
        gpu,
        OP,
        pipeline,
        Some(&params),
        &[images.buffer("images")?, patches.buffer("patches")?],
        grid_1d(gpu, groups),
    )
}

/// The patch embedding as dispatches, in order: [`im2col`] of `images` into
/// the scratch `patches` (f32 `[C·T, ch·p²]`, kept by the caller so a step
/// allocates nothing), then `out = patches · weightᵀ + bias` by
/// [`gemm`](crate::gemm::gemm). `weight` is the conv weight
/// `[width, ch, p, p]` uploaded as a GEMM weight `[width, ch·p²]`
/// ([`Tensor::weight`], f32 or bf16), `bias` f32 `[width]`, `out` f32
/// `[C·T, width]`.
pub fn patch_embed(
    k: &Kernels,
    images: &Tensor,
    patch: usize,
    weight: &Tensor,
    bias: Option<&Tensor>,
    patches: &Tensor,
    out: &Tensor,
) -> Result<Vec<Dispatch>> {
    let g = PatchGeometry::of(images, patch)?;
    if weight.shape().get(1) != Some(&g.patch_len()) {
        return Err(Error::shape(
            "patch_embed",
            format!(
                "the weight must be [width, {}] (ch·p²), got {:?}",
                g.patch_len(),
                weight.shape()
            ),
        ));
    }
    let mut out_list = vec![im2col(k, images, patch, patches)?];
    out_list.extend(gemm(k, patches, weight, bias, Epilogue::None, out)?);
    Ok(out_list)
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/patch/`), and the host constants
// generated into them.

pub const PATCH: Shader = Shader {
    name: "patch",
    files: &[wgsl!("patch/patch.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&PATCH];
