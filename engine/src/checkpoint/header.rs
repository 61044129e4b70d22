//! The safetensors header of a checkpoint: the file mapped, the header
//! length checked against the file, the JSON parsed in file order, and every
//! entry checked (offsets inside the data, sizes that match shape × dtype,
//! the data covered exactly) before anything reads tensor data.

use std::collections::{BTreeMap, HashSet};
use std::fmt;
use std::fs::File;
use std::ops::Range;
use std::path::Path;

use memmap2::Mmap;
use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::Deserialize;

use crate::error::{EngineError, Result};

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
pub(super) struct Entry {
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Absolute byte range in the file.
    pub range: Range<usize>,
}

/// `[a, b, c]` for shapes in messages (checkpoints and episode files).
pub(crate) fn shape_str(shape: &[usize]) -> String {
    format!("{shape:?}")
}

/// Opens and maps the file, checking it can hold a header length.
pub(super) fn map_file(path: &Path, shown: &str) -> Result<Mmap> {
    let io = |source| EngineError::Io {
        path: shown.to_string(),
        source,
    };
    let bad = |detail: String| EngineError::Checkpoint {
        path: shown.to_string(),
        detail,
    };

    let file = File::open(path).map_err(io)?;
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
    Ok(map)
}

/// The header's metadata and its entries, checked against the file
/// ([`check_entries`]) before anything is read or allocated.
#[allow(clippy::type_complexity)]
pub(super) fn read_header(
    map: &[u8],
    shown: &str,
) -> Result<(BTreeMap<String, String>, BTreeMap<String, Entry>)> {
    let file_len = map.len();
    let bad = |detail: String| EngineError::Checkpoint {
        path: shown.to_string(),
        detail,
    };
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
    let entries = check_entries(shown, raw.entries, data_start, file_len)?;
    Ok((metadata, entries))
}

/// Checks every header entry's offsets against the data section (`data_start..file_len`)
/// and against each other, and its size against shape × dtype.
fn check_entries(
    path: &str,
    raw: Vec<RawEntry>,
    data_start: usize,
    file_len: usize,
) -> Result<BTreeMap<String, Entry>> {
    let mut out = BTreeMap::new();
    for entry in raw {
        let range = check_entry(path, &entry, data_start, file_len)?;
        let RawEntry { name, info } = entry;
        out.insert(
            name,
            Entry {
                dtype: info.dtype,
                shape: info.shape,
                range,
            },
        );
    }
    check_coverage(path, &out, data_start, file_len)?;
    Ok(out)
}

/// One entry's offsets lie in the data section and hold its shape × dtype
/// (where the dtype is one the format defines); its absolute byte range.
fn check_entry(
    path: &str,
    RawEntry { name, info }: &RawEntry,
    data_start: usize,
    file_len: usize,
) -> Result<Range<usize>> {
    let data_len = file_len - data_start;
    let tensor_err = |name: &str, detail: String| EngineError::Tensor {
        path: path.to_string(),
        tensor: name.to_string(),
        detail,
    };
    let (begin, end) = info.data_offsets;
    if begin > end {
        return Err(tensor_err(
            name,
            format!("data offsets [{begin}, {end}) run backwards"),
        ));
    }
    if end > data_len {
        return Err(tensor_err(
            name,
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
                    name,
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
                    name,
                    format!("shape {} is too large", shape_str(&info.shape)),
                ));
            }
        }
    }
    Ok(data_start + begin..data_start + end)
}

/// The tensors cover the data exactly: no byte shared, no byte unowned.
fn check_coverage(
    path: &str,
    out: &BTreeMap<String, Entry>,
    data_start: usize,
    file_len: usize,
) -> Result<()> {
    let data_len = file_len - data_start;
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
    Ok(())
}
