//! The one buffer a call comes back through: at the end of the call's
//! submission the solve's actions and the read views of the consumers that
//! ran (`p`, `s` for a slow call, `f` for a fast one: the reply's history
//! tokens, the trace's views) are copied into one staging buffer, made when
//! the episode starts, which is mapped once. The call's kind and step are
//! the host's (the schedule decides them), so nothing else comes back.
//!
//! Layout (bytes, each part its tensor's whole buffer): the slow solve's
//! Euler state, then the fast solve's, then per consumer `p`, `s`, `f` its
//! view's count and entries.

use std::sync::mpsc::Receiver;

use d2vla_kernels::select::ViewBuffers;
use d2vla_kernels::{DType, Gpu, Tensor};

use crate::call::CallKind;
use crate::error::{EngineError, Result};

/// One tensor's place in the staging buffer.
struct Part {
    tensor: Tensor,
    offset: u64,
    bytes: u64,
}

/// What one kind of call brings back: the solve's Euler state `[junk + H, D]`
/// (the actions are its rows from `junk`), and its consumers' views.
struct Brought {
    x: Part,
    junk: usize,
    views: Vec<(Part, Part)>,
}

/// A call's words as mapped, read by [`Readout::actions`] and
/// [`Readout::views`].
pub(crate) struct Words(Vec<u32>);

/// The episode's staging buffer and where each part lands in it.
pub(crate) struct Readout {
    staging: wgpu::Buffer,
    slow: Brought,
    fast: Option<Brought>,
}

/// A view's count and entries words, one per consumer that ran.
pub(crate) type ViewWords<'a> = Vec<(&'a [u32], &'a [u32])>;

impl Readout {
    /// `slow`/`fast`: each solve's Euler state and rows before the actions,
    /// and the views its call reads (`[p, s]`, `[f]`).
    pub fn new(
        gpu: &Gpu,
        slow: ((&Tensor, usize), [&ViewBuffers; 2]),
        fast: Option<((&Tensor, usize), &ViewBuffers)>,
    ) -> Result<Self> {
        let mut end = 0u64;
        let mut part = |t: &Tensor| -> Result<Part> {
            let bytes = t.buffer("a call's readout")?.size();
            let p = Part {
                tensor: t.clone(),
                offset: end,
                bytes,
            };
            end += bytes;
            Ok(p)
        };
        let mut brought =
            |(x, junk): (&Tensor, usize), views: &[&ViewBuffers]| -> Result<Brought> {
                if x.dtype() != DType::F32 {
                    return Err(EngineError::Internal(
                        "the Euler state must be f32 to read back".into(),
                    ));
                }
                Ok(Brought {
                    x: part(x)?,
                    junk,
                    views: views
                        .iter()
                        .map(|v| Ok((part(&v.count)?, part(&v.entries)?)))
                        .collect::<Result<_>>()?,
                })
            };
        let slow = brought(slow.0, &slow.1)?;
        let fast = fast.map(|(x, f)| brought(x, &[f])).transpose()?;
        let staging = gpu.scoped("allocating a call's readout", || {
            gpu.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("d2vla call readout"),
                size: end.max(4),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        Ok(Readout {
            staging,
            slow,
            fast,
        })
    }

    fn brought(&self, kind: CallKind) -> Result<&Brought> {
        match kind {
            CallKind::Slow => Ok(&self.slow),
            CallKind::Fast => self.fast.as_ref().ok_or_else(|| {
                EngineError::Internal("a fast call was scheduled without a fast path".into())
            }),
        }
    }

    /// Copies what a call of `kind` brings back into the staging buffer, at
    /// the end of the call's commands.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder, kind: CallKind) -> Result<()> {
        let b = self.brought(kind)?;
        let parts = std::iter::once(&b.x).chain(b.views.iter().flat_map(|(c, e)| [c, e]));
        for p in parts {
            let src = p.tensor.buffer("a call's readout")?;
            enc.copy_buffer_to_buffer(src, 0, &self.staging, p.offset, p.bytes);
        }
        Ok(())
    }

    /// Asks for the staging buffer once the submission is done; the answer
    /// comes when the caller waits on the device.
    pub fn map(&self) -> Receiver<std::result::Result<(), wgpu::BufferAsyncError>> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        rx
    }

    /// The mapped words (after the wait), the buffer unmapped again.
    pub fn read(
        &self,
        mapped: Receiver<std::result::Result<(), wgpu::BufferAsyncError>>,
    ) -> Result<Words> {
        let failed = |e: String| EngineError::Gpu(d2vla_kernels::Error::Readback(e));
        mapped
            .recv()
            .map_err(|e| failed(e.to_string()))?
            .map_err(|e| failed(e.to_string()))?;
        let words = self.staging.get_mapped_range(..).map(|bytes| {
            bytes
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        });
        self.staging.unmap();
        Ok(Words(words.map_err(|e| failed(e.to_string()))?))
    }

    /// The call's actions `[H, D]`: the Euler state's rows from `junk`.
    pub fn actions(&self, words: &Words, kind: CallKind) -> Result<Vec<f32>> {
        let b = self.brought(kind)?;
        let x = &b.x.tensor;
        let (rows, d) = match x.shape() {
            [rows, d] => (*rows, *d),
            _ => return Err(EngineError::Internal("the Euler state must be 2-D".into())),
        };
        let stride = x.row_words();
        let w = slice(words, &b.x);
        Ok((b.junk..rows)
            .flat_map(|r| {
                w[r * stride..r * stride + d]
                    .iter()
                    .map(|&v| f32::from_bits(v))
            })
            .collect())
    }

    /// The views' (count, entries) words of the consumers a call of `kind`
    /// read, in order (`p`, `s` or `f`).
    pub fn views<'w>(&self, words: &'w Words, kind: CallKind) -> Result<ViewWords<'w>> {
        let b = self.brought(kind)?;
        Ok(b.views
            .iter()
            .map(|(c, e)| (slice(words, c), slice(words, e)))
            .collect())
    }
}

fn slice<'w>(words: &'w Words, p: &Part) -> &'w [u32] {
    let at = (p.offset / 4) as usize;
    &words.0[at..at + (p.bytes / 4) as usize]
}
