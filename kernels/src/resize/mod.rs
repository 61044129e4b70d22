//! Camera frames as cameras give them (shader `resize.wgsl`): openpi's
//! `image_tools.resize_with_pad` of a uint8 HWC RGB frame `[h, w, 3]` (any
//! size up to [`MAX_SIDE`] per side) to `side×side`, then the model's
//! `/255·2−1`, as f32 CHW `[3, side, side]` written into an output tensor at
//! an element offset (camera `c` of an images buffer `[C, 3, side, side]` at
//! `c·3·side²`). The frame is uploaded as its bytes, four to a `u32` word.
//!
//! What openpi does, step by step, and how it is followed here:
//! - the size: `ratio = max(w/side, h/side)`, resized `int(h/ratio)` ×
//!   `int(w/ratio)`, in f64 as Python computes it ([`ResizePlan::new`]);
//! - `jax.image.resize(method="linear")`: per axis whose size changes, a
//!   weight matrix ([`ResizePlan`]'s [`AxisWeights`], computed on the host
//!   in f32 as jax's `compute_weight_mat`: a triangle kernel, widened by
//!   `1/scale` when shrinking (antialiasing), each output's weights divided
//!   by their sum, zero where the sum is below `1000·ε`); an axis whose size
//!   does not change is skipped, as jax skips it (a frame already
//!   side×side passes untouched). The two contractions are nested in the
//!   order jax's `einsum` path takes them (opt_einsum's cheapest order:
//!   rows first when `W·rh·(H + rw) ≤ H·rw·(W + rh)`); the GPU does the sums;
//! - `round` (half to even) and clip to 0..=255, on the GPU;
//! - zero padding, centred: `pad0 = (side − size) // 2` before, the rest after;
//! - `/255·2−1` (openpi's `Observation.from_dict`), through a 256-entry table
//!   computed on the host, so the GPU's f32 division cannot differ from it.
//!
//! Exactness: the weights follow XLA:CPU's compiled graph (the division by
//! the kernel scale is a multiplication by its reciprocal; the column sums
//! add windows of 32 inputs, then the window sums, as XLA's tree reduction
//! does; the summed weights are computed with a fused multiply-add, as
//! XLA's code for that loop is), which leaves a few weights an ulp off
//! jax's for some shapes (XLA contracts other loops into FMAs or not by
//! shape). The sums themselves are in XLA's matrix-multiply order on its
//! side and in tap order here: the f32 totals can differ by a few ulp, so a
//! total within an ulp or so of `k + 0.5` may round the other way. The
//! result: every pixel within 1 level of openpi's, all but a fraction of a
//! percent equal (tests/kernels/resize.rs prints the figures per size).
//!
//! Two kernels ([`ResizeVariant`], chosen per adapter in
//! [`crate::KernelChoice`]), equal bit for bit: the fused one sums both axes per
//! output pixel; the separable one (the default, several times faster on
//! lavapipe and llvmpipe) stores each inner sum once per input line as an
//! f32 intermediate and adds the outer sums over it in the same order. The
//! GPU's totals are the reference's exactly (tests/kernels/resize.rs requires
//! equality on both backends for both kernels).
//!
//! Large frames: one storage binding holds at most
//! [`Gpu::max_binding_size`] bytes (128 MiB on lavapipe; an 8192×8192 frame
//! is 192 MiB). The output rows are cut into bands, each one dispatch that
//! binds only the input rows its rows read (from an offset aligned to the
//! adapter's `min_storage_buffer_offset_alignment`). A frame where a single
//! output row reads more than one binding holds (a tiny side with a huge
//! frame) is refused with [`Error::TooLarge`]. Only the fused kernel reads
//! in bands: a frame (or intermediate) above one binding falls back to it.

use crate::dispatch::{dispatch_ranges, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// The largest frame side (height or width) and output side accepted.
pub const MAX_SIDE: usize = 8192;

const WG: u32 = 64;
const OP: &str = "resize";

uniform! {
    pub(crate) struct Params {
        side: u32,
        height: u32,
        width: u32,
        rh: u32,
        rw: u32,
        pad_top: u32,
        pad_left: u32,
        rows_first: u32,
        taps_r: u32,
        taps_c: u32,
        out_offset: u32,
        in_base: u32,
        y0: u32,
        y1: u32,
        col_start_at: u32,
        row_w_at: u32,
        col_w_at: u32,
        lut_at: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

uniform! {
    pub(crate) struct SeparableParams {
        side: u32,
        rh: u32,
        rw: u32,
        pad_top: u32,
        pad_left: u32,
        taps_r: u32,
        taps_c: u32,
        out_offset: u32,
        row_bytes: u32,
        quads: u32,
        last_row: u32,
        last_col: u32,
        col_start_at: u32,
        row_w_at: u32,
        col_w_at: u32,
        lut_at: u32,
    }
}

/// Which kernel a [`Resize`] records. Both give the same values, bit for
/// bit (the reference's sums in the reference's order).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResizeVariant {
    /// `resize.wgsl`: one invocation per output pixel sums every tap of
    /// both axes (taps_r · taps_c byte loads per pixel).
    Fused,
    /// `resize_separable.wgsl`: the inner sum per input line into an f32
    /// intermediate, then the outer sum: two dispatches, taps_r + taps_c
    /// loads per value. Needs the frame and the intermediate each within one
    /// binding; a frame that is not falls back to [`ResizeVariant::Fused`]
    /// (read in bands).
    Separable,
}

impl ResizeVariant {
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "fused" => Some(Self::Fused),
            "separable" => Some(Self::Separable),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Fused => "fused",
            Self::Separable => "separable",
        }
    }

    /// `resize=` in `D2VLA_KERNELS` (`fused` | `separable`) if given, else
    /// the separable kernel: faster on every adapter measured
    /// (benches/resize.rs).
    pub(crate) fn choose(forced: Option<&str>) -> Result<Self> {
        match forced {
            None => Ok(Self::Separable),
            Some(v) => Self::from_name(v).ok_or_else(|| {
                Error::version(
                    "resize",
                    format!("unknown version '{v}' (fused or separable)"),
                )
            }),
        }
    }
}

mod plan;
pub use plan::*;

/// `v/255·2−1` in f32, as openpi's `Observation.from_dict` scales uint8 images.
fn scaled(v: u8) -> f32 {
    v as f32 / 255.0 * 2.0 - 1.0
}

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

fn u32_of(v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(OP, format!("size {v} does not fit in u32")))
}

/// The resize of frames of one size to one side, into one place of one
/// output tensor: its pipelines, the frame, weight and intermediate buffers
/// and the dispatches, recorded once. Per call, [`Resize::write`] uploads
/// the frame's bytes; the [`Resize::dispatches`] then go into the
/// submission (after the write, before whatever reads the output).
pub struct Resize {
    plan: ResizePlan,
    variant: ResizeVariant,
    frame: wgpu::Buffer,
    _tables: wgpu::Buffer,
    _mid: Option<wgpu::Buffer>,
    dispatches: Vec<Dispatch>,
}

impl std::fmt::Debug for Resize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Resize")
            .field("height", &self.plan.height)
            .field("width", &self.plan.width)
            .field("side", &self.plan.side)
            .field("variant", &self.variant)
            .field("dispatches", &self.dispatches.len())
            .finish()
    }
}

/// Where each table starts in the tables buffer (u32 words): row starts at
/// 0, then column starts, row weights, column weights, the lut.
struct Tables {
    words: Vec<u32>,
    col_start_at: u32,
    row_w_at: u32,
    col_w_at: u32,
    lut_at: u32,
}

impl Tables {
    fn new(plan: &ResizePlan) -> Result<Self> {
        let (r, c) = (&plan.rows, &plan.cols);
        let col_start_at = r.start.len();
        let row_w_at = col_start_at + c.start.len();
        let col_w_at = row_w_at + r.weights.len();
        let lut_at = col_w_at + c.weights.len();
        let mut words: Vec<u32> = Vec::with_capacity(lut_at + 256);
        words.extend(&r.start);
        words.extend(&c.start);
        words.extend(r.weights.iter().map(|v| v.to_bits()));
        words.extend(c.weights.iter().map(|v| v.to_bits()));
        words.extend((0..=255u8).map(|v| scaled(v).to_bits()));
        Ok(Tables {
            words,
            col_start_at: u32_of(col_start_at)?,
            row_w_at: u32_of(row_w_at)?,
            col_w_at: u32_of(col_w_at)?,
            lut_at: u32_of(lut_at)?,
        })
    }
}

/// The separable kernel's intermediate: f32 r, g, b, one per input column
/// (rounded up to 4) of each resized row (rows first) or one per resized
/// column of each input row.
fn mid_bytes(plan: &ResizePlan) -> u64 {
    let pixels = if plan.rows_first {
        plan.resized_height * plan.width.next_multiple_of(4)
    } else {
        plan.height * plan.resized_width
    };
    (pixels as u64 * 12).max(16)
}

/// The frame buffer's size: the frame rounded up to 16 bytes, with at least
/// 16 bytes past it for the separable kernel's loads of 4 pixels (from the
/// last pixels of a row, up to 9 bytes of the next row, or past the frame,
/// plus the word a load from inside a word takes).
fn frame_size(plan: &ResizePlan, variant: ResizeVariant) -> u64 {
    let bytes = (plan.height * plan.width * 3) as u64;
    match variant {
        ResizeVariant::Fused => bytes.next_multiple_of(16),
        ResizeVariant::Separable => (bytes + 16).next_multiple_of(16),
    }
}

impl Resize {
    /// Frames of `height × width` (RGB uint8 HWC) resized to `side × side`
    /// into `out` (f32, one buffer) at elements `offset .. offset + 3·side²`,
    /// by the adapter's kernel (`Kernels::variants().resize`).
    pub fn new(
        k: &Kernels,
        height: usize,
        width: usize,
        side: usize,
        out: &Tensor,
        offset: usize,
    ) -> Result<Self> {
        Self::with_variant(k, k.variants().resize, height, width, side, out, offset)
    }

    /// [`Resize::new`] by the given kernel (benches and tests compare them).
    /// [`ResizeVariant::Separable`] falls back to the fused kernel where the
    /// frame or the intermediate does not fit one binding ([`Resize::variant`]
    /// says which was recorded).
    pub fn with_variant(
        k: &Kernels,
        variant: ResizeVariant,
        height: usize,
        width: usize,
        side: usize,
        out: &Tensor,
        offset: usize,
    ) -> Result<Self> {
        let plan = ResizePlan::new(height, width, side)?;
        if out.dtype() != DType::F32 {
            return Err(Error::DType {
                op: OP,
                expected: "an f32 output".into(),
                found: out.dtype().to_string(),
            });
        }
        let n_out = 3 * side * side;
        if offset.checked_add(n_out).is_none_or(|e| e > out.len()) {
            return Err(Error::shape(
                OP,
                format!(
                    "{n_out} values at offset {offset} run past the end of the output {:?}",
                    out.shape()
                ),
            ));
        }
        let gpu = k.gpu();
        let limit = gpu.max_binding_size();
        let variant = match variant {
            ResizeVariant::Separable
                if frame_size(&plan, variant) > limit || mid_bytes(&plan) > limit =>
            {
                ResizeVariant::Fused
            }
            v => v,
        };
        let tables = Tables::new(&plan)?;
        let frame_size = frame_size(&plan, variant);
        let mid_size = (variant == ResizeVariant::Separable).then(|| mid_bytes(&plan));
        let (frame, tables_buf, mid) = gpu.scoped("allocating resize buffers", || {
            use wgpu::util::DeviceExt;
            gpu.count_buffer();
            gpu.count_buffer();
            let frame = gpu.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("d2vla resize frame"),
                size: frame_size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let t = gpu
                .device()
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("d2vla resize tables"),
                    contents: bytemuck::cast_slice(&tables.words),
                    usage: wgpu::BufferUsages::STORAGE,
                });
            let mid = mid_size.map(|size| {
                gpu.count_buffer();
                gpu.device().create_buffer(&wgpu::BufferDescriptor {
                    label: Some("d2vla resize intermediate"),
                    size,
                    usage: wgpu::BufferUsages::STORAGE,
                    mapped_at_creation: false,
                })
            });
            (frame, t, mid)
        })?;
        let out_buf = out.buffer("resize output")?;
        let dispatches = match &mid {
            None => fused(
                k,
                &plan,
                &tables,
                &frame,
                frame_size,
                &tables_buf,
                out_buf,
                offset,
            )?,
            Some(mid) => separable(k, &plan, &tables, &frame, &tables_buf, mid, out_buf, offset)?,
        };
        Ok(Resize {
            plan,
            variant,
            frame,
            _tables: tables_buf,
            _mid: mid,
            dispatches,
        })
    }

    /// Uploads one frame (`height·width·3` bytes, RGB uint8 HWC) for the
    /// next submission of [`Resize::dispatches`]. Queued with the queue's
    /// `write_buffer`: no copy of the frame but its last partial word.
    pub fn write(&self, gpu: &Gpu, data: &[u8]) -> Result<()> {
        check_data(data, self.plan.height, self.plan.width)?;
        let whole = data.len() / 4 * 4;
        gpu.scoped("uploading a camera frame", || {
            if whole > 0 {
                gpu.queue().write_buffer(&self.frame, 0, &data[..whole]);
            }
            if whole < data.len() {
                // write_buffer takes whole words: the tail, padded with zeros.
                let mut tail = [0u8; 4];
                tail[..data.len() - whole].copy_from_slice(&data[whole..]);
                gpu.queue().write_buffer(&self.frame, whole as u64, &tail);
            }
        })
    }

    /// The dispatches that resize the last written frame into the output:
    /// separable, two (one where the frame is all padding); fused, one per
    /// band of output rows (one for any frame within one binding).
    pub fn dispatches(&self) -> &[Dispatch] {
        &self.dispatches
    }

    pub fn plan(&self) -> &ResizePlan {
        &self.plan
    }

    /// The kernel recorded.
    pub fn variant(&self) -> ResizeVariant {
        self.variant
    }
}

/// The fused kernel's dispatches: one per band of output rows.
#[allow(clippy::too_many_arguments)]
fn fused(
    k: &Kernels,
    plan: &ResizePlan,
    tables: &Tables,
    frame: &wgpu::Buffer,
    frame_size: u64,
    tables_buf: &wgpu::Buffer,
    out_buf: &wgpu::Buffer,
    offset: usize,
) -> Result<Vec<Dispatch>> {
    let gpu = k.gpu();
    let (r, c, side) = (&plan.rows, &plan.cols, plan.side);
    let pipeline = k.pipeline(&RESIZE, "resize", &[("WG", WG as f64)])?;
    let base = Params {
        side: u32_of(side)?,
        height: u32_of(plan.height)?,
        width: u32_of(plan.width)?,
        rh: u32_of(plan.resized_height)?,
        rw: u32_of(plan.resized_width)?,
        pad_top: u32_of(plan.pad_top)?,
        pad_left: u32_of(plan.pad_left)?,
        rows_first: plan.rows_first as u32,
        taps_r: u32_of(r.taps)?,
        taps_c: u32_of(c.taps)?,
        out_offset: u32_of(offset)?,
        in_base: 0,
        y0: 0,
        y1: 0,
        col_start_at: tables.col_start_at,
        row_w_at: tables.row_w_at,
        col_w_at: tables.col_w_at,
        lut_at: tables.lut_at,
        _pad0: 0,
        _pad1: 0,
    };
    let mut dispatches = Vec::new();
    for band in bands(gpu, plan, frame_size)? {
        let params = Params {
            in_base: u32_of(band.offset as usize)?,
            y0: u32_of(band.rows.start)?,
            y1: u32_of(band.rows.end)?,
            ..base
        };
        let groups = u32_of((band.rows.len() * side).div_ceil(WG as usize))?;
        dispatches.push(dispatch_ranges(
            gpu,
            OP,
            pipeline.clone(),
            Some(&params),
            &[
                wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: frame,
                    offset: band.offset,
                    size: wgpu::BufferSize::new(band.size),
                }),
                tables_buf.as_entire_binding(),
                out_buf.as_entire_binding(),
            ],
            grid_1d(gpu, groups),
        )?);
    }
    Ok(dispatches)
}

/// The separable kernel's dispatches: the inner sums into `mid` (none where
/// the frame is all padding), then the outer sums and the padding.
#[allow(clippy::too_many_arguments)]
fn separable(
    k: &Kernels,
    plan: &ResizePlan,
    tables: &Tables,
    frame: &wgpu::Buffer,
    tables_buf: &wgpu::Buffer,
    mid: &wgpu::Buffer,
    out_buf: &wgpu::Buffer,
    offset: usize,
) -> Result<Vec<Dispatch>> {
    let gpu = k.gpu();
    let (rh, rw, side) = (plan.resized_height, plan.resized_width, plan.side);
    let quads = plan.width.div_ceil(4);
    let params = SeparableParams {
        side: u32_of(side)?,
        rh: u32_of(rh)?,
        rw: u32_of(rw)?,
        pad_top: u32_of(plan.pad_top)?,
        pad_left: u32_of(plan.pad_left)?,
        taps_r: u32_of(plan.rows.taps)?,
        taps_c: u32_of(plan.cols.taps)?,
        out_offset: u32_of(offset)?,
        row_bytes: u32_of(plan.width * 3)?,
        quads: u32_of(quads)?,
        last_row: u32_of(plan.height - 1)?,
        last_col: u32_of(plan.width - 1)?,
        col_start_at: tables.col_start_at,
        row_w_at: tables.row_w_at,
        col_w_at: tables.col_w_at,
        lut_at: tables.lut_at,
    };
    let wg = WG as usize;
    let (inner, outer, inner_grid) = if plan.rows_first {
        ("rows_inner", "rows_outer", [quads.div_ceil(wg), rh])
    } else {
        ("cols_inner", "cols_outer", [rw.div_ceil(wg), plan.height])
    };
    let max = gpu.limits().max_compute_workgroups_per_dimension as usize;
    let grid = |g: [usize; 2]| -> Result<[u32; 3]> {
        if g[0] > max || g[1] > max {
            // Not reached within MAX_SIDE (8192 lines, 8192·3/4/64 groups).
            return Err(Error::Invalid {
                op: OP,
                detail: format!("grid {g:?} exceeds {max} workgroups per dimension"),
            });
        }
        Ok([u32_of(g[0])?, u32_of(g[1])?, 1])
    };
    let consts = [("WG", WG as f64)];
    let mut dispatches = Vec::with_capacity(2);
    if rh > 0 && rw > 0 {
        dispatches.push(dispatch_ranges(
            gpu,
            OP,
            k.pipeline(&RESIZE_SEPARABLE, inner, &consts)?,
            Some(&params),
            &[
                frame.as_entire_binding(),
                tables_buf.as_entire_binding(),
                mid.as_entire_binding(),
            ],
            grid(inner_grid)?,
        )?);
    }
    dispatches.push(dispatch_ranges(
        gpu,
        OP,
        k.pipeline(&RESIZE_SEPARABLE, outer, &consts)?,
        Some(&params),
        &[
            tables_buf.as_entire_binding(),
            mid.as_entire_binding(),
            out_buf.as_entire_binding(),
        ],
        grid([side.div_ceil(wg), side])?,
    )?);
    Ok(dispatches)
}

/// A band of output rows and the window of the frame buffer it binds.
struct Band {
    rows: std::ops::Range<usize>,
    offset: u64,
    size: u64,
}

/// Cuts the output rows into bands whose input rows fit one binding: a
/// single band (the whole frame) when it fits.
fn bands(gpu: &Gpu, plan: &ResizePlan, frame_size: u64) -> Result<Vec<Band>> {
    let limit = gpu.max_binding_size();
    let side = plan.side;
    if frame_size <= limit {
        return Ok(vec![Band {
            rows: 0..side,
            offset: 0,
            size: frame_size,
        }]);
    }
    let align = u64::from(gpu.limits().min_storage_buffer_offset_alignment).max(4);
    let row_bytes = (plan.width * 3) as u64;
    // The window for input rows a..b: from a's first byte rounded down to
    // the alignment, to b's end rounded up to a word.
    let window = |rows: &std::ops::Range<usize>| {
        let start = rows.start as u64 * row_bytes / align * align;
        let end = (rows.end as u64 * row_bytes)
            .next_multiple_of(4)
            .min(frame_size);
        (start, end - start)
    };
    let mut out = Vec::new();
    let mut y = 0;
    while y < side {
        let Some(first) = plan.rows_read(y) else {
            // Padding rows read nothing: bind the first word-aligned window.
            let mut end = y + 1;
            while end < side && plan.rows_read(end).is_none() {
                end += 1;
            }
            out.push(Band {
                rows: y..end,
                offset: 0,
                size: align.min(frame_size),
            });
            y = end;
            continue;
        };
        let mut reads = first.clone();
        let (_, size) = window(&reads);
        if size > limit {
            return Err(Error::TooLarge {
                what: format!(
                    "resizing a {}×{} frame to {side}: output row {y} reads input rows {first:?}",
                    plan.height, plan.width
                ),
                needed: size,
                limit,
            });
        }
        let mut end = y + 1;
        while end < side {
            let Some(next) = plan.rows_read(end) else {
                break;
            };
            let joined = reads.start.min(next.start)..reads.end.max(next.end);
            if window(&joined).1 > limit {
                break;
            }
            reads = joined;
            end += 1;
        }
        let (offset, size) = window(&reads);
        out.push(Band {
            rows: y..end,
            offset,
            size,
        });
        y = end;
    }
    Ok(out)
}

// The WGSL modules of this family (`shaders/resize/`), and the host constants
// generated into them.

pub const RESIZE: Shader = Shader {
    name: "resize",
    files: &[wgsl!("resize/resize.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const RESIZE_SEPARABLE: Shader = Shader {
    name: "resize_separable",
    files: &[wgsl!("resize/resize_separable.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&RESIZE, &RESIZE_SEPARABLE];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_follows_openpi() {
        let p = ResizePlan::new(480, 640, 224).unwrap();
        assert_eq!((p.resized_height, p.resized_width), (168, 224));
        assert_eq!((p.pad_top, p.pad_left), (28, 0));
        assert!(p.rows_first);
        let p = ResizePlan::new(640, 480, 224).unwrap();
        assert_eq!((p.resized_height, p.resized_width), (224, 168));
        assert!(!p.rows_first);
        let p = ResizePlan::new(223, 225, 224).unwrap();
        assert_eq!((p.resized_height, p.resized_width), (222, 223));
        assert_eq!((p.pad_top, p.pad_left), (1, 0));
        assert!(!p.rows_first);
        let p = ResizePlan::new(1, 300, 224).unwrap();
        assert_eq!((p.resized_height, p.resized_width), (0, 224));
        let p = ResizePlan::new(224, 224, 224).unwrap();
        assert_eq!(p.rows, AxisWeights::identity(224));
        assert_eq!(p.cols, AxisWeights::identity(224));
    }

    #[test]
    fn weights_are_normalised_and_antialiased() {
        // Shrinking by 2: the triangle is widened to ±2 inputs, so an output
        // reads 4 inputs (weights 1/8, 3/8, 3/8, 1/8 away from the edges).
        let a = AxisWeights::linear(8, 4);
        assert_eq!(a.taps, 4);
        assert_eq!(&a.weights[4..8], &[0.125, 0.375, 0.375, 0.125]);
        assert_eq!(a.start[1], 1);
        for j in 0..4 {
            let s: f32 = a.weights[j * 4..(j + 1) * 4].iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "output {j} sums to {s}");
        }
        // Growing: plain interpolation, two taps.
        let a = AxisWeights::linear(4, 8);
        assert_eq!(a.taps, 2);
    }
}
