//! `d2vla quantize`: a checkpoint rewritten with its matmul weights
//! quantized (SPEC §11). Every tensor keeps its name in the file (ours,
//! openpi's or lerobot's); the weights [`super::quantizable`] says become
//! I8 `[out, in]` or U8 `[out, ⌈in/2⌉]` with `<name>.scale` f32 beside
//! them, every other tensor is copied byte for byte, the header's records
//! are kept and `d2vla.quant` is added. The input is read tensor by tensor
//! from its mapping, so memory stays around the largest tensor.

use std::io::Write;
use std::path::Path;

use d2vla_kernels::gemm::quant::{QuantRows, Scheme};

use super::quant::{out_in, quantizable, Quant, QUANT_KEY};
use super::write::{encode_header_typed, write_atomically};
use super::Checkpoint;
use crate::error::{EngineError, Result};
use crate::layout::tensor_specs;
use crate::progress::Progress;

/// One tensor of the output, in order.
enum Out {
    /// A spec weight quantized: (spec name, stored name, out, in).
    Quantized(String, String, usize, usize),
    /// Copied as it is: (stored name).
    Copied(String),
}

/// What [`quantize_checkpoint`] wrote.
#[derive(Clone, Copy, Debug)]
pub struct QuantizeReport {
    pub quant: Quant,
    /// Weights quantized, and tensors copied as they were.
    pub quantized: usize,
    pub copied: usize,
    pub bytes_in: u64,
    pub bytes_out: u64,
}

/// Writes `src` quantized to `scheme` in groups of `group` (0: the
/// scheme's default) as `out` (through a temporary file: a failure leaves
/// no file). A checkpoint that is already quantized is an error.
pub fn quantize_checkpoint(
    src: &Checkpoint,
    scheme: Scheme,
    group: u32,
    out: impl AsRef<Path>,
) -> Result<QuantizeReport> {
    let out = out.as_ref();
    let shown = out.display().to_string();
    if let Some(q) = src.quant() {
        return Err(EngineError::Checkpoint {
            path: src.path().display().to_string(),
            detail: format!(
                "already quantized ({}): quantize its unquantized checkpoint",
                q.describe()
            ),
        });
    }
    let group = if group == 0 {
        scheme.default_group()
    } else {
        group
    };
    scheme.check_group(group)?;
    let quant = Quant { scheme, group };
    let plan = plan(src);
    let (header, data_len) = header(src, &plan, quant);
    let progress = Progress::new(&format!("quantizing into {shown}"), src.total_bytes());
    let io = |source| EngineError::Io {
        path: shown.clone(),
        source,
    };
    write_atomically(out, |w| {
        w.write_all(&header).map_err(io)?;
        for o in &plan {
            match o {
                Out::Quantized(spec, stored, rows, k) => {
                    let data = src.read_f32(spec)?;
                    let q = QuantRows::quantize(&data, *rows, *k, scheme, group).map_err(|e| {
                        EngineError::Tensor {
                            path: src.path().display().to_string(),
                            tensor: stored.clone(),
                            detail: e.to_string(),
                        }
                    })?;
                    w.write_all(&q.file_bytes()).map_err(io)?;
                    let scales: Vec<u8> = q.scales.iter().flat_map(|s| s.to_le_bytes()).collect();
                    w.write_all(&scales).map_err(io)?;
                    progress.advance(src.entries[stored].range.len() as u64);
                }
                Out::Copied(stored) => {
                    let range = src.entries[stored].range.clone();
                    w.write_all(&src.map[range.clone()]).map_err(io)?;
                    progress.advance(range.len() as u64);
                }
            }
        }
        Ok(())
    })?;
    progress.finish();
    let quantized = plan
        .iter()
        .filter(|o| matches!(o, Out::Quantized(..)))
        .count();
    Ok(QuantizeReport {
        quant,
        quantized,
        copied: plan.len() - quantized,
        bytes_in: src.map.len() as u64,
        bytes_out: header.len() as u64 + data_len,
    })
}

/// The output's header: every tensor's dtype, shape and size, the input's
/// records and `d2vla.quant`.
fn header(src: &Checkpoint, plan: &[Out], quant: Quant) -> (Vec<u8>, u64) {
    let (scheme, group) = (quant.scheme, quant.group);
    let (mut list, mut names, mut shapes) = (Vec::new(), Vec::new(), Vec::new());
    for o in plan {
        match o {
            Out::Quantized(_, stored, rows, k) => {
                let (dtype, shape) = match scheme {
                    Scheme::Int8 => ("I8", src.entries[stored].shape.clone()),
                    Scheme::Int4 => ("U8", vec![*rows, k.div_ceil(2)]),
                };
                let bytes = (rows * scheme.file_row_bytes(*k)) as u64;
                let groups = k.div_ceil(group as usize);
                names.push((stored.clone(), dtype, bytes));
                shapes.push(shape);
                names.push((format!("{stored}.scale"), "F32", (rows * groups * 4) as u64));
                shapes.push(vec![*rows, groups]);
            }
            Out::Copied(stored) => {
                let e = &src.entries[stored];
                names.push((stored.clone(), e.dtype.as_str(), e.range.len() as u64));
                shapes.push(e.shape.clone());
            }
        }
    }
    for ((name, dtype, bytes), shape) in names.iter().zip(&shapes) {
        list.push((name.as_str(), shape.as_slice(), *dtype, *bytes));
    }
    let record = quant.to_json();
    let mut metadata: Vec<(&str, &str)> = src
        .metadata
        .iter()
        .filter(|(k, _)| k.as_str() != QUANT_KEY)
        .map(|(k, v)| (k.as_str(), v.as_str()))
        .collect();
    metadata.push((QUANT_KEY, record.as_str()));
    encode_header_typed(&metadata, &list)
}

/// The output's tensors: the model's in spec order (the quantizable ones
/// quantized), then the file's others by name, copied.
fn plan(src: &Checkpoint) -> Vec<Out> {
    let mut out = Vec::new();
    for spec in tensor_specs(src.config()) {
        let Ok(stored) = src.stored_name_of(&spec.name) else {
            continue;
        };
        if quantizable(&spec) {
            let (rows, k) = out_in(&spec);
            out.push(Out::Quantized(
                spec.name.clone(),
                stored.to_string(),
                rows,
                k,
            ));
        } else {
            out.push(Out::Copied(stored.to_string()));
        }
    }
    out.extend(src.unused_tensors().iter().cloned().map(Out::Copied));
    out
}
