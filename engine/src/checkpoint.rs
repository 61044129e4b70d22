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

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::Deserialize;

use crate::config::{ModelConfig, CONFIG_KEY};
use crate::error::{EngineError, Result};
use crate::layout::{
    self, group_of, tensor_specs, Group, HostTensor, HostWeights, SplitMix64, TensorSpec,
};
use crate::progress::Progress;

/// The element types a checkpoint tensor may be stored in (and that
/// `d2vla init` writes). Everything is converted to f32 or bf16 on reading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum StoreDType {
    F32,
    BF16,
    F16,
}

impl StoreDType {
    /// The safetensors spelling: `F32`, `BF16`, `F16`.
    pub fn as_str(self) -> &'static str {
        match self {
            StoreDType::F32 => "F32",
            StoreDType::BF16 => "BF16",
            StoreDType::F16 => "F16",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            StoreDType::F32 => 4,
            StoreDType::BF16 | StoreDType::F16 => 2,
        }
    }

    /// From the safetensors spelling; `None` for dtypes the engine does not read.
    pub fn from_safetensors(s: &str) -> Option<Self> {
        match s {
            "F32" => Some(StoreDType::F32),
            "BF16" => Some(StoreDType::BF16),
            "F16" => Some(StoreDType::F16),
            _ => None,
        }
    }
}

impl fmt::Display for StoreDType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Element size of every dtype the safetensors format defines, so that the
/// sizes of tensors the model does not read are checked too (a size that
/// disagrees with its shape is a corrupt header whoever reads it).
fn safetensors_dtype_size(s: &str) -> Option<usize> {
    Some(match s {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// The safetensors library's own bound on the header; anything larger is
/// not a checkpoint, and refusing it keeps parsing cost bounded.
const MAX_HEADER_BYTES: u64 = 100 << 20;

// ---------------------------------------------------------------------------
// Header parsing
// ---------------------------------------------------------------------------

/// One header entry as the file states it; checked before use.
#[derive(Deserialize)]
struct RawInfo {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

struct RawEntry {
    name: String,
    info: RawInfo,
}

/// The header JSON, in file order. Parsed with our own visitor rather than
/// into a map, because a map would silently keep the last of two entries
/// with one name; a repeated name is a corrupt file and says so.
struct RawHeader {
    metadata: Option<BTreeMap<String, String>>,
    entries: Vec<RawEntry>,
}

impl<'de> Deserialize<'de> for RawHeader {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct HeaderVisitor;
        impl<'de> Visitor<'de> for HeaderVisitor {
            type Value = RawHeader;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a safetensors header (a JSON object of tensor entries)")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<RawHeader, A::Error> {
                let mut metadata = None;
                let mut seen_metadata = false;
                let mut entries = Vec::new();
                let mut names = HashSet::new();
                while let Some(key) = map.next_key::<String>()? {
                    if key == "__metadata__" {
                        if seen_metadata {
                            return Err(de::Error::custom("__metadata__ appears twice"));
                        }
                        seen_metadata = true;
                        let value: serde_json::Value = map.next_value()?;
                        metadata = Option::<BTreeMap<String, String>>::deserialize(value).map_err(
                            |e| {
                                de::Error::custom(format!(
                                    "__metadata__ must map names to strings: {e}"
                                ))
                            },
                        )?;
                    } else {
                        if !names.insert(key.clone()) {
                            return Err(de::Error::custom(format!("tensor {key} appears twice")));
                        }
                        let value: serde_json::Value = map.next_value()?;
                        let info = RawInfo::deserialize(value)
                            .map_err(|e| de::Error::custom(format!("tensor {key}: {e}")))?;
                        entries.push(RawEntry { name: key, info });
                    }
                }
                Ok(RawHeader { metadata, entries })
            }
        }
        d.deserialize_map(HeaderVisitor)
    }
}

/// A checked header entry: supported or not, its bytes lie inside the data
/// and overlap no other entry's.
struct Entry {
    dtype: String,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    range: Range<usize>,
}

/// `[a, b, c]` for shapes in messages (checkpoints and episode files).
pub(crate) fn shape_str(shape: &[usize]) -> String {
    format!("{shape:?}")
}

/// Checks every header entry's offsets against the data section (`data_start..file_len`)
/// and against each other, and its size against shape × dtype.
fn check_entries(
    path: &str,
    raw: Vec<RawEntry>,
    data_start: usize,
    file_len: usize,
) -> Result<BTreeMap<String, Entry>> {
    let data_len = file_len - data_start;
    let tensor_err = |name: &str, detail: String| EngineError::Tensor {
        path: path.to_string(),
        tensor: name.to_string(),
        detail,
    };
    let mut out = BTreeMap::new();
    for RawEntry { name, info } in raw {
        let (begin, end) = info.data_offsets;
        if begin > end {
            return Err(tensor_err(
                &name,
                format!("data offsets [{begin}, {end}) run backwards"),
            ));
        }
        if end > data_len {
            return Err(tensor_err(
                &name,
                format!(
                    "data offsets [{begin}, {end}) lie outside the file's {data_len} bytes of tensor data \
                     (truncated file?)"
                ),
            ));
        }
        if let Some(size) = safetensors_dtype_size(&info.dtype) {
            let needed = info
                .shape
                .iter()
                .try_fold(size, |acc, &d| acc.checked_mul(d));
            match needed {
                Some(n) if n == end - begin => {}
                Some(n) => {
                    return Err(tensor_err(
                        &name,
                        format!(
                        "data offsets [{begin}, {end}) hold {} bytes, but shape {} of {} needs {n}",
                        end - begin,
                        shape_str(&info.shape),
                        info.dtype
                    ),
                    ))
                }
                None => {
                    return Err(tensor_err(
                        &name,
                        format!("shape {} is too large", shape_str(&info.shape)),
                    ));
                }
            }
        }
        let range = data_start + begin..data_start + end;
        out.insert(
            name,
            Entry {
                dtype: info.dtype,
                shape: info.shape,
                range,
            },
        );
    }
    // The format asks the tensors to cover the data exactly: no byte shared
    // (an aliasing writer is a bug we want to hear about), no byte unowned
    // (no polyglot files). Checking it also catches a header length that is
    // off by a few bytes of padding, which would otherwise shift every
    // tensor's data silently.
    let mut by_start: Vec<(&String, &Range<usize>)> = out
        .iter()
        .filter(|(_, e)| !e.range.is_empty())
        .map(|(n, e)| (n, &e.range))
        .collect();
    by_start.sort_by_key(|(n, r)| (r.start, r.end, *n));
    let corrupt = |detail: String| EngineError::Checkpoint {
        path: path.to_string(),
        detail: format!("corrupt header: {detail}"),
    };
    let rel = |r: &Range<usize>| format!("[{}, {})", r.start - data_start, r.end - data_start);
    let mut covered = data_start;
    let mut previous: Option<(&String, &Range<usize>)> = None;
    for &(name, range) in &by_start {
        // `covered` passes data_start only after a tensor, so `previous` is set then.
        if let Some((p, pr)) = previous.filter(|_| range.start < covered) {
            return Err(corrupt(format!(
                "tensors {p} (data offsets {}) and {name} ({}) overlap",
                rel(pr),
                rel(range)
            )));
        }
        if range.start > covered {
            return Err(corrupt(format!(
                "data bytes {} belong to no tensor (the next is {name})",
                rel(&(covered..range.start))
            )));
        }
        covered = range.end;
        previous = Some((name, range));
    }
    if covered != file_len {
        return Err(corrupt(format!(
            "the tensors end at data offset {}, but the file has {data_len} bytes of data after the header",
            covered - data_start
        )));
    }
    Ok(out)
}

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
    shape: Vec<usize>,
    range: Range<usize>,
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
        let io = |source| EngineError::Io {
            path: shown.clone(),
            source,
        };
        let bad = |detail: String| EngineError::Checkpoint {
            path: shown.clone(),
            detail,
        };

        let file = File::open(&path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        if file_len < 8 {
            return Err(bad(format!(
                "truncated: {file_len} bytes, but a safetensors file starts with an 8-byte header length"
            )));
        }
        let file_len = usize::try_from(file_len)
            .map_err(|_| bad(format!("{file_len} bytes is too large to map")))?;
        // SAFETY: the map is only read through slices. Another process
        // truncating or rewriting the file while it is open would be
        // undefined behaviour — the accepted cost of every memory-mapped
        // weight loader; `write_checkpoint` itself never rewrites in place.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        if map.len() != file_len {
            return Err(bad(format!(
                "changed size while opening ({file_len} → {} bytes)",
                map.len()
            )));
        }

        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&map[..8]);
        let header_len = u64::from_le_bytes(len_bytes);
        // Checked against the file before anything is read or allocated.
        if header_len > (file_len - 8) as u64 {
            return Err(bad(format!(
                "header length {header_len} is larger than the file ({file_len} bytes): truncated or not a safetensors file"
            )));
        }
        if header_len > MAX_HEADER_BYTES {
            return Err(bad(format!(
                "header length {header_len} exceeds the safetensors limit of {MAX_HEADER_BYTES} bytes"
            )));
        }
        let data_start = 8 + header_len as usize;
        let header = std::str::from_utf8(&map[8..data_start])
            .map_err(|e| bad(format!("corrupt header: not UTF-8 ({e})")))?;
        let raw: RawHeader =
            serde_json::from_str(header).map_err(|e| bad(format!("corrupt header: {e}")))?;
        let metadata = raw.metadata.unwrap_or_default();
        let entries = check_entries(&shown, raw.entries, data_start, file_len)?;

        // The config: metadata, preset, or both in agreement.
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
        let config = match (from_meta, from_preset) {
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
        };

        // Every tensor the config needs, with its shape and a readable dtype.
        let mut tensors = BTreeMap::new();
        let mut order = Vec::new();
        let mut used = HashSet::new();
        for spec in tensor_specs(&config) {
            let tensor_err = |detail: String| EngineError::Tensor {
                path: shown.clone(),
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
                    Group::StateProj => {
                        " (the checkpoint has other state_proj.* tensors: incomplete)"
                    }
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
                    "unsupported dtype {} (the engine reads F32, BF16 and F16)",
                    entry.dtype
                )));
            };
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
                },
            );
        }
        let unused = entries
            .keys()
            .filter(|n| !used.contains(*n))
            .cloned()
            .collect();
        Ok(Checkpoint {
            path,
            map,
            config,
            tensors,
            order,
            unused,
        })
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
        self.tensors.values().map(|t| t.range.len() as u64).sum()
    }

    /// The tensor in f32 (bf16 and f16 widen exactly).
    pub fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        let t = self.found(name)?;
        let bytes = &self.map[t.range.clone()];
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
        })
    }

    /// The tensor as bf16 bit patterns: stored bf16 as is, f32 and f16
    /// rounded to nearest even (what the GPU's packed matmul weights hold).
    pub fn read_bf16(&self, name: &str) -> Result<Vec<u16>> {
        let t = self.found(name)?;
        let bytes = &self.map[t.range.clone()];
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

// ---------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------

/// The header of a file holding `tensors` (name, shape) contiguously in that
/// order in `dtype`, with `metadata`: the 8-byte length, then the JSON padded
/// with spaces so the data starts 8-byte aligned (as the safetensors library
/// writes it). Returns the header bytes and the data length.
fn encode_header(
    metadata: &[(&str, &str)],
    tensors: &[(&str, &[usize])],
    dtype: StoreDType,
) -> (Vec<u8>, u64) {
    // Written by hand to keep the spec order (serde_json's map would sort).
    let quote = |s: &str| serde_json::Value::from(s).to_string();
    let mut json = String::from("{");
    if !metadata.is_empty() {
        json.push_str("\"__metadata__\":{");
        for (i, (k, v)) in metadata.iter().enumerate() {
            if i > 0 {
                json.push(',');
            }
            json.push_str(&format!("{}:{}", quote(k), quote(v)));
        }
        json.push('}');
    }
    let mut offset = 0u64;
    for (i, (name, shape)) in tensors.iter().enumerate() {
        if i > 0 || !metadata.is_empty() {
            json.push(',');
        }
        let bytes = shape.iter().map(|&d| d as u64).product::<u64>() * dtype.size() as u64;
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        json.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{}]}}",
            quote(name),
            dtype.as_str(),
            dims.join(","),
            offset + bytes
        ));
        offset += bytes;
    }
    json.push('}');
    while (8 + json.len()) % 8 != 0 {
        json.push(' ');
    }
    let mut out = Vec::with_capacity(8 + json.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(json.as_bytes());
    (out, offset)
}

/// The bytes before the tensor data of the file [`init_checkpoint`] (or
/// [`write_checkpoint`] on weights holding exactly the spec tensors) writes
/// for `cfg` in `dtype`, and the length of the data after them. Lets a test
/// check the `pi05` layout without writing 6.6 GB.
pub fn checkpoint_header(cfg: &ModelConfig, dtype: StoreDType) -> (Vec<u8>, u64) {
    let specs = tensor_specs(cfg);
    let list: Vec<(&str, &[usize])> = specs
        .iter()
        .map(|s| (s.name.as_str(), s.shape.as_slice()))
        .collect();
    let json = cfg.to_json();
    encode_header(&[(CONFIG_KEY, json.as_str())], &list, dtype)
}

/// Appends `values` in `dtype` to `buf` (cleared first): f32 as is, bf16
/// and f16 rounded to nearest even.
fn encode_values(values: &[f32], dtype: StoreDType, buf: &mut Vec<u8>) {
    buf.clear();
    match dtype {
        StoreDType::F32 => values
            .iter()
            .for_each(|x| buf.extend_from_slice(&x.to_le_bytes())),
        StoreDType::BF16 => values
            .iter()
            .for_each(|&x| buf.extend_from_slice(&half::bf16::from_f32(x).to_bits().to_le_bytes())),
        StoreDType::F16 => values
            .iter()
            .for_each(|&x| buf.extend_from_slice(&half::f16::from_f32(x).to_bits().to_le_bytes())),
    }
}

/// Runs `write` on a temporary file beside `path`, syncs it, then renames it
/// to `path`; on any failure the temporary file is removed and `path` is
/// left as it was. Every file d2vla writes (checkpoints, episode and replay
/// files) goes through here, so none is ever left half written.
pub(crate) fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<()> {
    let shown = path.display().to_string();
    let io = |source| EngineError::Io {
        path: shown.clone(),
        source,
    };
    let file_name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut w = BufWriter::with_capacity(1 << 20, File::create(&tmp).map_err(io)?);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `weights` as a safetensors checkpoint in `dtype`, with the config
/// in the metadata: first the spec tensors in [`layout::tensor_specs`]
/// order (the token table under whichever of its names the weights hold),
/// then any other tensors the weights hold, by name. Every spec tensor must
/// be present with its spec shape.
pub fn write_checkpoint(
    path: impl AsRef<Path>,
    weights: &HostWeights,
    dtype: StoreDType,
) -> Result<()> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    weights.config.validate()?;
    let [table, alias] = layout::token_table_names();
    let tensor_err = |name: &str, detail: String| EngineError::Tensor {
        path: shown.clone(),
        tensor: name.to_string(),
        detail,
    };
    let mut list: Vec<(&str, &HostTensor)> = Vec::new();
    for spec in tensor_specs(&weights.config) {
        let found = weights.tensors.get_key_value(&spec.name).or_else(|| {
            if spec.name == table {
                weights.tensors.get_key_value(&alias)
            } else {
                None
            }
        });
        let Some((name, t)) = found else {
            let also = if spec.name == table {
                format!(" (nor found as {alias})")
            } else {
                String::new()
            };
            return Err(tensor_err(
                &spec.name,
                format!("missing from the weights{also}"),
            ));
        };
        if t.shape != spec.shape {
            return Err(tensor_err(
                name,
                format!(
                    "expected shape {}, found {}",
                    shape_str(&spec.shape),
                    shape_str(&t.shape)
                ),
            ));
        }
        list.push((name.as_str(), t));
    }
    let listed: HashSet<&str> = list.iter().map(|(n, _)| *n).collect();
    let extra: Vec<(&str, &HostTensor)> = weights
        .tensors
        .iter()
        .filter(|(n, _)| !listed.contains(n.as_str()))
        .map(|(n, t)| (n.as_str(), t))
        .collect();
    list.extend(extra);
    for (name, t) in &list {
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(tensor_err(
                name,
                format!(
                    "shape {} does not hold its {} values",
                    shape_str(&t.shape),
                    t.data.len()
                ),
            ));
        }
    }
    let header_list: Vec<(&str, &[usize])> =
        list.iter().map(|(n, t)| (*n, t.shape.as_slice())).collect();
    let json = weights.config.to_json();
    let (header, data_len) = encode_header(&[(CONFIG_KEY, json.as_str())], &header_list, dtype);
    let io = |source| EngineError::Io {
        path: shown.clone(),
        source,
    };
    let progress = Progress::new(&format!("writing {shown}"), data_len);
    write_atomically(path, |w| {
        w.write_all(&header).map_err(io)?;
        let mut buf = Vec::new();
        for (_, t) in &list {
            for chunk in t.data.chunks(CHUNK) {
                encode_values(chunk, dtype, &mut buf);
                w.write_all(&buf).map_err(io)?;
                progress.advance(buf.len() as u64);
            }
        }
        Ok(())
    })?;
    progress.finish();
    Ok(())
}

/// Elements generated and encoded at a time while streaming (4 MiB of f32).
const CHUNK: usize = 1 << 20;

/// Writes a checkpoint of `HostWeights::random(cfg, seed)` — the same values,
/// bit for bit before the `dtype` rounding — generating one chunk of one
/// tensor at a time, so that `pi05` (3.3 B parameters) is written in a few
/// MiB of memory. Draws a progress bar on a terminal.
pub fn init_checkpoint(
    cfg: &ModelConfig,
    seed: u64,
    path: impl AsRef<Path>,
    dtype: StoreDType,
) -> Result<()> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    cfg.validate()?;
    let specs: Vec<TensorSpec> = tensor_specs(cfg);
    let (header, data_len) = checkpoint_header(cfg, dtype);
    let io = |source| EngineError::Io {
        path: shown.clone(),
        source,
    };
    let progress = Progress::new(&format!("writing {shown}"), data_len);
    write_atomically(path, |w| {
        w.write_all(&header).map_err(io)?;
        // The stream HostWeights::random draws from: one generator, spec order.
        let mut rng = SplitMix64::new(seed);
        let mut values = vec![0.0f32; CHUNK];
        let mut buf = Vec::with_capacity(CHUNK * 4);
        for spec in &specs {
            let mut left = spec.numel();
            while left > 0 {
                let n = left.min(CHUNK);
                spec.fill_init(&mut rng, &mut values[..n]);
                encode_values(&values[..n], dtype, &mut buf);
                w.write_all(&buf).map_err(io)?;
                progress.advance(buf.len() as u64);
                left -= n;
            }
        }
        Ok(())
    })?;
    progress.finish();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_padded_and_offsets_are_contiguous() {
        let (h, data) = encode_header(
            &[("k", "v\"")],
            &[("a", &[2, 3]), ("b", &[0]), ("c", &[1])],
            StoreDType::BF16,
        );
        assert_eq!(h.len() % 8, 0);
        assert_eq!(data, 14);
        let n = u64::from_le_bytes(h[..8].try_into().unwrap()) as usize;
        assert_eq!(n + 8, h.len());
        let v: serde_json::Value = serde_json::from_slice(&h[8..]).unwrap();
        assert_eq!(v["__metadata__"]["k"], "v\"");
        assert_eq!(v["a"]["data_offsets"], serde_json::json!([0, 12]));
        assert_eq!(v["b"]["data_offsets"], serde_json::json!([12, 12]));
        assert_eq!(v["c"]["data_offsets"], serde_json::json!([12, 14]));
    }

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
