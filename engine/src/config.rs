//! The model's dimensions (SPEC §1, §1b): every one explicit, serialized as
//! the `d2vla.config` JSON record of the checkpoints we write, with the
//! presets `pi05` (the full model) and `tiny` (for tests on a software adapter).

use serde::{Deserialize, Serialize};

use crate::error::{EngineError, Result};

/// SigLIP image encoder (`E_img`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
}

/// The Gemma VLM (`Φ`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmConfig {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub mlp: usize,
    pub vocab: usize,
    pub rope_theta: f64,
}

/// The Gemma action expert (`v_θ`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub mlp: usize,
}

/// The dynamic feature adapter (SPEC §6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdapterConfig {
    pub width: usize,
    pub context_layers: usize,
    pub heads: usize,
    pub mlp: usize,
    pub queries: usize,
}

/// Every dimension of a model. `adapter: None` is a checkpoint without
/// `adapter.*` (fast path off); `state_token: false` is π0.5 mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub vision: VisionConfig,
    pub vlm: VlmConfig,
    pub expert: ExpertConfig,
    pub adapter: Option<AdapterConfig>,
    pub cameras: usize,
    pub instruction_slots: usize,
    pub action_dim: usize,
    pub action_horizon: usize,
    pub state_token: bool,
    pub norm_eps: f64,
}

/// The safetensors metadata key holding the config JSON.
pub const CONFIG_KEY: &str = "d2vla.config";

impl ModelConfig {
    /// The full π0.5 + D²-VLA model (SPEC §1).
    pub fn pi05() -> Self {
        ModelConfig {
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 1152,
                depth: 27,
                heads: 16,
                mlp: 4304,
            },
            vlm: VlmConfig {
                width: 2048,
                depth: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp: 16384,
                vocab: 257152,
                rope_theta: 10000.0,
            },
            expert: ExpertConfig {
                width: 1024,
                depth: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp: 4096,
            },
            adapter: Some(AdapterConfig {
                width: 1024,
                context_layers: 2,
                heads: 8,
                mlp: 4096,
                queries: 32,
            }),
            cameras: 3,
            instruction_slots: 200,
            action_dim: 32,
            action_horizon: 25,
            state_token: true,
            norm_eps: 1e-6,
        }
    }

    /// A small model with every structural feature of `pi05` (GQA with two
    /// KV heads, adapter, state token), fast enough for tests on a software
    /// adapter: 56×56 images in 14×14 patches (T = 16), P = 3·16 + 8 = 56.
    pub fn tiny() -> Self {
        ModelConfig {
            vision: VisionConfig {
                image_size: 56,
                patch_size: 14,
                width: 32,
                depth: 2,
                heads: 2,
                mlp: 64,
            },
            vlm: VlmConfig {
                width: 64,
                depth: 2,
                heads: 4,
                kv_heads: 2,
                head_dim: 16,
                mlp: 128,
                vocab: 300,
                rope_theta: 10000.0,
            },
            expert: ExpertConfig {
                width: 32,
                depth: 2,
                heads: 4,
                kv_heads: 2,
                head_dim: 16,
                mlp: 64,
            },
            adapter: Some(AdapterConfig {
                width: 32,
                context_layers: 2,
                heads: 4,
                mlp: 64,
                queries: 8,
            }),
            cameras: 3,
            instruction_slots: 8,
            action_dim: 32,
            action_horizon: 8,
            state_token: true,
            norm_eps: 1e-6,
        }
    }

    /// A middle size a CI machine can afford for pass benchmarks: `pi05`'s
    /// 224×224 images in 14×14 patches (T = 256) and its token layout with
    /// 32 instruction slots (P = 800), widths 128–256, 4 layers.
    pub fn mid() -> Self {
        ModelConfig {
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 256,
                depth: 4,
                heads: 4,
                mlp: 1024,
            },
            vlm: VlmConfig {
                width: 256,
                depth: 4,
                heads: 4,
                kv_heads: 1,
                head_dim: 64,
                mlp: 1024,
                vocab: 1024,
                rope_theta: 10000.0,
            },
            expert: ExpertConfig {
                width: 128,
                depth: 4,
                heads: 4,
                kv_heads: 1,
                head_dim: 64,
                mlp: 512,
            },
            adapter: Some(AdapterConfig {
                width: 128,
                context_layers: 2,
                heads: 4,
                mlp: 512,
                queries: 16,
            }),
            cameras: 3,
            instruction_slots: 32,
            action_dim: 32,
            action_horizon: 10,
            state_token: true,
            norm_eps: 1e-6,
        }
    }

    /// A preset by name: `pi05`, `mid` or `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "pi05" => Ok(Self::pi05()),
            "tiny" => Ok(Self::tiny()),
            "mid" => Ok(Self::mid()),
            other => Err(EngineError::Config(format!(
                "unknown preset {other:?} (known: pi05, mid, tiny)"
            ))),
        }
    }

    pub const PRESETS: &'static [&'static str] = &["pi05", "mid", "tiny"];

    /// Visual tokens per camera, `T = (image_size / patch_size)²`.
    pub fn tokens_per_camera(&self) -> usize {
        let side = self.vision.image_size / self.vision.patch_size;
        side * side
    }

    /// Physical positions per observation block, `P = C·T + S`.
    pub fn block_len(&self) -> usize {
        self.cameras * self.tokens_per_camera() + self.instruction_slots
    }

    /// Width of one layer's keys (or values) per slot, `nkv·dh`.
    pub fn kv_width(&self) -> usize {
        self.vlm.kv_heads * self.vlm.head_dim
    }

    /// Expert tokens per velocity: the state token (D²-VLA) and `H` actions.
    pub fn suffix_len(&self) -> usize {
        self.action_horizon + usize::from(self.state_token)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a config always serializes")
    }

    pub fn from_json(s: &str) -> Result<Self> {
        let cfg: Self = serde_json::from_str(s)
            .map_err(|e| EngineError::Config(format!("{CONFIG_KEY}: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every constraint the model and the kernels put on the sizes.
    pub fn validate(&self) -> Result<()> {
        self.validate_sizes()?;
        self.validate_numbers()?;
        if let Some(a) = &self.adapter {
            validate_adapter(a)?;
        }
        Ok(())
    }

    /// Sizes: positive, and the multiples the blocks and kernels need.
    fn validate_sizes(&self) -> Result<()> {
        let bad = |m: String| Err(EngineError::Config(m));
        let v = &self.vision;
        let positive = [
            ("vision.image_size", v.image_size),
            ("vision.patch_size", v.patch_size),
            ("vision.width", v.width),
            ("vision.depth", v.depth),
            ("vision.heads", v.heads),
            ("vision.mlp", v.mlp),
            ("vlm.width", self.vlm.width),
            ("vlm.depth", self.vlm.depth),
            ("vlm.heads", self.vlm.heads),
            ("vlm.kv_heads", self.vlm.kv_heads),
            ("vlm.head_dim", self.vlm.head_dim),
            ("vlm.mlp", self.vlm.mlp),
            ("vlm.vocab", self.vlm.vocab),
            ("expert.width", self.expert.width),
            ("expert.heads", self.expert.heads),
            ("expert.mlp", self.expert.mlp),
            ("cameras", self.cameras),
            ("instruction_slots", self.instruction_slots),
            ("action_dim", self.action_dim),
            ("action_horizon", self.action_horizon),
        ];
        for (name, x) in positive {
            if x == 0 {
                return bad(format!("{name} must be positive"));
            }
        }
        if !v.image_size.is_multiple_of(v.patch_size) {
            return bad(format!(
                "vision.image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if !v.width.is_multiple_of(v.heads) {
            return bad(format!(
                "vision.width {} is not a multiple of heads {}",
                v.width, v.heads
            ));
        }
        let e = &self.expert;
        if e.depth != self.vlm.depth
            || e.kv_heads != self.vlm.kv_heads
            || e.head_dim != self.vlm.head_dim
        {
            return bad(format!(
                "the expert reads the VLM's KV layer by layer: depth, kv_heads, head_dim must match \
                 (expert {}/{}/{}, vlm {}/{}/{})",
                e.depth, e.kv_heads, e.head_dim, self.vlm.depth, self.vlm.kv_heads, self.vlm.head_dim
            ));
        }
        for (name, heads, kv) in [
            ("vlm", self.vlm.heads, self.vlm.kv_heads),
            ("expert", e.heads, e.kv_heads),
        ] {
            if heads % kv != 0 {
                return bad(format!(
                    "{name}.heads {heads} is not a multiple of kv_heads {kv}"
                ));
            }
        }
        let dh = self.vlm.head_dim;
        if !dh.is_multiple_of(8) || dh > 256 {
            return bad(format!(
                "head_dim {dh} must be a multiple of 8 and at most 256 (the attention kernel)"
            ));
        }
        Ok(())
    }

    /// The RoPE base, the norms' epsilon, the time embedding's width.
    fn validate_numbers(&self) -> Result<()> {
        let bad = |m: String| Err(EngineError::Config(m));
        let e = &self.expert;
        if !(self.vlm.rope_theta.is_finite() && self.vlm.rope_theta > 1.0) {
            return bad(format!(
                "vlm.rope_theta {} must be finite and above 1",
                self.vlm.rope_theta
            ));
        }
        if !(self.norm_eps.is_finite() && self.norm_eps > 0.0) {
            return bad(format!(
                "norm_eps {} must be finite and positive",
                self.norm_eps
            ));
        }
        if !e.width.is_multiple_of(2) {
            return bad(format!(
                "expert.width {} must be even (the [sin, cos] time embedding)",
                e.width
            ));
        }
        Ok(())
    }
}

/// The adapter's sizes: positive, its width a multiple of its heads.
fn validate_adapter(a: &AdapterConfig) -> Result<()> {
    let bad = |m: String| Err(EngineError::Config(m));
    for (name, x) in [
        ("adapter.width", a.width),
        ("adapter.heads", a.heads),
        ("adapter.mlp", a.mlp),
        ("adapter.queries", a.queries),
    ] {
        if x == 0 {
            return bad(format!("{name} must be positive"));
        }
    }
    if !a.width.is_multiple_of(a.heads) {
        return bad(format!(
            "adapter.width {} is not a multiple of heads {}",
            a.width, a.heads
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for name in ModelConfig::PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            assert_eq!(ModelConfig::from_json(&cfg.to_json()).unwrap(), cfg);
        }
        let pi = ModelConfig::pi05();
        assert_eq!(
            (pi.tokens_per_camera(), pi.block_len(), pi.kv_width()),
            (256, 968, 256)
        );
        assert_eq!(ModelConfig::tiny().block_len(), 56);
    }

    #[test]
    fn json_has_exactly_the_spec_keys() {
        let spec = r#"{"vision": {"image_size": 224, "patch_size": 14, "width": 1152, "depth": 27, "heads": 16, "mlp": 4304},
 "vlm": {"width": 2048, "depth": 18, "heads": 8, "kv_heads": 1, "head_dim": 256, "mlp": 16384,
         "vocab": 257152, "rope_theta": 10000.0},
 "expert": {"width": 1024, "depth": 18, "heads": 8, "kv_heads": 1, "head_dim": 256, "mlp": 4096},
 "adapter": {"width": 1024, "context_layers": 2, "heads": 8, "mlp": 4096, "queries": 32},
 "cameras": 3, "instruction_slots": 200, "action_dim": 32, "action_horizon": 25,
 "state_token": true, "norm_eps": 1e-6}"#;
        assert_eq!(ModelConfig::from_json(spec).unwrap(), ModelConfig::pi05());
        let no_adapter = spec.replace(
            r#"{"width": 1024, "context_layers": 2, "heads": 8, "mlp": 4096, "queries": 32}"#,
            "null",
        );
        assert_eq!(ModelConfig::from_json(&no_adapter).unwrap().adapter, None);
        let extra = spec.replace(r#""cameras": 3"#, r#""cameras": 3, "colour": 1"#);
        assert!(ModelConfig::from_json(&extra)
            .unwrap_err()
            .to_string()
            .contains("colour"));
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let mut c = ModelConfig::tiny();
        c.expert.depth = 3;
        assert!(c.validate().unwrap_err().to_string().contains("depth"));
        let mut c = ModelConfig::tiny();
        c.vision.image_size = 50;
        assert!(c.validate().unwrap_err().to_string().contains("patch_size"));
        let mut c = ModelConfig::tiny();
        c.vlm.head_dim = 12;
        c.expert.head_dim = 12;
        assert!(c.validate().unwrap_err().to_string().contains("head_dim"));
        assert!(ModelConfig::preset("pi0").is_err());
    }
}
