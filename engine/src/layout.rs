//! The checkpoint layout: every tensor name the model reads, its shape for a
//! config, and how `d2vla init` fills it. Names follow openpi's PyTorch π0.5
//! layout (SPEC §1) plus `state_proj.*` and `adapter.*` (SPEC §6); Linear
//! weights are `[out, in]`.

use std::collections::BTreeMap;

use crate::config::ModelConfig;
use crate::error::{EngineError, Result};

pub const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
pub const PROJECTOR: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
pub const VLM: &str = "paligemma_with_expert.paligemma.model.language_model";
/// The token table as openpi's converted checkpoints store it (tied weights).
pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

/// What a tensor is, which decides its GPU dtype (matmul weights may be
/// packed bf16; everything else stays f32) and its random init.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Role {
    /// A matmul weight `[out, in]` (conv kernels flattened as `[out, in·p·p]`).
    Matmul,
    /// Biases, norm weights, embeddings, gates, queries: f32 on the GPU.
    Vector,
}

/// How `d2vla init` fills a tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Normal with this standard deviation.
    Normal(f32),
    Zeros,
    Ones,
    /// Every element this value.
    Const(f32),
}

#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub role: Role,
    pub init: Init,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Fills `out` with the next `out.len()` values of this tensor's init,
    /// drawing from `rng` (one normal per element for [`Init::Normal`],
    /// nothing for the constant inits). Calling it chunk by chunk gives the
    /// same values as one call over the whole tensor, which is what lets
    /// `init_checkpoint` stream a model too large to hold and still write
    /// exactly [`HostWeights::random`]'s values.
    pub fn fill_init(&self, rng: &mut SplitMix64, out: &mut [f32]) {
        match self.init {
            Init::Normal(std) => out.iter_mut().for_each(|x| *x = rng.normal() * std),
            Init::Zeros => out.fill(0.0),
            Init::Ones => out.fill(1.0),
            Init::Const(c) => out.fill(c),
        }
    }

    /// The whole tensor's init values (see [`TensorSpec::fill_init`]).
    pub fn init_values(&self, rng: &mut SplitMix64) -> Vec<f32> {
        let mut data = vec![0.0; self.numel()];
        self.fill_init(rng, &mut data);
        data
    }
}

/// Which group of tensors a spec belongs to: checkpoints may lack the
/// optional groups (`state_proj.*`, `adapter.*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Group {
    Base,
    StateProj,
    Adapter,
}

pub fn group_of(name: &str) -> Group {
    let name = name.strip_prefix(LEROBOT_PREFIX).unwrap_or(name);
    if name.starts_with("state_proj.") {
        Group::StateProj
    } else if name.starts_with("adapter.") {
        Group::Adapter
    } else {
        Group::Base
    }
}

struct Specs(Vec<TensorSpec>);

impl Specs {
    fn push(&mut self, name: String, shape: &[usize], role: Role, init: Init) {
        self.0.push(TensorSpec {
            name,
            shape: shape.to_vec(),
            role,
            init,
        });
    }
    /// A Linear `in → out` with bias (weights ~ N(0, 1/in)).
    fn linear(&mut self, prefix: &str, inp: usize, out: usize) {
        self.linear_no_bias(prefix, inp, out);
        self.push(
            format!("{prefix}.bias"),
            &[out],
            Role::Vector,
            Init::Normal(0.02),
        );
    }
    fn linear_no_bias(&mut self, prefix: &str, inp: usize, out: usize) {
        let std = 1.0 / (inp as f32).sqrt();
        self.push(
            format!("{prefix}.weight"),
            &[out, inp],
            Role::Matmul,
            Init::Normal(std),
        );
    }
    /// A zero-initialised Linear (the adapter head's fc2: identity refinement).
    fn linear_zero(&mut self, prefix: &str, inp: usize, out: usize) {
        self.push(
            format!("{prefix}.weight"),
            &[out, inp],
            Role::Matmul,
            Init::Zeros,
        );
        self.push(format!("{prefix}.bias"), &[out], Role::Vector, Init::Zeros);
    }
    fn layer_norm(&mut self, prefix: &str, dim: usize) {
        self.push(format!("{prefix}.weight"), &[dim], Role::Vector, Init::Ones);
        self.push(format!("{prefix}.bias"), &[dim], Role::Vector, Init::Zeros);
    }
    /// Gemma's RMSNorm weight, applied as `(1 + w)`.
    fn rms_norm(&mut self, name: String, dim: usize) {
        self.push(name, &[dim], Role::Vector, Init::Normal(0.1));
    }
}

/// Every tensor the model reads for `cfg`, in a fixed order (the order
/// `d2vla init` writes and the GPU uploads). The token table is listed as
/// `…language_model.embed_tokens.weight`; a checkpoint may hold it as
/// [`LM_HEAD`] instead (see [`token_table_names`]).
pub fn tensor_specs(cfg: &ModelConfig) -> Vec<TensorSpec> {
    let mut s = Specs(Vec::new());
    siglip_specs(&mut s, cfg);
    vlm_specs(&mut s, cfg);
    expert_specs(&mut s, cfg);
    if let Some(a) = &cfg.adapter {
        adapter_specs(&mut s, cfg, a);
    }
    s.0
}

/// SigLIP and the projector.
fn siglip_specs(s: &mut Specs, cfg: &ModelConfig) {
    let v = &cfg.vision;
    let t = cfg.tokens_per_camera();
    s.push(
        format!("{VISION}.embeddings.patch_embedding.weight"),
        &[v.width, 3, v.patch_size, v.patch_size],
        Role::Matmul,
        Init::Normal(1.0 / ((3 * v.patch_size * v.patch_size) as f32).sqrt()),
    );
    s.push(
        format!("{VISION}.embeddings.patch_embedding.bias"),
        &[v.width],
        Role::Vector,
        Init::Normal(0.02),
    );
    s.push(
        format!("{VISION}.embeddings.position_embedding.weight"),
        &[t, v.width],
        Role::Vector,
        Init::Normal(0.1),
    );
    for i in 0..v.depth {
        let p = format!("{VISION}.encoder.layers.{i}");
        s.layer_norm(&format!("{p}.layer_norm1"), v.width);
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            s.linear(&format!("{p}.self_attn.{proj}"), v.width, v.width);
        }
        s.layer_norm(&format!("{p}.layer_norm2"), v.width);
        s.linear(&format!("{p}.mlp.fc1"), v.width, v.mlp);
        s.linear(&format!("{p}.mlp.fc2"), v.mlp, v.width);
    }
    s.layer_norm(&format!("{VISION}.post_layernorm"), v.width);
    s.linear(PROJECTOR, v.width, cfg.vlm.width);
}

/// The VLM (Gemma): the token table and the layers.
fn vlm_specs(s: &mut Specs, cfg: &ModelConfig) {
    let g = &cfg.vlm;
    let kv = g.kv_heads * g.head_dim;
    s.push(
        format!("{VLM}.embed_tokens.weight"),
        &[g.vocab, g.width],
        Role::Vector,
        Init::Normal(1.0 / (g.width as f32).sqrt()),
    );
    for l in 0..g.depth {
        let p = format!("{VLM}.layers.{l}");
        s.rms_norm(format!("{p}.input_layernorm.weight"), g.width);
        s.linear_no_bias(
            &format!("{p}.self_attn.q_proj"),
            g.width,
            g.heads * g.head_dim,
        );
        s.linear_no_bias(&format!("{p}.self_attn.k_proj"), g.width, kv);
        s.linear_no_bias(&format!("{p}.self_attn.v_proj"), g.width, kv);
        s.linear_no_bias(
            &format!("{p}.self_attn.o_proj"),
            g.heads * g.head_dim,
            g.width,
        );
        s.rms_norm(format!("{p}.post_attention_layernorm.weight"), g.width);
        s.linear_no_bias(&format!("{p}.mlp.gate_proj"), g.width, g.mlp);
        s.linear_no_bias(&format!("{p}.mlp.up_proj"), g.width, g.mlp);
        s.linear_no_bias(&format!("{p}.mlp.down_proj"), g.mlp, g.width);
    }
}

/// The action expert, its projections and the optional state token.
fn expert_specs(s: &mut Specs, cfg: &ModelConfig) {
    let (g, e) = (&cfg.vlm, &cfg.expert);
    let kv = g.kv_heads * g.head_dim;
    for l in 0..e.depth {
        let p = format!("{EXPERT}.layers.{l}");
        s.linear(&format!("{p}.input_layernorm.dense"), e.width, 3 * e.width);
        s.linear_no_bias(
            &format!("{p}.self_attn.q_proj"),
            e.width,
            e.heads * e.head_dim,
        );
        s.linear_no_bias(&format!("{p}.self_attn.k_proj"), e.width, kv);
        s.linear_no_bias(&format!("{p}.self_attn.v_proj"), e.width, kv);
        s.linear_no_bias(
            &format!("{p}.self_attn.o_proj"),
            e.heads * e.head_dim,
            e.width,
        );
        s.linear(
            &format!("{p}.post_attention_layernorm.dense"),
            e.width,
            3 * e.width,
        );
        s.linear_no_bias(&format!("{p}.mlp.gate_proj"), e.width, e.mlp);
        s.linear_no_bias(&format!("{p}.mlp.up_proj"), e.width, e.mlp);
        s.linear_no_bias(&format!("{p}.mlp.down_proj"), e.mlp, e.width);
    }
    s.linear(&format!("{EXPERT}.norm.dense"), e.width, 3 * e.width);
    s.linear("action_in_proj", cfg.action_dim, e.width);
    s.linear("action_out_proj", e.width, cfg.action_dim);
    s.linear("time_mlp_in", e.width, e.width);
    s.linear("time_mlp_out", e.width, e.width);
    if cfg.state_token {
        s.linear("state_proj", cfg.action_dim, e.width);
    }
}

/// The adapter: observation projection, context layers, pooling, editor.
fn adapter_specs(s: &mut Specs, cfg: &ModelConfig, a: &crate::config::AdapterConfig) {
    let g = &cfg.vlm;
    let kv = g.kv_heads * g.head_dim;
    s.linear("adapter.obs_proj", g.width, a.width);
    s.push(
        "adapter.camera_embed".into(),
        &[cfg.cameras, a.width],
        Role::Vector,
        Init::Normal(0.1),
    );
    s.linear("adapter.delta_mlp.fc1", 1, a.width);
    s.linear("adapter.delta_mlp.fc2", a.width, a.width);
    s.push(
        "adapter.delta_embed".into(),
        &[a.width],
        Role::Vector,
        Init::Normal(0.1),
    );
    for i in 0..a.context_layers {
        let p = format!("adapter.context.layers.{i}");
        s.layer_norm(&format!("{p}.ln1"), a.width);
        s.layer_norm(&format!("{p}.ln2"), a.width);
        for proj in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            s.linear(&format!("{p}.attn.{proj}"), a.width, a.width);
        }
        s.linear(&format!("{p}.mlp.fc1"), a.width, a.mlp);
        s.linear(&format!("{p}.mlp.fc2"), a.mlp, a.width);
    }
    s.push(
        "adapter.pool.queries".into(),
        &[a.queries, a.width],
        Role::Vector,
        Init::Normal(0.1),
    );
    for proj in ["q_proj", "k_proj", "v_proj", "o_proj"] {
        s.linear(&format!("adapter.pool.attn.{proj}"), a.width, a.width);
    }
    s.layer_norm("adapter.pool.norm", a.width);
    s.linear("adapter.pool.mlp.fc1", a.width, a.mlp);
    s.linear("adapter.pool.mlp.fc2", a.mlp, a.width);
    for l in 0..g.depth {
        let p = format!("adapter.editor.layers.{l}");
        s.layer_norm(&format!("{p}.q_norm"), a.width);
        s.layer_norm(&format!("{p}.k_norm"), kv);
        s.layer_norm(&format!("{p}.v_norm"), kv);
        s.linear(&format!("{p}.q_proj"), a.width, a.width);
        s.linear(&format!("{p}.k_proj"), kv, a.width);
        s.linear(&format!("{p}.v_proj"), kv, a.width);
        s.layer_norm(&format!("{p}.head.norm"), a.width);
        s.linear(&format!("{p}.head.fc1"), a.width, a.mlp);
        s.linear_zero(&format!("{p}.head.fc2"), a.mlp, 2 * kv);
        let g0 = 0.1f64.atanh() as f32;
        s.push(format!("{p}.gate_k"), &[1], Role::Vector, Init::Const(g0));
        s.push(format!("{p}.gate_v"), &[1], Role::Vector, Init::Const(g0));
    }
}

/// The names under which a checkpoint may hold the token table, in order of preference.
pub fn token_table_names() -> [String; 2] {
    [format!("{VLM}.embed_tokens.weight"), LM_HEAD.to_string()]
}

/// lerobot's π0.5 (`PI05Policy`) holds the model as `self.model`: every
/// name carries this prefix.
pub const LEROBOT_PREFIX: &str = "model.";

/// The names a spec tensor may be stored under, in the order they are
/// tried: openpi's PyTorch name (ours), the token table's tied alias
/// ([`token_table_names`]), then lerobot's names for each — the
/// [`LEROBOT_PREFIX`], and `action_time_mlp_*` for `time_mlp_*` (the name
/// π0's time MLP has there; its shape is checked like any other).
pub fn stored_names(name: &str) -> Vec<String> {
    let [table, alias] = token_table_names();
    let mut base = vec![name.to_string()];
    if name == table {
        base.push(alias);
    }
    if let Some(rest) = name.strip_prefix("time_mlp_") {
        base.push(format!("action_time_mlp_{rest}"));
    }
    let lerobot: Vec<String> = base
        .iter()
        .map(|n| format!("{LEROBOT_PREFIX}{n}"))
        .collect();
    base.extend(lerobot);
    base
}

/// A host tensor in f32 (the CPU reference model's weights, and what
/// `d2vla init` writes before it converts).
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A complete set of model weights on the host, by name, with its config.
#[derive(Clone, Debug)]
pub struct HostWeights {
    pub config: ModelConfig,
    pub tensors: BTreeMap<String, HostTensor>,
}

impl HostWeights {
    /// Deterministic random weights for `cfg` (SplitMix64 + Box–Muller), in
    /// the init of each [`TensorSpec`]; fresh adapters refine nothing (SPEC §6
    /// step 4: `head.fc2` zero, gates `atanh(0.1)`).
    pub fn random(cfg: &ModelConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let mut rng = SplitMix64::new(seed);
        let mut tensors = BTreeMap::new();
        // One stream over the tensors in spec order: init_checkpoint draws the same.
        for spec in tensor_specs(cfg) {
            let data = spec.init_values(&mut rng);
            tensors.insert(
                spec.name,
                HostTensor {
                    shape: spec.shape,
                    data,
                },
            );
        }
        Ok(HostWeights {
            config: cfg.clone(),
            tensors,
        })
    }

    /// Fills every adapter `head.fc2` with random values (std `scale/sqrt(in)`),
    /// so the refinement is not the identity: for tests of the adapter.
    pub fn perturb_adapter_heads(&mut self, seed: u64, scale: f32) {
        let mut rng = SplitMix64::new(seed);
        for (name, t) in self.tensors.iter_mut() {
            if name.starts_with("adapter.editor.") && name.contains(".head.fc2.") {
                let fan_in = if t.shape.len() == 2 { t.shape[1] } else { 1 };
                let std = scale / (fan_in as f32).sqrt();
                for x in &mut t.data {
                    *x = rng.normal() * std;
                }
            }
        }
    }

    /// A tensor by name, or an error naming it.
    pub fn get(&self, name: &str) -> Result<&HostTensor> {
        self.tensors.get(name).ok_or_else(|| EngineError::Tensor {
            path: "<host weights>".into(),
            tensor: name.into(),
            detail: "missing".into(),
        })
    }

    /// The token table, under either of its names.
    pub fn token_table(&self) -> Result<&HostTensor> {
        let [a, b] = token_table_names();
        self.tensors
            .get(&a)
            .or_else(|| self.tensors.get(&b))
            .ok_or(EngineError::Tensor {
                path: "<host weights>".into(),
                tensor: a,
                detail: format!("missing (nor found as {b})"),
            })
    }

    /// Rounds every matmul weight to bf16 in place: what the GPU computes
    /// with when it keeps matmul weights packed, so a CPU reference on these
    /// weights differs from the GPU only by f32 accumulation order.
    pub fn round_matmul_to_bf16(&mut self) {
        for spec in tensor_specs(&self.config) {
            if spec.role == Role::Matmul {
                if let Some(t) = self.tensors.get_mut(&spec.name) {
                    for x in &mut t.data {
                        *x = half::bf16::from_f32(*x).to_f32();
                    }
                }
            }
        }
    }
}

/// SplitMix64: a small, well-known, seedable generator — the same stream on
/// every platform, so a seed names one checkpoint.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box–Muller, one value per call).
    pub fn normal(&mut self) -> f32 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_groups_follow_the_config() {
        let cfg = ModelConfig::tiny();
        let specs = tensor_specs(&cfg);
        let mut names: Vec<_> = specs.iter().map(|s| s.name.as_str()).collect();
        names.sort();
        let n = names.len();
        names.dedup();
        assert_eq!(names.len(), n, "duplicate tensor names");
        assert!(specs.iter().any(|s| group_of(&s.name) == Group::Adapter));
        assert!(specs.iter().any(|s| s.name == "state_proj.weight"));
        let mut pi05 = cfg.clone();
        pi05.adapter = None;
        pi05.state_token = false;
        assert!(tensor_specs(&pi05)
            .iter()
            .all(|s| group_of(&s.name) == Group::Base));
    }

    #[test]
    fn pi05_has_about_three_billion_parameters() {
        let total: usize = tensor_specs(&ModelConfig::pi05())
            .iter()
            .map(|s| s.numel())
            .sum();
        assert!((3.0e9..4.0e9).contains(&(total as f64)), "{total}");
    }

    #[test]
    fn random_weights_are_deterministic_and_fresh_adapters_are_identity() {
        let cfg = ModelConfig::tiny();
        let a = HostWeights::random(&cfg, 7).unwrap();
        let b = HostWeights::random(&cfg, 7).unwrap();
        let c = HostWeights::random(&cfg, 8).unwrap();
        assert_eq!(a.tensors, b.tensors);
        assert_ne!(a.tensors, c.tensors);
        let fc2 = a.get("adapter.editor.layers.0.head.fc2.weight").unwrap();
        assert!(fc2.data.iter().all(|&x| x == 0.0));
        let g = a.get("adapter.editor.layers.1.gate_k").unwrap().data[0];
        assert!((g.tanh() - 0.1).abs() < 1e-6);
        assert!(a
            .get("no.such.tensor")
            .unwrap_err()
            .to_string()
            .contains("no.such.tensor"));
    }
}
