//! Checkpoints: safetensors files holding the model's tensors (SPEC §1 names,
//! [`layout::tensor_specs`] shapes) and, when we wrote them, the config as
//! JSON under the header metadata key [`CONFIG_KEY`] (SPEC §1b).
//!
//! Reading ([`Checkpoint::open`]) memory-maps the file and checks the whole
//! header before anything reads tensor data: a truncated or corrupt file, a
//! missing or misshapen tensor, or a dtype the engine cannot convert is an
//! error naming the problem (and the tensor, its expected and found shape),
//! never a panic, and nothing is allocated beyond what the file's own size
//! justifies. Tensor bytes are only touched when a caller reads them, so a
//! 6.6 GB `pi05` file opens at once.
//!
//! Writing ([`write_checkpoint`], [`init_checkpoint`]) produces files the
//! `safetensors` library reads too: header padded with spaces to 8 bytes,
//! tensors contiguous in [`layout::tensor_specs`] order, config in the
//! metadata; always through a temporary file renamed into place, so a failed
//! write never leaves a half file under the requested name.
//!
//! The file format: 8 bytes little-endian header length `n`, `n` bytes of
//! JSON `{"__metadata__": {str: str}, name: {"dtype", "shape", "data_offsets":
//! [begin, end]}, …}` with offsets relative to the data that follows.

mod header;
mod quant;
mod quantize;
mod write;

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};

use d2vla_kernels::gemm::quant::QuantRows;
use memmap2::Mmap;

use crate::config::{ModelConfig, CONFIG_KEY};
use crate::error::{EngineError, Result};
use crate::layout::{self, group_of, tensor_specs, Group, HostTensor, HostWeights};
use header::Entry;

pub(crate) use header::shape_str;
pub use quant::{out_in, quantizable, Quant, QUANT_KEY};
pub use quantize::quantize_checkpoint;
pub(crate) use write::write_atomically;
pub use write::{checkpoint_header, init_checkpoint, write_checkpoint, StoreDType};

/// The first field (in sorted key order, nested as `vlm.depth`) where two
/// configs differ, with both values.
fn config_difference(a: &ModelConfig, b: &ModelConfig) -> Option<(String, String, String)> {
    fn walk(
        a: &serde_json::Value,
        b: &serde_json::Value,
        path: &str,
    ) -> Option<(String, String, String)> {
        use serde_json::Value;
        if let (Value::Object(ma), Value::Object(mb)) = (a, b) {
            let keys: BTreeSet<&String> = ma.keys().chain(mb.keys()).collect();
            for k in keys {
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                let (va, vb) = (
                    ma.get(k).unwrap_or(&Value::Null),
                    mb.get(k).unwrap_or(&Value::Null),
                );
                if let Some(d) = walk(va, vb, &sub) {
                    return Some(d);
                }
            }
            None
        } else if a != b {
            Some((path.to_string(), a.to_string(), b.to_string()))
        } else {
            None
        }
    }
    let (va, vb) = (serde_json::to_value(a).ok()?, serde_json::to_value(b).ok()?);
    walk(&va, &vb, "")
}

// ---------------------------------------------------------------------------
// Checkpoint
// ---------------------------------------------------------------------------

/// One tensor the model reads, as found in the file.
#[derive(Debug)]
struct Found {
    /// The name in the file (the token table may be stored as [`layout::LM_HEAD`]).
    stored_as: String,
    dtype: StoreDType,
    /// The spec's shape (a U8 int4 weight's file shape is `[out, ⌈in/2⌉]`).
    shape: Vec<usize>,
    range: Range<usize>,
    /// A quantized weight's record and scales (SPEC §11).
    quant: Option<quant::QuantFound>,
}

/// An open, checked checkpoint: the config and every tensor the model reads,
/// their bytes memory-mapped. Tensors are named by their
/// [`layout::tensor_specs`] names; the token table answers to either of
/// [`layout::token_table_names`].
pub struct Checkpoint {
    path: PathBuf,
    map: Mmap,
    config: ModelConfig,
    /// By spec name, for every spec of `config`.
    tensors: BTreeMap<String, Found>,
    /// Spec names in spec order.
    order: Vec<String>,
    unused: Vec<String>,
    /// The `d2vla.quant` record (SPEC §11), when the file has one.
    quant: Option<Quant>,
    /// The header's metadata and every entry (for `d2vla quantize`).
    metadata: BTreeMap<String, String>,
    entries: BTreeMap<String, Entry>,
}

impl fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Checkpoint")
            .field("path", &self.path)
            .field("tensors", &self.tensors.len())
            .field("unused", &self.unused.len())
            .field("total_bytes", &self.total_bytes())
            .finish()
    }
}

impl Checkpoint {
    /// Opens and checks a checkpoint.
    ///
    /// The config comes from the header metadata ([`CONFIG_KEY`]) if present,
    /// else from `preset` (an openpi checkpoint has no metadata); with both,
    /// they must agree. Then the optional groups: a file without any
    /// `adapter.*` tensor loads with `adapter: None` (fast path off), one
    /// without any `state_proj.*` tensor with `state_token: false` (π0.5
    /// mode); a group that is present must be complete. Tensors the model
    /// does not read are ignored and listed in [`Checkpoint::unused_tensors`].
    pub fn open(path: impl AsRef<Path>, preset: Option<&str>) -> Result<Checkpoint> {
        let path = path.as_ref().to_path_buf();
        let shown = path.display().to_string();
        let map = header::map_file(&path, &shown)?;
        let (metadata, entries) = header::read_header(&map, &shown)?;
        let config = config_of(&shown, &metadata, preset, &entries)?;
        let quant = quant::record(&shown, &metadata)?;
        let (tensors, order, unused) = find_tensors(&shown, &config, &entries, quant)?;
        Ok(Checkpoint {
            path,
            map,
            config,
            tensors,
            order,
            unused,
            quant,
            metadata,
            entries,
        })
    }

    /// The file's quantization (its `d2vla.quant` record), if any.
    pub fn quant(&self) -> Option<Quant> {
        self.quant
    }

    /// A weight the file holds quantized, its values and scales checked
    /// (the scales finite, the values in range); `None` for a float tensor.
    pub fn read_quant(&self, name: &str) -> Result<Option<QuantRows>> {
        let t = self.found(name)?;
        let Some(q) = &t.quant else {
            return Ok(None);
        };
        quant::read(
            &self.path.display().to_string(),
            &t.shape,
            &t.stored_as,
            &self.map[t.range.clone()],
            &self.map[q.scale.clone()],
            q,
        )
        .map(Some)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The names of the tensors the model reads, in [`layout::tensor_specs`] order.
    pub fn tensor_names(&self) -> impl Iterator<Item = &str> {
        self.order.iter().map(String::as_str)
    }

    /// Tensors in the file that the model does not read (sorted by name).
    pub fn unused_tensors(&self) -> &[String] {
        &self.unused
    }

    fn found(&self, name: &str) -> Result<&Found> {
        let [table, alias] = layout::token_table_names();
        let key = if name == alias { table.as_str() } else { name };
        self.tensors.get(key).ok_or_else(|| EngineError::Tensor {
            path: self.path.display().to_string(),
            tensor: name.to_string(),
            detail: if self.unused.iter().any(|u| u == name) {
                "not read by the model for this config (see unused_tensors)".into()
            } else {
                "not a tensor of this model".into()
            },
        })
    }

    /// The dtype the tensor is stored in.
    pub fn dtype_of(&self, name: &str) -> Result<StoreDType> {
        Ok(self.found(name)?.dtype)
    }

    pub fn shape_of(&self, name: &str) -> Result<&[usize]> {
        Ok(&self.found(name)?.shape)
    }

    /// The name the tensor is stored under in the file (differs from `name`
    /// only for a token table stored as [`layout::LM_HEAD`]).
    pub fn stored_name_of(&self, name: &str) -> Result<&str> {
        Ok(&self.found(name)?.stored_as)
    }

    /// The tensor's stored bytes, little-endian, in [`Checkpoint::dtype_of`].
    pub fn bytes_of(&self, name: &str) -> Result<&[u8]> {
        Ok(&self.map[self.found(name)?.range.clone()])
    }

    /// Bytes of all the tensors the model reads: the total for a progress bar.
    pub fn total_bytes(&self) -> u64 {
        let scales = |t: &Found| t.quant.as_ref().map_or(0, |q| q.scale.len() as u64);
        self.tensors
            .values()
            .map(|t| t.range.len() as u64 + scales(t))
            .sum()
    }

    /// The tensor in f32 (bf16 and f16 widen exactly; a quantized weight
    /// as `q · scale`).
    pub fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        let t = self.found(name)?;
        let bytes = &self.map[t.range.clone()];
        if let Some(q) = self.read_quant(name)? {
            return Ok(q.dequantize());
        }
        Ok(match t.dtype {
            StoreDType::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            StoreDType::BF16 => u16s(bytes)
                .map(|b| half::bf16::from_bits(b).to_f32())
                .collect(),
            StoreDType::F16 => u16s(bytes)
                .map(|b| half::f16::from_bits(b).to_f32())
                .collect(),
            // Quantized tensors were read above.
            StoreDType::I8 | StoreDType::U8 => Vec::new(),
        })
    }

    /// The tensor as bf16 bit patterns: stored bf16 as is, f32 and f16
    /// rounded to nearest even (what the GPU's packed matmul weights hold).
    pub fn read_bf16(&self, name: &str) -> Result<Vec<u16>> {
        let t = self.found(name)?;
        let bytes = &self.map[t.range.clone()];
        if t.quant.is_some() {
            let f = self.read_f32(name)?;
            return Ok(f
                .iter()
                .map(|&v| half::bf16::from_f32(v).to_bits())
                .collect());
        }
        Ok(match t.dtype {
            StoreDType::BF16 => u16s(bytes).collect(),
            StoreDType::F32 => bytes
                .chunks_exact(4)
                .map(|c| {
                    half::bf16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_bits()
                })
                .collect(),
            StoreDType::F16 => u16s(bytes)
                .map(|b| half::bf16::from_f32(half::f16::from_bits(b).to_f32()).to_bits())
                .collect(),
            StoreDType::I8 | StoreDType::U8 => Vec::new(),
        })
    }

    /// The whole model in f32 on the host, under the spec names (meant for
    /// `tiny` and the CPU reference; `pi05` would take 13 GB).
    pub fn to_host(&self) -> Result<HostWeights> {
        let mut tensors = BTreeMap::new();
        for name in &self.order {
            let data = self.read_f32(name)?;
            tensors.insert(
                name.clone(),
                HostTensor {
                    shape: self.tensors[name].shape.clone(),
                    data,
                },
            );
        }
        Ok(HostWeights {
            config: self.config.clone(),
            tensors,
        })
    }
}

fn u16s(bytes: &[u8]) -> impl Iterator<Item = u16> + '_ {
    bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
}

/// The config: from the metadata, the preset, or both in agreement; the
/// optional groups as the file has them.
fn config_of(
    shown: &str,
    metadata: &BTreeMap<String, String>,
    preset: Option<&str>,
    entries: &BTreeMap<String, Entry>,
) -> Result<ModelConfig> {
    let bad = |detail: String| EngineError::Checkpoint {
        path: shown.to_string(),
        detail,
    };
    let has_group = |g: Group| entries.keys().any(|n| group_of(n) == g);
    let (has_adapter, has_state) = (has_group(Group::Adapter), has_group(Group::StateProj));
    let fit_groups = |mut c: ModelConfig| {
        if !has_adapter {
            c.adapter = None;
        }
        if !has_state {
            c.state_token = false;
        }
        c
    };
    let from_meta = match metadata.get(CONFIG_KEY) {
        Some(json) => Some(
            ModelConfig::from_json(json)
                .map_err(|e| bad(format!("invalid {CONFIG_KEY} metadata: {e}")))?,
        ),
        None => None,
    };
    let from_preset = match preset {
        Some(name) => Some((name, ModelConfig::preset(name)?)),
        None => None,
    };
    Ok(match (from_meta, from_preset) {
        (Some(meta), None) => fit_groups(meta),
        (None, Some((_, p))) => fit_groups(p),
        (Some(meta), Some((name, p))) => {
            let (meta, p) = (fit_groups(meta), fit_groups(p));
            if let Some((field, m, q)) = config_difference(&meta, &p) {
                return Err(bad(format!(
                    "the {CONFIG_KEY} metadata disagrees with preset {name} at {field}: metadata {m}, preset {q}"
                )));
            }
            meta
        }
        (None, None) => {
            return Err(bad(format!(
                "no {CONFIG_KEY} metadata (not written by d2vla): name a preset ({})",
                ModelConfig::PRESETS.join(", ")
            )))
        }
    })
}

/// Where each tensor the config needs is stored (its name, dtype, shape and
/// bytes), in spec order; the names of the file's other tensors.
#[allow(clippy::type_complexity)]
fn find_tensors(
    shown: &str,
    config: &ModelConfig,
    entries: &BTreeMap<String, Entry>,
    quant: Option<Quant>,
) -> Result<(BTreeMap<String, Found>, Vec<String>, Vec<String>)> {
    let mut tensors = BTreeMap::new();
    let mut order = Vec::new();
    let mut used = HashSet::new();
    for spec in tensor_specs(config) {
        let tensor_err = |detail: String| EngineError::Tensor {
            path: shown.to_string(),
            tensor: spec.name.clone(),
            detail,
        };
        let names = layout::stored_names(&spec.name);
        let Some(stored_as) = names.iter().find(|n| entries.contains_key(*n)).cloned() else {
            let also = match names.len() {
                1 => String::new(),
                _ => format!(", nor found as {}", names[1..].join(" or ")),
            };
            let why = match group_of(&spec.name) {
                Group::Adapter => {
                    " (the checkpoint has other adapter.* tensors: the adapter is incomplete)"
                }
                Group::StateProj => " (the checkpoint has other state_proj.* tensors: incomplete)",
                Group::Base => "",
            };
            return Err(tensor_err(format!(
                "missing (expected shape {}{also}){why}",
                shape_str(&spec.shape)
            )));
        };
        let entry = &entries[&stored_as];
        let Some(dtype) = StoreDType::from_safetensors(&entry.dtype) else {
            return Err(tensor_err(format!(
                "unsupported dtype {} (the engine reads F32, BF16 and F16, and I8 or U8 quantized weights)",
                entry.dtype
            )));
        };
        if dtype.is_quantized() {
            let q = quant::check(shown, &spec, &stored_as, entries, quant)?;
            used.insert(stored_as.clone());
            used.insert(q.scale_name.clone());
            order.push(spec.name.clone());
            let found = Found {
                stored_as,
                dtype,
                shape: spec.shape.clone(),
                range: entry.range.clone(),
                quant: Some(q),
            };
            tensors.insert(spec.name, found);
            continue;
        }
        if entry.shape != spec.shape {
            return Err(tensor_err(format!(
                "expected shape {}, found {}",
                shape_str(&spec.shape),
                shape_str(&entry.shape)
            )));
        }
        used.insert(stored_as.clone());
        order.push(spec.name.clone());
        tensors.insert(
            spec.name,
            Found {
                stored_as,
                dtype,
                shape: entry.shape.clone(),
                range: entry.range.clone(),
                quant: None,
            },
        );
    }
    let unused = entries
        .keys()
        .filter(|n| !used.contains(*n))
        .cloned()
        .collect();
    Ok((tensors, order, unused))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_difference_names_the_field() {
        let a = ModelConfig::tiny();
        let mut b = a.clone();
        assert_eq!(config_difference(&a, &b), None);
        b.vlm.depth = 3;
        assert_eq!(config_difference(&a, &b).unwrap().0, "vlm.depth");
        b.adapter = None;
        assert_eq!(config_difference(&a, &b).unwrap().0, "adapter");
    }

    #[test]
    fn checkpoint_is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<Checkpoint>();
    }
}
