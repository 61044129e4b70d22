//! Elementwise f32 kernels (shader `elementwise.wgsl`): [`add`]
//! `out = a + b`, [`add_inplace`] `a += b`, and [`copy`] / [`scaled_copy`]
//! `dst[dst_offset + i] = scale·src[src_offset + i]` for `n` values (moving
//! rows between buffers: observation blocks into memories, slots into views).
//! [`copy_at`] takes its offsets as [`Offset`]s: a ring slot read per call.
//!
//! Offsets and counts are in elements of the flat, dense storage. Where the
//! count and the offsets are multiples of 4 the vec4 version runs (a quarter
//! of the loads); otherwise the scalar one. More than 65535 workgroups fold
//! onto a second grid dimension.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::shader::{common, Shader};
use crate::slot::{check_whole, Offset, SlotRef, SlotTable};
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

uniform! {
    pub(crate) struct Params {
        n: u32,
        scale: f32,
        _pad: [u32; 2],
        src_off: SlotRef,
        dst_off: SlotRef,
    }
}

/// Invocations per workgroup (each handles one value or one vec4). On
/// lavapipe 32 to 1024 measured the same within noise (a workgroup there is
/// a loop over 8-lane batches: the size only sets the scheduling grain); 256
/// suits hardware.
pub const WORKGROUP_SIZE: u32 = 256;

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// The buffer of a dense, single-part f32 tensor.
fn dense<'t>(op: &'static str, what: &str, t: &'t Tensor) -> Result<&'t wgpu::Buffer> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    let leading = if t.shape().len() <= 1 {
        1
    } else {
        t.shape()[0]
    };
    if t.row_words() * leading != t.len() {
        return Err(Error::Invalid {
            op,
            detail: format!("{what} has padded rows; elementwise kernels read dense storage"),
        });
    }
    t.buffer(what)
}

/// `n` values from `src_off` to `dst_off`.
struct Span<'a> {
    n: usize,
    src_off: Offset<'a>,
    dst_off: Offset<'a>,
}

impl Span<'_> {
    fn whole(n: usize) -> Self {
        Span {
            n,
            src_off: Offset::Fixed(0),
            dst_off: Offset::Fixed(0),
        }
    }
}

fn build(
    k: &Kernels,
    op: &'static str,
    entry: &str,
    Span {
        n,
        src_off,
        dst_off,
    }: Span,
    scale: f32,
    buffers: &[&wgpu::Buffer],
) -> Result<Dispatch> {
    let gpu = k.gpu();
    let vec4 = n % 4 == 0 && src_off.is_multiple_of(4) && dst_off.is_multiple_of(4);
    let (shader, per) = if vec4 {
        (&ELEMENTWISE_V4, 4)
    } else {
        (&ELEMENTWISE, 1)
    };
    let mut slots = SlotTable::default();
    let params = Params {
        n: u32_of(op, n / per)?,
        scale,
        _pad: [0; 2],
        src_off: slots.encode(op, "src offset", src_off, per)?,
        dst_off: slots.encode(op, "dst offset", dst_off, per)?,
    };
    let wg = WORKGROUP_SIZE;
    let constants = [("WG", wg as f64), slots.constant()];
    let groups = u32_of(op, (n / per).div_ceil(wg as usize))?;
    let mut bufs = buffers.to_vec();
    let pipeline = if entry == "copy" {
        // copy skips binding 3 (src2) and reads the slot table at 4: an
        // explicit layout with a placeholder at 3.
        use crate::dispatch::Binding::{Read, ReadWrite, Uniform};
        let dummy = k.dummy.buffer("dummy")?;
        bufs.extend([dummy, slots.buffer(dummy)?]);
        k.pipeline_with_layout(
            shader,
            entry,
            &constants,
            &[Uniform, Read, ReadWrite, Read, Read],
        )?
    } else {
        k.pipeline(shader, entry, &constants)?
    };
    dispatch(
        gpu,
        op,
        pipeline,
        Some(&params),
        &bufs,
        grid_1d(gpu, groups),
    )
}

fn distinct(op: &'static str, a: &wgpu::Buffer, b: &wgpu::Buffer, what: &str) -> Result<()> {
    if a == b {
        return Err(Error::Invalid {
            op,
            detail: format!("{what} must be different tensors"),
        });
    }
    Ok(())
}

/// `out = a + b`, all three f32 of one shape.
pub fn add(k: &Kernels, a: &Tensor, b: &Tensor, out: &Tensor) -> Result<Dispatch> {
    const OP: &str = "add";
    let (ab, bb, ob) = (
        dense(OP, "a", a)?,
        dense(OP, "b", b)?,
        dense(OP, "out", out)?,
    );
    if a.shape() != b.shape() || a.shape() != out.shape() {
        return Err(Error::shape(
            OP,
            format!(
                "a {:?}, b {:?} and out {:?} must have one shape",
                a.shape(),
                b.shape(),
                out.shape()
            ),
        ));
    }
    distinct(OP, ab, ob, "a and out (use add_inplace)")?;
    distinct(OP, bb, ob, "b and out (use add_inplace)")?;
    build(k, OP, "add", Span::whole(a.len()), 1.0, &[ab, ob, bb])
}

/// `a += b`, both f32 of one shape.
pub fn add_inplace(k: &Kernels, a: &Tensor, b: &Tensor) -> Result<Dispatch> {
    const OP: &str = "add_inplace";
    let (ab, bb) = (dense(OP, "a", a)?, dense(OP, "b", b)?);
    if a.shape() != b.shape() {
        return Err(Error::shape(
            OP,
            format!(
                "a {:?} and b {:?} must have one shape",
                a.shape(),
                b.shape()
            ),
        ));
    }
    distinct(OP, ab, bb, "a and b")?;
    build(k, OP, "add_inplace", Span::whole(a.len()), 1.0, &[bb, ab])
}

/// `dst[dst_offset + i] = src[src_offset + i]` for `i < n`.
pub fn copy(
    k: &Kernels,
    src: &Tensor,
    src_offset: usize,
    dst: &Tensor,
    dst_offset: usize,
    n: usize,
) -> Result<Dispatch> {
    scaled_copy(k, src, src_offset, dst, dst_offset, n, 1.0)
}

/// [`copy`] with offsets that may be ring slots read per call (e.g. the
/// anchor slot's keys out of the slow ring).
pub fn copy_at(
    k: &Kernels,
    src: &Tensor,
    src_offset: Offset<'_>,
    dst: &Tensor,
    dst_offset: Offset<'_>,
    n: usize,
) -> Result<Dispatch> {
    copy_impl(k, src, src_offset, dst, dst_offset, n, 1.0)
}

/// `dst[dst_offset + i] = scale·src[src_offset + i]` for `i < n`; both f32,
/// offsets and `n` in elements of their flat storage.
pub fn scaled_copy(
    k: &Kernels,
    src: &Tensor,
    src_offset: usize,
    dst: &Tensor,
    dst_offset: usize,
    n: usize,
    scale: f32,
) -> Result<Dispatch> {
    copy_impl(
        k,
        src,
        Offset::Fixed(src_offset),
        dst,
        Offset::Fixed(dst_offset),
        n,
        scale,
    )
}

fn copy_impl(
    k: &Kernels,
    src: &Tensor,
    src_offset: Offset<'_>,
    dst: &Tensor,
    dst_offset: Offset<'_>,
    n: usize,
    scale: f32,
) -> Result<Dispatch> {
    const OP: &str = "copy";
    let (sb, db) = (dense(OP, "src", src)?, dense(OP, "dst", dst)?);
    for (what, off, t) in [("src", src_offset, src), ("dst", dst_offset, dst)] {
        off.check_fits(OP, what, n, t.len())?;
        check_whole(OP, what, t, &[off])?;
    }
    distinct(OP, sb, db, "src and dst")?;
    build(
        k,
        OP,
        "copy",
        Span {
            n,
            src_off: src_offset,
            dst_off: dst_offset,
        },
        scale,
        &[sb, db],
    )
}

// ------------------------------------------------------------- CPU reference

pub mod backward;
#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/elementwise/`), and the host constants
// generated into them.

pub const ELEMENTWISE: Shader = Shader {
    name: "elementwise",
    files: &[
        wgsl!("elementwise/elementwise_f32.wgsl"),
        wgsl!("elementwise/elementwise.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: &[],
};

pub const ELEMENTWISE_V4: Shader = Shader {
    name: "elementwise_v4",
    files: &[
        wgsl!("elementwise/elementwise_vec4.wgsl"),
        wgsl!("elementwise/elementwise.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&ELEMENTWISE, &ELEMENTWISE_V4];
