//! Quantized checkpoints (SPEC §11): the `d2vla.quant` record, which
//! tensors are quantized, and each quantized weight checked against its
//! spec — I8 `[out, in]` (int8) or U8 `[out, ⌈in/2⌉]` (int4), beside it
//! `<name>.scale` f32 `[out, ⌈in/G⌉]` — every error naming the tensor,
//! what was expected and what was found.

use std::collections::BTreeMap;
use std::ops::Range;

use d2vla_kernels::gemm::quant::{QuantRows, Scheme};

use super::header::{shape_str, Entry};
use crate::error::{EngineError, Result};
use crate::layout::{Role, TensorSpec};

/// The header metadata key of the quantization record,
/// `{"scheme": "int8" | "int4", "group": G}`.
pub const QUANT_KEY: &str = "d2vla.quant";

/// A file's quantization: the scheme and the group.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Quant {
    pub scheme: Scheme,
    pub group: u32,
}

impl Quant {
    /// The record as the header holds it.
    pub fn to_json(self) -> String {
        serde_json::json!({"scheme": self.scheme.name(), "group": self.group}).to_string()
    }

    /// `int8 (group 128)`, for messages.
    pub fn describe(self) -> String {
        format!("{} (group {})", self.scheme.name(), self.group)
    }
}

/// Whether a spec tensor is quantized in a quantized file (and at load):
/// the matmul weights, except one of a single input column (the adapter's
/// `delta_mlp.fc1`, a vector the adapter folds on the host). Embeddings,
/// norms, biases, position and time tables are not.
pub fn quantizable(spec: &TensorSpec) -> bool {
    spec.role == Role::Matmul && in_dim(spec) > 1
}

/// `(out, in)` of a matmul spec (a conv kernel's `in` is `in·p·p`).
pub fn out_in(spec: &TensorSpec) -> (usize, usize) {
    let out = spec.shape.first().copied().unwrap_or(1);
    (out, spec.numel() / out.max(1))
}

fn in_dim(spec: &TensorSpec) -> usize {
    out_in(spec).1
}

/// The `d2vla.quant` record, if the file has one: a known scheme and a group
/// the GEMM can load.
pub(super) fn record(shown: &str, metadata: &BTreeMap<String, String>) -> Result<Option<Quant>> {
    let Some(json) = metadata.get(QUANT_KEY) else {
        return Ok(None);
    };
    let bad = |detail: String| EngineError::Checkpoint {
        path: shown.to_string(),
        detail: format!("{QUANT_KEY} record {json}: {detail}"),
    };
    let v: serde_json::Value =
        serde_json::from_str(json).map_err(|e| bad(format!("not JSON ({e})")))?;
    let scheme_name = v
        .get("scheme")
        .and_then(|s| s.as_str())
        .ok_or_else(|| bad("expected a \"scheme\" of \"int8\" or \"int4\", found none".into()))?;
    let scheme = Scheme::from_name(scheme_name).ok_or_else(|| {
        bad(format!(
            "expected a scheme of \"int8\" or \"int4\", found \"{scheme_name}\""
        ))
    })?;
    let group = v
        .get("group")
        .and_then(|g| g.as_u64())
        .and_then(|g| u32::try_from(g).ok())
        .ok_or_else(|| bad("expected a positive integer \"group\", found none".into()))?;
    scheme.check_group(group).map_err(|e| {
        bad(format!(
            "expected a group the GEMM loads, found {group}: {e}"
        ))
    })?;
    Ok(Some(Quant { scheme, group }))
}

/// Where a quantized tensor's scales are.
#[derive(Clone, Debug)]
pub(super) struct QuantFound {
    pub quant: Quant,
    pub scale_name: String,
    pub scale: Range<usize>,
}

/// A spec tensor stored as I8 or U8: checked against the record and the
/// spec, its scale tensor found and checked.
pub(super) fn check(
    shown: &str,
    spec: &TensorSpec,
    stored_as: &str,
    entries: &BTreeMap<String, Entry>,
    quant: Option<Quant>,
) -> Result<QuantFound> {
    let entry = &entries[stored_as];
    let err = |tensor: &str, detail: String| EngineError::Tensor {
        path: shown.to_string(),
        tensor: tensor.to_string(),
        detail,
    };
    let Some(quant) = quant else {
        return Err(err(
            stored_as,
            format!(
                "stored as {} (quantized), but the file has no {QUANT_KEY} record: expected F32, BF16 or F16",
                entry.dtype
            ),
        ));
    };
    if !quantizable(spec) {
        return Err(err(
            stored_as,
            format!(
                "expected F32, BF16 or F16 (not a quantized weight), found {}",
                entry.dtype
            ),
        ));
    }
    let (out, inp) = out_in(spec);
    let (dtype, shape) = match quant.scheme {
        Scheme::Int8 => ("I8", spec.shape.clone()),
        Scheme::Int4 => ("U8", vec![out, inp.div_ceil(2)]),
    };
    if entry.dtype != dtype || entry.shape != shape {
        return Err(err(
            stored_as,
            format!(
                "expected {dtype} {} ({}), found {} {}",
                shape_str(&shape),
                quant.describe(),
                entry.dtype,
                shape_str(&entry.shape)
            ),
        ));
    }
    let scale_name = format!("{stored_as}.scale");
    let want = [out, inp.div_ceil(quant.group as usize)];
    match entries.get(&scale_name) {
        None => Err(err(
            &scale_name,
            format!("missing (expected F32 {})", shape_str(&want)),
        )),
        Some(s) if s.dtype != "F32" || s.shape != want => Err(err(
            &scale_name,
            format!(
                "expected F32 {}, found {} {}",
                shape_str(&want),
                s.dtype,
                shape_str(&s.shape)
            ),
        )),
        Some(s) => Ok(QuantFound {
            quant,
            scale_name,
            scale: s.range.clone(),
        }),
    }
}

/// A checked quantized tensor's values and scales from the mapped file.
pub(super) fn read(
    shown: &str,
    spec_shape: &[usize],
    stored_as: &str,
    bytes: &[u8],
    scale_bytes: &[u8],
    q: &QuantFound,
) -> Result<QuantRows> {
    let out = spec_shape.first().copied().unwrap_or(1);
    let inp = spec_shape.iter().product::<usize>() / out.max(1);
    let scales = scale_bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    QuantRows::from_file(bytes, scales, (out, inp), q.quant.scheme, q.quant.group).map_err(
        |detail| {
            let tensor = if detail.starts_with("scale") {
                &q.scale_name
            } else {
                stored_as
            };
            EngineError::Tensor {
                path: shown.to_string(),
                tensor: tensor.to_string(),
                detail,
            }
        },
    )
}
