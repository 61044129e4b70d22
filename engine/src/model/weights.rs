//! The model's weights on the GPU, uploaded by checkpoint name (SPEC §1).
//!
//! Matmul weights (and the token table, which is as large) are kept as packed
//! bf16 by default, f32 as an option; every other tensor (biases, norms,
//! embeddings, gates, queries) stays f32. Gemma's `gate_proj` and `up_proj`
//! are joined into one interleaved weight (`…mlp.gate_up`) so one GEMM with
//! the GeGLU epilogue computes `gelu(x·Wgᵀ)·(x·Wuᵀ)`.
//!
//! Attention projections that read the same input are joined along the
//! output dim, so one GEMM computes them ([`joined_name`]): `q | k | v`
//! (weights, and biases where there are) as `…attn.qkv` in the VLM, the
//! expert, SigLIP and the adapter's context layers; `k | v` as `…attn.kv`
//! where Q is computed apart — the adapter's pooler (its queries are
//! fixed) and the VLM's last layer (its Q only feeds the statistics).

use std::collections::HashMap;

use d2vla_kernels::gemm::geglu_interleave;
use d2vla_kernels::{DType, Gpu, RowPadding, Tensor};

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::layout::{self, tensor_specs, HostWeights, Role};

/// Where weights come from: a checkpoint on disk, or weights on the host.
pub trait WeightSource {
    fn config(&self) -> &ModelConfig;
    /// The tensor's values as f32 (converted from its stored dtype).
    fn read_f32(&self, name: &str) -> Result<Vec<f32>>;
    /// Whether the source holds the tensor.
    fn contains(&self, name: &str) -> bool;
    /// Shown in errors.
    fn describe(&self) -> String;
}

impl WeightSource for HostWeights {
    fn config(&self) -> &ModelConfig {
        &self.config
    }
    fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self.get(name)?.data.clone())
    }
    fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
    fn describe(&self) -> String {
        "<host weights>".into()
    }
}

/// The token table's name in [`GpuWeights`], whichever name the source used.
pub const TOKEN_TABLE: &str = "token_table";

/// Every weight the model reads, on the device, by checkpoint name.
pub struct GpuWeights {
    tensors: HashMap<String, Tensor>,
    /// Scalar weights the kernels take as uniforms (the adapter's raw gates).
    scalars: HashMap<String, f32>,
    pub matmul_dtype: DType,
}

impl GpuWeights {
    /// Uploads every tensor of the source's config. `progress` is told the
    /// bytes read after each tensor.
    pub fn upload(
        gpu: &Gpu,
        src: &dyn WeightSource,
        matmul_dtype: DType,
        mut progress: impl FnMut(u64),
    ) -> Result<Self> {
        let cfg = src.config();
        let mut tensors = HashMap::new();
        let mut scalars = HashMap::new();
        let specs = tensor_specs(cfg);
        let [table_a, table_b] = layout::token_table_names();
        // GeGLU pairs: gate_proj is held until its up_proj arrives.
        let mut pending_gate: HashMap<String, Vec<f32>> = HashMap::new();
        // Joined projections: each member is held until all have arrived.
        let mut pending_join: HashMap<String, Vec<Option<Vec<f32>>>> = HashMap::new();
        for spec in &specs {
            let name = spec.name.as_str();
            let read_name = if name == table_a && !src.contains(&table_a) {
                table_b.as_str()
            } else {
                name
            };
            let data = src.read_f32(read_name)?;
            if data.len() != spec.numel() {
                return Err(EngineError::Tensor {
                    path: src.describe(),
                    tensor: read_name.into(),
                    detail: format!("holds {} values, expected {:?}", data.len(), spec.shape),
                });
            }
            progress(data.len() as u64 * 4);
            if name == table_a {
                let t = Tensor::upload(gpu, &spec.shape, matmul_dtype, RowPadding::Dense, &data)?;
                tensors.insert(TOKEN_TABLE.to_string(), t);
                continue;
            }
            if name.ends_with(".gate_k") || name.ends_with(".gate_v") {
                scalars.insert(name.to_string(), data[0]);
                continue;
            }
            if let Some((joined, index, members)) = joined_name(cfg, name) {
                let parts = pending_join
                    .entry(joined.clone())
                    .or_insert_with(|| vec![None; members]);
                parts[index] = Some(data);
                if parts.iter().all(Option::is_some) {
                    let parts = pending_join.remove(&joined).expect("just filled");
                    let all: Vec<f32> = parts.into_iter().flatten().flatten().collect();
                    let t = match spec.role {
                        Role::Matmul => {
                            let inp = spec.numel() / spec.shape[0].max(1);
                            Tensor::weight(gpu, [all.len() / inp.max(1), inp], matmul_dtype, &all)?
                        }
                        Role::Vector => Tensor::from_f32(gpu, &[all.len()], &all)?,
                    };
                    tensors.insert(joined, t);
                }
                continue;
            }
            match spec.role {
                Role::Matmul => {
                    let out = spec.shape[0];
                    let inp = spec.numel() / out.max(1);
                    if let Some(prefix) = name.strip_suffix(".mlp.gate_proj.weight") {
                        pending_gate.insert(prefix.to_string(), data);
                        continue;
                    }
                    if let Some(prefix) = name.strip_suffix(".mlp.up_proj.weight") {
                        let gate =
                            pending_gate
                                .remove(prefix)
                                .ok_or_else(|| EngineError::Tensor {
                                    path: src.describe(),
                                    tensor: format!("{prefix}.mlp.gate_proj.weight"),
                                    detail: "must come before its up_proj".into(),
                                })?;
                        let joined = geglu_interleave(&gate, &data, inp);
                        let t = Tensor::weight(gpu, [2 * out, inp], matmul_dtype, &joined)?;
                        tensors.insert(format!("{prefix}.mlp.gate_up"), t);
                        continue;
                    }
                    tensors.insert(
                        name.to_string(),
                        Tensor::weight(gpu, [out, inp], matmul_dtype, &data)?,
                    );
                }
                Role::Vector => {
                    tensors.insert(name.to_string(), Tensor::from_f32(gpu, &spec.shape, &data)?);
                }
            }
        }
        Ok(GpuWeights {
            tensors,
            scalars,
            matmul_dtype,
        })
    }

    /// A weight by checkpoint name (`…mlp.gate_up` for the joined GeGLU
    /// weight, `…attn.qkv` / `…attn.kv` for joined projections
    /// ([`joined_name`]), [`TOKEN_TABLE`] for the token table).
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| EngineError::Tensor {
            path: "<gpu weights>".into(),
            tensor: name.into(),
            detail: "not uploaded".into(),
        })
    }

    pub fn scalar(&self, name: &str) -> Result<f32> {
        self.scalars
            .get(name)
            .copied()
            .ok_or_else(|| EngineError::Tensor {
                path: "<gpu weights>".into(),
                tensor: name.into(),
                detail: "not uploaded".into(),
            })
    }

    /// Bytes the weights take on the device.
    pub fn bytes(&self) -> u64 {
        self.tensors.values().map(|t| t.bytes()).sum()
    }
}

/// The joined tensor a checkpoint tensor goes into, its place among the
/// members and their number: `{pre}attn.{q,k,v}_proj.{weight,bias}` →
/// `{pre}attn.qkv.{…}` (members q, k, v, in that order), or `{pre}attn.kv.{…}`
/// (k, v) for the adapter's pooler and the VLM's last layer, whose
/// `q_proj` stays apart. The adapter's editor projections (different
/// inputs) are not joined.
pub fn joined_name(cfg: &ModelConfig, name: &str) -> Option<(String, usize, usize)> {
    let (rest, kind) = name
        .strip_suffix(".weight")
        .map(|r| (r, "weight"))
        .or_else(|| name.strip_suffix(".bias").map(|r| (r, "bias")))?;
    let (pre, proj) = rest.rsplit_once('.')?;
    if !pre.ends_with("attn") {
        return None;
    }
    let which = ["q_proj", "k_proj", "v_proj"]
        .iter()
        .position(|&p| p == proj)?;
    let last_vlm = format!("{}.layers.{}.self_attn", layout::VLM, cfg.vlm.depth - 1);
    if pre == "adapter.pool.attn" || pre == last_vlm {
        return (which > 0).then(|| (format!("{pre}.kv.{kind}"), which - 1, 2));
    }
    Some((format!("{pre}.qkv.{kind}"), which, 3))
}

/// Bytes [`GpuWeights::upload`] will allocate for `cfg`, without a device:
/// for planning `pi05` (rows padded as [`Tensor::weight`] pads them).
pub fn planned_bytes(cfg: &ModelConfig, matmul_dtype: DType) -> u64 {
    let [table, _] = layout::token_table_names();
    tensor_specs(cfg)
        .iter()
        .map(|s| {
            let rows = s.shape.first().copied().unwrap_or(1);
            let row_len = s.numel() / rows.max(1);
            let words = match (s.role, s.name == table) {
                (Role::Matmul, _) => matmul_dtype.words(row_len).next_multiple_of(4),
                (_, true) => matmul_dtype.words(row_len),
                _ => row_len,
            };
            (rows * words * 4) as u64
        })
        .sum()
}

impl WeightSource for crate::checkpoint::Checkpoint {
    fn config(&self) -> &ModelConfig {
        crate::checkpoint::Checkpoint::config(self)
    }
    fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        crate::checkpoint::Checkpoint::read_f32(self, name)
    }
    fn contains(&self, name: &str) -> bool {
        self.shape_of(name).is_ok()
    }
    fn describe(&self) -> String {
        self.path().display().to_string()
    }
}
