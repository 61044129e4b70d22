//! Typed device tensors.
//!
//! Storage is always 32-bit words: f32 as is, bf16 two per `u32` (element
//! `2j` in the low half, `2j+1` in the high half) and unpacked in the shader,
//! u32 for indices. A tensor is a sequence of rows along its leading
//! dimension (a 1-D tensor is one row); each row starts on a word boundary and
//! may be padded (GEMM weights pad rows to 16 bytes so the shader can load
//! `vec4<u32>`).
//!
//! A tensor larger than the adapter's storage-binding limit is split along
//! its rows into several buffers ([`Part`]s), each within the limit; kernels
//! that read such tensors (GEMM weights, the embedding table) dispatch once
//! per part.

use std::ops::Range;

use half::bf16;

use crate::error::{Error, Result};
use crate::gpu::Gpu;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    /// bfloat16, stored two per `u32`.
    BF16,
    U32,
    /// A GEMM weight quantized to int8 with an f32 scale per `group` values
    /// of a row (SPEC §11); built by `gemm::quant`, which documents the
    /// row layout (the row's values, then its scales).
    Int8 {
        group: u32,
    },
    /// As [`DType::Int8`], 4-bit values (two a byte).
    Int4 {
        group: u32,
    },
}

impl DType {
    /// Storage words for `n` elements of one row (a quantized weight's row:
    /// its values in whole 16-byte loads, then its scales in whole 16 bytes).
    pub fn words(self, n: usize) -> usize {
        match self {
            DType::F32 | DType::U32 => n,
            DType::BF16 => n.div_ceil(2),
            DType::Int8 { group } | DType::Int4 { group } => {
                let scales = n.div_ceil(group.max(1) as usize).next_multiple_of(4);
                4 * self.quant_loads(n) + scales
            }
        }
    }

    /// The 16-byte loads a quantized row of `n` values takes (0 otherwise).
    pub fn quant_loads(self, n: usize) -> usize {
        match self {
            DType::Int8 { .. } => n.div_ceil(16),
            DType::Int4 { .. } => n.div_ceil(32),
            _ => 0,
        }
    }

    /// Whether this is a quantized weight format.
    pub fn is_quantized(self) -> bool {
        matches!(self, DType::Int8 { .. } | DType::Int4 { .. })
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::BF16 => "bf16",
            DType::U32 => "u32",
            DType::Int8 { .. } => "int8",
            DType::Int4 { .. } => "int4",
        })
    }
}

/// How rows are laid out in storage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowPadding {
    /// Rows are `dtype.words(row_len)` words.
    Dense,
    /// Rows are padded with zeros to a multiple of 4 words (16 bytes).
    Vec4,
}

/// One buffer of a tensor, holding the leading-dimension rows `rows`.
#[derive(Clone, Debug)]
pub struct Part {
    pub buffer: wgpu::Buffer,
    pub rows: Range<usize>,
}

/// A device tensor. `clone` is a second handle to the same device buffers
/// (blocks recorded for different ring slots share their scratch that way).
#[derive(Clone, Debug)]
pub struct Tensor {
    shape: Vec<usize>,
    dtype: DType,
    row_words: usize,
    parts: Vec<Part>,
}

pub(crate) fn rows_and_len(shape: &[usize]) -> (usize, usize) {
    match shape {
        [] => (1, 1),
        [n] => (1, *n),
        [r, rest @ ..] => (*r, rest.iter().product()),
    }
}

/// Packs f32 values as bf16 (round to nearest even), two per word, padding
/// each row of `row_len` elements to `row_words` words.
pub fn pack_bf16_rows(data: &[f32], row_len: usize, row_words: usize) -> Vec<u32> {
    let rows = data.len().checked_div(row_len).unwrap_or(0);
    let mut out = vec![0u32; rows * row_words];
    for r in 0..rows {
        let row = &data[r * row_len..(r + 1) * row_len];
        for (j, &v) in row.iter().enumerate() {
            let bits = bf16::from_f32(v).to_bits() as u32;
            out[r * row_words + j / 2] |= bits << (16 * (j % 2));
        }
    }
    out
}

/// The value a bf16 weight holds once stored: what GPU kernels compute with.
pub fn round_bf16(v: f32) -> f32 {
    bf16::from_f32(v).to_f32()
}

impl Tensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Storage words per leading-dimension row (the row stride).
    pub fn row_words(&self) -> usize {
        self.row_words
    }
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }
    /// Bytes on the device.
    pub fn bytes(&self) -> u64 {
        self.parts.iter().map(|p| p.buffer.size()).sum()
    }
    /// The tensor's only buffer; an error if it had to be split.
    pub fn buffer(&self, what: &str) -> Result<&wgpu::Buffer> {
        match self.parts.as_slice() {
            [p] => Ok(&p.buffer),
            _ => Err(Error::TooLarge {
                what: format!("{what} {:?} {}", self.shape, self.dtype),
                needed: self.bytes(),
                limit: self.parts[0].buffer.size(),
            }),
        }
    }

    /// Allocates a zeroed tensor.
    pub fn zeros(gpu: &Gpu, shape: &[usize], dtype: DType) -> Result<Self> {
        Self::alloc(gpu, shape, dtype, RowPadding::Dense, None)
    }

    pub fn from_f32(gpu: &Gpu, shape: &[usize], data: &[f32]) -> Result<Self> {
        Self::upload(gpu, shape, DType::F32, RowPadding::Dense, data)
    }

    pub fn from_u32(gpu: &Gpu, shape: &[usize], data: &[u32]) -> Result<Self> {
        check_len("Tensor::from_u32", shape, data.len())?;
        Self::alloc(gpu, shape, DType::U32, RowPadding::Dense, Some(data))
    }

    /// Uploads f32 values stored as `dtype` (f32 or bf16) with the given row padding.
    pub fn upload(
        gpu: &Gpu,
        shape: &[usize],
        dtype: DType,
        padding: RowPadding,
        data: &[f32],
    ) -> Result<Self> {
        check_len("Tensor::upload", shape, data.len())?;
        let (_, row_len) = rows_and_len(shape);
        let row_words = row_words(dtype, row_len, padding);
        let words: Vec<u32> = match dtype {
            DType::F32 => {
                if row_words == row_len {
                    bytemuck::cast_slice(data).to_vec()
                } else {
                    let mut w = vec![0u32; data.len() / row_len.max(1) * row_words];
                    for (r, row) in data.chunks(row_len.max(1)).enumerate() {
                        w[r * row_words..r * row_words + row_len]
                            .copy_from_slice(bytemuck::cast_slice(row));
                    }
                    w
                }
            }
            DType::BF16 => pack_bf16_rows(data, row_len, row_words),
            other => {
                return Err(Error::DType {
                    op: "Tensor::upload",
                    expected: "f32 or bf16 (quantized weights: gemm::quant)".into(),
                    found: other.to_string(),
                })
            }
        };
        Self::alloc(gpu, shape, dtype, padding, Some(&words))
    }

    /// A GEMM weight `[N, K]`: rows padded to 16 bytes.
    pub fn weight(gpu: &Gpu, shape: [usize; 2], dtype: DType, data: &[f32]) -> Result<Self> {
        Self::upload(gpu, &shape, dtype, RowPadding::Vec4, data)
    }

    /// A weight `[N, K]` from its storage words as they are, rows of
    /// `dtype.words(K)` padded to 16 bytes (a quantized weight's rows).
    pub fn weight_from_words(
        gpu: &Gpu,
        shape: [usize; 2],
        dtype: DType,
        words: &[u32],
    ) -> Result<Self> {
        let row_words = row_words(dtype, shape[1], RowPadding::Vec4);
        if words.len() != shape[0] * row_words {
            return Err(Error::shape(
                "Tensor::weight_from_words",
                format!(
                    "{shape:?} {dtype} takes {} words, got {}",
                    shape[0] * row_words,
                    words.len()
                ),
            ));
        }
        Self::alloc(gpu, &shape, dtype, RowPadding::Vec4, Some(words))
    }

    fn alloc(
        gpu: &Gpu,
        shape: &[usize],
        dtype: DType,
        padding: RowPadding,
        words: Option<&[u32]>,
    ) -> Result<Self> {
        let (rows, row_len) = rows_and_len(shape);
        let row_words = row_words(dtype, row_len, padding);
        let row_bytes = (row_words as u64 * 4).max(4);
        let limit = gpu.max_binding_size();
        if row_bytes > limit {
            return Err(Error::TooLarge {
                what: format!("one row of tensor {shape:?} {dtype}"),
                needed: row_bytes,
                limit,
            });
        }
        // Parts hold an even number of rows (when they hold more than one), so
        // row pairs (the GeGLU weight's gate/up interleave) never straddle two.
        let mut rows_per_part = ((limit / row_bytes) as usize).max(1);
        if rows_per_part > 1 && rows_per_part < rows {
            rows_per_part &= !1;
        }
        let mut parts = Vec::new();
        let mut start = 0;
        loop {
            let end = (start + rows_per_part).min(rows);
            let n_words = (end - start) * row_words;
            // Never a zero-sized buffer, and whole 16-byte units, so any
            // tensor can be bound as an array of vec4.
            let size = ((n_words as u64) * 4).max(16).next_multiple_of(16);
            let buffer = gpu.scoped("allocating a tensor", || {
                gpu.count_buffer();
                let b = gpu.device().create_buffer(&wgpu::BufferDescriptor {
                    label: Some("d2vla tensor"),
                    size,
                    usage: wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                if let Some(words) = words {
                    let slice = &words[start * row_words..end * row_words];
                    if !slice.is_empty() {
                        gpu.queue().write_buffer(&b, 0, bytemuck::cast_slice(slice));
                    }
                }
                b
            })?;
            parts.push(Part {
                buffer,
                rows: start..end,
            });
            start = end;
            if start >= rows {
                break;
            }
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            dtype,
            row_words,
            parts,
        })
    }

    /// Overwrites the whole tensor from f32 values (f32 tensors only).
    pub fn write_f32(&self, gpu: &Gpu, data: &[f32]) -> Result<()> {
        if self.dtype != DType::F32 {
            return Err(Error::DType {
                op: "Tensor::write_f32",
                expected: "f32".into(),
                found: self.dtype.to_string(),
            });
        }
        self.write_words(gpu, bytemuck::cast_slice(data), self.len())
    }

    pub fn write_u32(&self, gpu: &Gpu, data: &[u32]) -> Result<()> {
        if self.dtype != DType::U32 {
            return Err(Error::DType {
                op: "Tensor::write_u32",
                expected: "u32".into(),
                found: self.dtype.to_string(),
            });
        }
        self.write_words(gpu, data, self.len())
    }

    /// Overwrites `data.len()` values from element `offset` on (f32 tensors
    /// without row padding): one stored block of a ring, one row of inputs.
    pub fn write_f32_at(&self, gpu: &Gpu, offset: usize, data: &[f32]) -> Result<()> {
        if self.dtype != DType::F32 {
            return Err(Error::DType {
                op: "Tensor::write_f32_at",
                expected: "f32".into(),
                found: self.dtype.to_string(),
            });
        }
        self.write_words_at(gpu, offset, bytemuck::cast_slice(data))
    }

    /// [`Tensor::write_f32_at`] for u32 tensors.
    pub fn write_u32_at(&self, gpu: &Gpu, offset: usize, data: &[u32]) -> Result<()> {
        if self.dtype != DType::U32 {
            return Err(Error::DType {
                op: "Tensor::write_u32_at",
                expected: "u32".into(),
                found: self.dtype.to_string(),
            });
        }
        self.write_words_at(gpu, offset, data)
    }

    fn write_words_at(&self, gpu: &Gpu, offset: usize, data: &[u32]) -> Result<()> {
        let end = offset.checked_add(data.len()).filter(|&e| e <= self.len());
        let Some(end) = end else {
            return Err(Error::shape(
                "Tensor::write_at",
                format!(
                    "{} values at offset {offset} run past the end of tensor {:?}",
                    data.len(),
                    self.shape
                ),
            ));
        };
        let (_, row_len) = rows_and_len(&self.shape);
        if self.row_words != row_len {
            return Err(Error::Invalid {
                op: "Tensor::write_at",
                detail: "writing into a row-padded tensor".into(),
            });
        }
        gpu.scoped("writing part of a tensor", || {
            for p in &self.parts {
                let (lo, hi) = (p.rows.start * row_len, p.rows.end * row_len);
                let (a, b) = (offset.max(lo), end.min(hi));
                if a < b {
                    let bytes: &[u8] = bytemuck::cast_slice(&data[a - offset..b - offset]);
                    gpu.queue()
                        .write_buffer(&p.buffer, ((a - lo) * 4) as u64, bytes);
                }
            }
        })
    }

    fn write_words(&self, gpu: &Gpu, data: &[u32], expected: usize) -> Result<()> {
        if data.len() != expected {
            return Err(Error::shape(
                "Tensor::write",
                format!(
                    "tensor {:?} holds {expected} values, got {}",
                    self.shape,
                    data.len()
                ),
            ));
        }
        let (_, row_len) = rows_and_len(&self.shape);
        if self.row_words != row_len {
            return Err(Error::Invalid {
                op: "Tensor::write",
                detail: "writing into a row-padded tensor".into(),
            });
        }
        gpu.scoped("writing a tensor", || {
            for p in &self.parts {
                let s = &data[p.rows.start * row_len..p.rows.end * row_len];
                if !s.is_empty() {
                    gpu.queue()
                        .write_buffer(&p.buffer, 0, bytemuck::cast_slice(s));
                }
            }
        })
    }

    /// Reads the raw storage words of every part, in row order, padding
    /// included, through a staging buffer made for the read.
    pub fn read_words(&self, gpu: &Gpu) -> Result<Vec<u32>> {
        let staging = Readback::new(gpu, self)?;
        self.read_words_with(gpu, &staging)
    }

    /// [`Tensor::read_words`] through a staging buffer kept by the caller,
    /// so a per-call readback allocates nothing on the device.
    pub fn read_words_with(&self, gpu: &Gpu, staging: &Readback) -> Result<Vec<u32>> {
        let total: u64 = self.parts.iter().map(|p| p.buffer.size()).sum();
        if staging.buffer.size() < total {
            return Err(Error::shape(
                "Tensor::read",
                format!(
                    "staging of {} bytes for a tensor of {total}",
                    staging.buffer.size()
                ),
            ));
        }
        let staging = &staging.buffer;
        gpu.scoped("reading a tensor back", || {
            let mut enc = gpu.device().create_command_encoder(&Default::default());
            let mut off = 0;
            for p in &self.parts {
                enc.copy_buffer_to_buffer(&p.buffer, 0, staging, off, p.buffer.size());
                off += p.buffer.size();
            }
            gpu.queue().submit([enc.finish()]);
        })?;
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, ..total, move |r| {
            let _ = tx.send(r);
        });
        gpu.wait("reading a tensor back")?;
        rx.recv()
            .map_err(|e| Error::Readback(e.to_string()))?
            .map_err(|e| Error::Readback(e.to_string()))?;
        let bytes = staging
            .get_mapped_range(..total)
            .map_err(|e| Error::Readback(e.to_string()))?;
        let all: &[u32] = bytemuck::cast_slice(&bytes);
        // Keep only each part's rows (parts may carry a padded tail).
        let mut out = Vec::with_capacity(
            self.parts.iter().map(|p| p.rows.len()).sum::<usize>() * self.row_words,
        );
        let mut off = 0usize;
        for p in &self.parts {
            let n = p.rows.len() * self.row_words;
            out.extend_from_slice(&all[off..off + n]);
            off += (p.buffer.size() / 4) as usize;
        }
        drop(bytes);
        staging.unmap();
        Ok(out)
    }

    /// Downloads as f32 through a kept staging buffer (see [`Readback`]).
    pub fn to_vec_with(&self, gpu: &Gpu, staging: &Readback) -> Result<Vec<f32>> {
        let words = self.read_words_with(gpu, staging)?;
        self.words_to_f32(words)
    }

    /// Downloads as f32 (bf16 widened), row padding removed.
    pub fn to_vec(&self, gpu: &Gpu) -> Result<Vec<f32>> {
        let words = self.read_words(gpu)?;
        self.words_to_f32(words)
    }

    fn words_to_f32(&self, words: Vec<u32>) -> Result<Vec<f32>> {
        let (rows, row_len) = rows_and_len(&self.shape);
        let mut out = Vec::with_capacity(rows * row_len);
        for r in 0..rows {
            let row = &words[r * self.row_words..(r + 1) * self.row_words];
            match self.dtype {
                DType::F32 => out.extend(row[..row_len].iter().map(|&w| f32::from_bits(w))),
                DType::BF16 => out.extend(
                    (0..row_len)
                        .map(|j| bf16::from_bits((row[j / 2] >> (16 * (j % 2))) as u16).to_f32()),
                ),
                DType::U32 => out.extend(row[..row_len].iter().map(|&w| w as f32)),
                DType::Int8 { group } | DType::Int4 { group } => {
                    let scales = &row[4 * self.dtype.quant_loads(row_len)..];
                    let int4 = matches!(self.dtype, DType::Int4 { .. });
                    out.extend((0..row_len).map(|j| {
                        let q = if int4 {
                            ((row[j / 8] >> (4 * (j % 8))) & 15) as i32 - 8
                        } else {
                            (row[j / 4] >> (8 * (j % 4))) as u8 as i8 as i32
                        };
                        q as f32 * f32::from_bits(scales[j / group as usize])
                    }))
                }
            }
        }
        Ok(out)
    }

    pub fn to_vec_u32(&self, gpu: &Gpu) -> Result<Vec<u32>> {
        if self.dtype != DType::U32 {
            return Err(Error::DType {
                op: "Tensor::to_vec_u32",
                expected: "u32".into(),
                found: self.dtype.to_string(),
            });
        }
        let (rows, row_len) = rows_and_len(&self.shape);
        let words = self.read_words(gpu)?;
        Ok((0..rows)
            .flat_map(|r| words[r * self.row_words..r * self.row_words + row_len].to_vec())
            .collect())
    }
}

fn row_words(dtype: DType, row_len: usize, padding: RowPadding) -> usize {
    let w = dtype.words(row_len);
    match padding {
        RowPadding::Dense => w,
        RowPadding::Vec4 => w.next_multiple_of(4),
    }
}

fn check_len(op: &'static str, shape: &[usize], len: usize) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != len {
        return Err(Error::shape(
            op,
            format!("shape {shape:?} holds {n} values, data has {len}"),
        ));
    }
    Ok(())
}

/// A staging buffer for reading one tensor back, made once and kept (the
/// actions of every call come back through one).
pub struct Readback {
    buffer: wgpu::Buffer,
}

impl Readback {
    pub fn new(gpu: &Gpu, tensor: &Tensor) -> Result<Self> {
        let total: u64 = tensor.parts.iter().map(|p| p.buffer.size()).sum();
        let buffer = gpu.scoped("allocating a staging buffer", || {
            gpu.count_buffer();
            gpu.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("d2vla readback"),
                size: total.max(4),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        Ok(Readback { buffer })
    }
}
