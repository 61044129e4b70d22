//! Writing checkpoints ([`write_checkpoint`], [`init_checkpoint`]): files
//! the `safetensors` library reads too — header padded with spaces to 8
//! bytes, tensors contiguous in [`crate::layout::tensor_specs`] order, the
//! config in the metadata — always through a temporary file renamed into
//! place, so a failed write never leaves a half file under the requested
//! name. And [`StoreDType`], the element types a file may hold.

use std::collections::HashSet;
use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use super::header::shape_str;
use crate::config::{ModelConfig, CONFIG_KEY};
use crate::error::{EngineError, Result};
use crate::layout::{self, tensor_specs, HostTensor, HostWeights, SplitMix64, TensorSpec};
use crate::progress::Progress;

/// The element types a checkpoint tensor may be stored in (and that
/// `d2vla init` writes). Everything is converted to f32 or bf16 on reading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum StoreDType {
    F32,
    BF16,
    F16,
    /// A quantized weight's values (SPEC §11: int8 `[out, in]`, int4 two
    /// a byte `[out, ⌈in/2⌉]`); read through [`super::Checkpoint::read_quant`].
    I8,
    U8,
}

impl StoreDType {
    /// The safetensors spelling: `F32`, `BF16`, `F16`.
    pub fn as_str(self) -> &'static str {
        match self {
            StoreDType::F32 => "F32",
            StoreDType::BF16 => "BF16",
            StoreDType::F16 => "F16",
            StoreDType::I8 => "I8",
            StoreDType::U8 => "U8",
        }
    }

    /// Whether this holds quantized values (I8, U8), not floats.
    pub fn is_quantized(self) -> bool {
        matches!(self, StoreDType::I8 | StoreDType::U8)
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            StoreDType::F32 => 4,
            StoreDType::BF16 | StoreDType::F16 => 2,
            StoreDType::I8 | StoreDType::U8 => 1,
        }
    }

    /// From the safetensors spelling; `None` for dtypes the engine does not read.
    pub fn from_safetensors(s: &str) -> Option<Self> {
        match s {
            "F32" => Some(StoreDType::F32),
            "BF16" => Some(StoreDType::BF16),
            "F16" => Some(StoreDType::F16),
            "I8" => Some(StoreDType::I8),
            "U8" => Some(StoreDType::U8),
            _ => None,
        }
    }
}

impl fmt::Display for StoreDType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The header of a file holding `tensors` (name, shape) contiguously in that
/// order in `dtype`, with `metadata`: the 8-byte length, then the JSON padded
/// with spaces so the data starts 8-byte aligned (as the safetensors library
/// writes it). Returns the header bytes and the data length.
fn encode_header(
    metadata: &[(&str, &str)],
    tensors: &[(&str, &[usize])],
    dtype: StoreDType,
) -> (Vec<u8>, u64) {
    let typed: Vec<(&str, &[usize], &str, u64)> = tensors
        .iter()
        .map(|&(n, s)| {
            let bytes = s.iter().map(|&d| d as u64).product::<u64>() * dtype.size() as u64;
            (n, s, dtype.as_str(), bytes)
        })
        .collect();
    encode_header_typed(metadata, &typed)
}

/// [`encode_header`] with a dtype per tensor (a quantized file's I8 or U8
/// weights beside f32 scales and tensors copied as they were): each
/// `(name, shape, dtype, bytes)`.
pub(crate) fn encode_header_typed(
    metadata: &[(&str, &str)],
    tensors: &[(&str, &[usize], &str, u64)],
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
    for (i, &(name, shape, dtype, bytes)) in tensors.iter().enumerate() {
        if i > 0 || !metadata.is_empty() {
            json.push(',');
        }
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        json.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{}]}}",
            quote(name),
            dtype,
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
        // Refused before anything is written (`check_float`).
        StoreDType::I8 | StoreDType::U8 => {}
    }
}

/// Float checkpoints are written in F32, BF16 or F16; a quantized one by
/// `d2vla quantize`.
fn check_float(shown: &str, dtype: StoreDType) -> Result<()> {
    if dtype.is_quantized() {
        return Err(EngineError::Checkpoint {
            path: shown.to_string(),
            detail: format!(
                "cannot write every tensor as {dtype}: write F32, BF16 or F16, then `d2vla quantize`"
            ),
        });
    }
    Ok(())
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
    check_float(&shown, dtype)?;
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
    check_float(&shown, dtype)?;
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
}
