//! The expert's weights as the guided solve records them.

use d2vla_kernels::Tensor;

use crate::error::Result;
use crate::layout::EXPERT;
use crate::model::gemma::QkvWeights;
use crate::model::parts::Linear;
use crate::model::Model;

/// The expert's weights, as the GPU holds them.
pub(super) struct Weights {
    pub qkv: Vec<QkvWeights>,
    pub o_proj: Vec<Tensor>,
    pub gate_up: Vec<Tensor>,
    pub down: Vec<Tensor>,
    pub action_in: Linear,
    pub action_out: Linear,
    pub state_proj: Option<Linear>,
}

impl Weights {
    pub fn load(model: &Model) -> Result<Self> {
        let depth = model.config.expert.depth;
        let name = |l: usize, p: &str| format!("{EXPERT}.layers.{l}.{p}");
        let mut w = Weights {
            qkv: Vec::new(),
            o_proj: Vec::new(),
            gate_up: Vec::new(),
            down: Vec::new(),
            action_in: Linear::load(model, "action_in_proj")?,
            action_out: Linear::load(model, "action_out_proj")?,
            state_proj: match model.config.state_token {
                true => Some(Linear::load(model, "state_proj")?),
                false => None,
            },
        };
        for l in 0..depth {
            w.qkv.push(match model.w(&name(l, "self_attn.qkv.weight")) {
                Ok(t) => QkvWeights::Joined(t.clone()),
                Err(_) => QkvWeights::Apart {
                    q: model.w(&name(l, "self_attn.q_proj.weight"))?.clone(),
                    kv: model.w(&name(l, "self_attn.kv.weight"))?.clone(),
                },
            });
            w.o_proj
                .push(model.w(&name(l, "self_attn.o_proj.weight"))?.clone());
            w.gate_up.push(model.w(&name(l, "mlp.gate_up"))?.clone());
            w.down
                .push(model.w(&name(l, "mlp.down_proj.weight"))?.clone());
        }
        Ok(w)
    }

    /// Whether a layer's down projection is stored in parts (over the
    /// device's largest binding): its input gradient then cannot fuse
    /// GeGLU's backward, and needs scratch of its own.
    pub fn down_in_parts(model: &Model) -> bool {
        (0..model.config.expert.depth).any(|l| {
            let name = format!("{EXPERT}.layers.{l}.mlp.down_proj.weight");
            model.w(&name).is_ok_and(|t| t.parts().len() > 1)
        })
    }
}
