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
use d2vla_kernels::gemm::quant::{quant_weight, QuantRows, Scheme};
use d2vla_kernels::{DType, Gpu, Tensor};

use crate::checkpoint::{out_in, quantizable, Quant};
use crate::config::ModelConfig;
use crate::error::{EngineError, Result};
use crate::layout::{self, tensor_specs, HostWeights, Role, TensorSpec};

/// Where weights come from: a checkpoint on disk, or weights on the host.
pub trait WeightSource {
    fn config(&self) -> &ModelConfig;
    /// The tensor's values as f32 (converted from its stored dtype; a
    /// quantized weight as `q · scale`).
    fn read_f32(&self, name: &str) -> Result<Vec<f32>>;
    /// Whether the source holds the tensor.
    fn contains(&self, name: &str) -> bool;
    /// Shown in errors.
    fn describe(&self) -> String;
    /// The source's quantization (SPEC §11), when it holds its weights quantized.
    fn quant(&self) -> Option<Quant> {
        None
    }
    /// A weight the source holds quantized, as it holds it; `None` for a float one.
    fn read_quant(&self, _name: &str) -> Result<Option<QuantRows>> {
        Ok(None)
    }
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

/// How the matmul weights go to the device: the requested dtype
/// (`ModelOptions::matmul_dtype`) against the source's own quantization.
///
/// - An unquantized source: f32 or bf16 as asked, or quantized at load to
///   int8 / int4 (a group of 0 takes the scheme's default), exactly as
///   `d2vla quantize` would write it.
/// - A quantized source loads as it is under the default (bf16) or the same
///   scheme (group 0 or its own); f32 or another scheme or group is an error
///   naming both.
///
/// Quantized, the token table is held in bf16 and the few weights left
/// unquantized ([`quantizable`]) and those the blocks derive at load in f32.
pub fn weight_format(src: &dyn WeightSource, asked: DType) -> Result<(DType, Option<Quant>)> {
    let file = src.quant();
    let asked_quant = Scheme::of(asked).map(|(scheme, group)| Quant { scheme, group });
    let quant = match (file, asked_quant) {
        (None, None) => return Ok((asked, None)),
        (None, Some(q)) => {
            let group = if q.group == 0 {
                q.scheme.default_group()
            } else {
                q.group
            };
            q.scheme.check_group(group)?;
            Quant { group, ..q }
        }
        (Some(f), Some(q)) if q.scheme == f.scheme && (q.group == 0 || q.group == f.group) => f,
        (Some(f), None) if asked == DType::BF16 => f,
        (Some(f), _) => {
            let asked = asked_quant.map_or(asked.to_string(), |q| {
                if q.group == 0 {
                    q.scheme.name().to_string()
                } else {
                    q.describe()
                }
            });
            return Err(EngineError::Checkpoint {
                path: src.describe(),
                detail: format!(
                    "asked for {asked} weights, but the file holds {} weights (load it as it is, or quantize the unquantized checkpoint)",
                    f.describe()
                ),
            });
        }
    };
    Ok((quant.scheme.dtype(quant.group), Some(quant)))
}

/// A matmul weight's rows on their way to the device: f32, or quantized.
enum Rows {
    F32(Vec<f32>),
    Quant(QuantRows),
}

impl Rows {
    fn values(&self) -> usize {
        match self {
            Rows::F32(v) => v.len(),
            Rows::Quant(q) => q.q.len(),
        }
    }

    /// Rows of several weights (a joined projection), in order.
    fn concat(parts: Vec<Rows>) -> Result<Rows> {
        if parts.iter().all(|p| matches!(p, Rows::F32(_))) {
            return Ok(Rows::F32(
                parts
                    .into_iter()
                    .flat_map(|p| match p {
                        Rows::F32(v) => v,
                        Rows::Quant(_) => Vec::new(),
                    })
                    .collect(),
            ));
        }
        let q: Vec<QuantRows> = parts
            .into_iter()
            .filter_map(|p| match p {
                Rows::Quant(q) => Some(q),
                Rows::F32(_) => None,
            })
            .collect();
        Ok(Rows::Quant(QuantRows::concat(&q)?))
    }

    fn upload(&self, gpu: &Gpu, shape: [usize; 2], dtype: DType) -> Result<Tensor> {
        Ok(match self {
            Rows::F32(v) => Tensor::weight(gpu, shape, dtype, v)?,
            Rows::Quant(q) => quant_weight(gpu, q)?,
        })
    }
}

/// A matmul weight as the format wants it: quantized (as the source holds
/// it, or quantized now) or f32.
fn read_matmul(
    src: &dyn WeightSource,
    spec: &TensorSpec,
    read_name: &str,
    quant: Option<Quant>,
) -> Result<Rows> {
    let (out, inp) = out_in(spec);
    match quant {
        Some(q) if quantizable(spec) => {
            if let Some(rows) = src.read_quant(read_name)? {
                return Ok(Rows::Quant(rows));
            }
            let data = src.read_f32(read_name)?;
            let rows = QuantRows::quantize(&data, out, inp, q.scheme, q.group).map_err(|e| {
                EngineError::Tensor {
                    path: src.describe(),
                    tensor: read_name.into(),
                    detail: e.to_string(),
                }
            })?;
            Ok(Rows::Quant(rows))
        }
        _ => Ok(Rows::F32(src.read_f32(read_name)?)),
    }
}

/// The token table's name in [`GpuWeights`], whichever name the source used.
pub const TOKEN_TABLE: &str = "token_table";

/// The token table on the host: a slow call reads at most `S` of its rows
/// (257k at `pi05`, 1 GB in bf16), so the prefill gathers those here and
/// uploads them (`S × W` f32, 1.6 MB at `pi05`) instead of holding the
/// table on the device. Rows are held as the device would hold them (bf16
/// packed two a word, or f32), so the gathered values are the same.
pub struct TokenTable {
    vocab: usize,
    width: usize,
    dtype: DType,
    words: Vec<u32>,
}

impl TokenTable {
    fn new(shape: &[usize], dtype: DType, data: &[f32]) -> Self {
        let (vocab, width) = (shape[0], shape.get(1).copied().unwrap_or(1));
        let words = match dtype {
            DType::BF16 => {
                d2vla_kernels::tensor::pack_bf16_rows(data, width, DType::BF16.words(width))
            }
            _ => data.iter().map(|v| v.to_bits()).collect(),
        };
        TokenTable {
            vocab,
            width,
            dtype,
            words,
        }
    }

    /// The rows of `ids` in f32, `[ids.len(), W]`; an id outside the
    /// vocabulary is an error.
    pub fn rows(&self, ids: &[u32]) -> Result<Vec<f32>> {
        d2vla_kernels::embed::check_ids(ids, self.vocab)?;
        let row_words = self.dtype.words(self.width);
        let mut out = Vec::with_capacity(ids.len() * self.width);
        for &id in ids {
            let row = &self.words[id as usize * row_words..(id as usize + 1) * row_words];
            match self.dtype {
                DType::BF16 => out.extend((0..self.width).map(|j| {
                    half::bf16::from_bits((row[j / 2] >> (16 * (j % 2))) as u16).to_f32()
                })),
                _ => out.extend(row.iter().map(|&w| f32::from_bits(w))),
            }
        }
        Ok(out)
    }

    /// Bytes on the host.
    pub fn bytes(&self) -> u64 {
        self.words.len() as u64 * 4
    }
}

/// Every weight the model reads, on the device, by checkpoint name.
pub struct GpuWeights {
    tensors: HashMap<String, Tensor>,
    /// Scalar weights the kernels take as uniforms (the adapter's raw gates).
    scalars: HashMap<String, f32>,
    /// The dtype of matmul weights the blocks build at load (f32 when the
    /// checkpoint's are quantized).
    pub matmul_dtype: DType,
    /// The matmul weights' quantization (SPEC §11), if quantized.
    pub quant: Option<Quant>,
    /// The token table, on the host.
    pub token_table: TokenTable,
}

/// The upload's state: what is on the device, and the members of joined
/// weights waiting for the rest.
struct Upload<'a> {
    gpu: &'a Gpu,
    cfg: &'a ModelConfig,
    src: &'a dyn WeightSource,
    /// Matmul weights left unquantized.
    dtype: DType,
    tensors: HashMap<String, Tensor>,
    scalars: HashMap<String, f32>,
    /// GeGLU pairs: gate_proj is held until its up_proj arrives.
    pending_gate: HashMap<String, Rows>,
    /// Joined projections: each member is held until all have arrived.
    pending_join: HashMap<String, Vec<Option<Rows>>>,
}

impl GpuWeights {
    /// Uploads every tensor of the source's config, matmul weights as
    /// [`weight_format`] says. `progress` is told the bytes read (as f32)
    /// after each tensor.
    pub fn upload(
        gpu: &Gpu,
        src: &dyn WeightSource,
        matmul_dtype: DType,
        mut progress: impl FnMut(u64),
    ) -> Result<Self> {
        let (format, quant) = weight_format(src, matmul_dtype)?;
        let cfg = src.config();
        let mut up = Upload {
            gpu,
            cfg,
            src,
            dtype: if quant.is_some() { DType::F32 } else { format },
            tensors: HashMap::new(),
            scalars: HashMap::new(),
            pending_gate: HashMap::new(),
            pending_join: HashMap::new(),
        };
        let [table_a, table_b] = layout::token_table_names();
        let mut token_table = None;
        for spec in &tensor_specs(cfg) {
            let name = spec.name.as_str();
            let read_name = if name == table_a && !src.contains(&table_a) {
                table_b.as_str()
            } else {
                name
            };
            let rows = match spec.role {
                Role::Matmul => read_matmul(src, spec, read_name, quant)?,
                Role::Vector => Rows::F32(src.read_f32(read_name)?),
            };
            if rows.values() != spec.numel() {
                return Err(EngineError::Tensor {
                    path: src.describe(),
                    tensor: read_name.into(),
                    detail: format!("holds {} values, expected {:?}", rows.values(), spec.shape),
                });
            }
            progress(rows.values() as u64 * 4);
            if name == table_a {
                // Quantized or not, the token table is an embedding: bf16 beside
                // quantized weights, else the matmul dtype.
                let dtype = if quant.is_some() { DType::BF16 } else { format };
                if let Rows::F32(data) = rows {
                    token_table = Some(TokenTable::new(&spec.shape, dtype, &data));
                }
                continue;
            }
            up.add(spec, rows)?;
        }
        let token_table = token_table.ok_or_else(|| EngineError::Tensor {
            path: src.describe(),
            tensor: table_a.clone(),
            detail: "missing".into(),
        })?;
        Ok(GpuWeights {
            tensors: up.tensors,
            scalars: up.scalars,
            matmul_dtype: up.dtype,
            quant,
            token_table,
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

impl Upload<'_> {
    /// One spec tensor (other than the token table) to the device: a
    /// scalar, a member of a joined weight, half of a GeGLU pair, or a
    /// tensor of its own.
    fn add(&mut self, spec: &TensorSpec, rows: Rows) -> Result<()> {
        let name = spec.name.as_str();
        let (out, inp) = out_in(spec);
        if name.ends_with(".gate_k") || name.ends_with(".gate_v") {
            if let Rows::F32(v) = &rows {
                self.scalars.insert(name.to_string(), v[0]);
            }
            return Ok(());
        }
        if let Some((joined, index, members)) = joined_name(self.cfg, name) {
            let parts = self
                .pending_join
                .entry(joined.clone())
                .or_insert_with(|| (0..members).map(|_| None).collect());
            parts[index] = Some(rows);
            if parts.iter().all(Option::is_some) {
                let parts = self.pending_join.remove(&joined).expect("just filled");
                let all = Rows::concat(parts.into_iter().flatten().collect())?;
                let t = match (spec.role, all) {
                    (Role::Matmul, all) => {
                        all.upload(self.gpu, [all.values() / inp.max(1), inp], self.dtype)?
                    }
                    (Role::Vector, Rows::F32(v)) => Tensor::from_f32(self.gpu, &[v.len()], &v)?,
                    (Role::Vector, Rows::Quant(_)) => return Ok(()),
                };
                self.tensors.insert(joined, t);
            }
            return Ok(());
        }
        let data = match (spec.role, rows) {
            (Role::Vector, Rows::F32(v)) => {
                let t = Tensor::from_f32(self.gpu, &spec.shape, &v)?;
                self.tensors.insert(name.to_string(), t);
                return Ok(());
            }
            (_, rows) => rows,
        };
        if let Some(prefix) = name.strip_suffix(".mlp.gate_proj.weight") {
            self.pending_gate.insert(prefix.to_string(), data);
            return Ok(());
        }
        if let Some(prefix) = name.strip_suffix(".mlp.up_proj.weight") {
            let gate = self
                .pending_gate
                .remove(prefix)
                .ok_or_else(|| EngineError::Tensor {
                    path: self.src.describe(),
                    tensor: format!("{prefix}.mlp.gate_proj.weight"),
                    detail: "must come before its up_proj".into(),
                })?;
            let joined = match (gate, data) {
                (Rows::F32(g), Rows::F32(u)) => Rows::F32(geglu_interleave(&g, &u, inp)),
                (Rows::Quant(g), Rows::Quant(u)) => Rows::Quant(QuantRows::interleave(&g, &u)?),
                _ => {
                    return Err(EngineError::Tensor {
                        path: self.src.describe(),
                        tensor: name.into(),
                        detail: "quantized, but its gate_proj is not (or the other way)".into(),
                    })
                }
            };
            let t = joined.upload(self.gpu, [2 * out, inp], self.dtype)?;
            self.tensors.insert(format!("{prefix}.mlp.gate_up"), t);
            return Ok(());
        }
        let t = data.upload(self.gpu, [out, inp], self.dtype)?;
        self.tensors.insert(name.to_string(), t);
        Ok(())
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
/// for planning `pi05` (rows padded as [`Tensor::weight`] pads them; a
/// quantized `matmul_dtype` as [`weight_format`] holds the rest).
pub fn planned_bytes(cfg: &ModelConfig, matmul_dtype: DType) -> u64 {
    planned_bytes_by_block(cfg, matmul_dtype)
        .iter()
        .map(|b| b.1)
        .sum()
}

/// [`planned_bytes`] by block, in this order: `siglip` (with the
/// projector), `vlm`, `expert` (with the action, time and state
/// projections), `adapter`. The token table is on the host
/// ([`planned_token_table_bytes`]).
pub fn planned_bytes_by_block(cfg: &ModelConfig, matmul_dtype: DType) -> Vec<(&'static str, u64)> {
    let [table, _] = layout::token_table_names();
    let quantized = matmul_dtype.is_quantized();
    let mut out: Vec<(&'static str, u64)> = ["siglip", "vlm", "expert", "adapter"]
        .into_iter()
        .map(|b| (b, 0))
        .collect();
    for s in tensor_specs(cfg) {
        let rows = s.shape.first().copied().unwrap_or(1);
        let row_len = s.numel() / rows.max(1);
        if s.name == table {
            continue;
        }
        let words = match s.role {
            Role::Matmul if quantized && !quantizable(&s) => {
                DType::F32.words(row_len).next_multiple_of(4)
            }
            Role::Matmul => matmul_dtype.words(row_len).next_multiple_of(4),
            Role::Vector => row_len,
        };
        let block = if s.name.starts_with(layout::VISION) || s.name.starts_with(layout::PROJECTOR) {
            0
        } else if s.name.starts_with(layout::VLM) {
            1
        } else if s.name.starts_with("adapter.") {
            3
        } else {
            2
        };
        // Tensors round their buffers up to 16 bytes.
        out[block].1 += ((rows * words * 4) as u64).max(16).next_multiple_of(16);
    }
    out
}

/// Host bytes of the token table ([`TokenTable`]) at `matmul_dtype`.
pub fn planned_token_table_bytes(cfg: &ModelConfig, matmul_dtype: DType) -> u64 {
    let dtype = match matmul_dtype {
        DType::F32 => DType::F32,
        _ => DType::BF16,
    };
    (cfg.vlm.vocab * dtype.words(cfg.vlm.width) * 4) as u64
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
    fn quant(&self) -> Option<Quant> {
        crate::checkpoint::Checkpoint::quant(self)
    }
    fn read_quant(&self, name: &str) -> Result<Option<QuantRows>> {
        crate::checkpoint::Checkpoint::read_quant(self, name)
    }
}
