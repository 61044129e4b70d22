//! Every WGSL module the kernels build, as embedded source. A module may be
//! several hand-written files joined (the subgroup GEMM extends `gemm.wgsl`).

/// One shader module.
#[derive(Debug)]
pub struct Shader {
    pub name: &'static str,
    pub files: &'static [&'static str],
    /// Uses subgroup builtins: built only where the device has `SUBGROUP`.
    pub needs_subgroups: bool,
}

impl Shader {
    pub fn source(&self) -> String {
        self.files.concat()
    }
}

macro_rules! wgsl {
    ($f:literal) => {
        include_str!(concat!("../../shaders/", $f))
    };
}

pub const GEMM: Shader = Shader {
    name: "gemm",
    files: &[wgsl!("gemm.wgsl"), wgsl!("kv_residual.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const GEMM_SG: Shader = Shader {
    name: "gemm_sg",
    files: &[wgsl!("gemm.wgsl"), wgsl!("gemm_sg.wgsl"), wgsl!("kv_residual.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: true,
};
pub const NORM: Shader = Shader {
    name: "norm",
    files: &[wgsl!("norm_f32.wgsl"), wgsl!("norm.wgsl")],
    needs_subgroups: false,
};
pub const NORM_V4: Shader = Shader {
    name: "norm_v4",
    files: &[wgsl!("norm_vec4.wgsl"), wgsl!("norm.wgsl")],
    needs_subgroups: false,
};
pub const ELEMENTWISE: Shader = Shader {
    name: "elementwise",
    files: &[wgsl!("elementwise_f32.wgsl"), wgsl!("elementwise.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const ELEMENTWISE_V4: Shader = Shader {
    name: "elementwise_v4",
    files: &[wgsl!("elementwise_vec4.wgsl"), wgsl!("elementwise.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const SOFTMAX: Shader = Shader {
    name: "softmax",
    files: &[wgsl!("softmax_f32.wgsl"), wgsl!("softmax.wgsl")],
    needs_subgroups: false,
};
pub const SOFTMAX_V4: Shader = Shader {
    name: "softmax_v4",
    files: &[wgsl!("softmax_vec4.wgsl"), wgsl!("softmax.wgsl")],
    needs_subgroups: false,
};
pub const EMBED: Shader = Shader {
    name: "embed",
    files: &[wgsl!("embed.wgsl")],
    needs_subgroups: false,
};
pub const TIME: Shader = Shader {
    name: "time",
    files: &[wgsl!("time.wgsl")],
    needs_subgroups: false,
};
pub const PATCH: Shader = Shader {
    name: "patch",
    files: &[wgsl!("patch.wgsl")],
    needs_subgroups: false,
};

pub const SELECT: Shader = Shader {
    name: "select",
    files: &[wgsl!("select.wgsl")],
    needs_subgroups: false,
};

pub const SCORE: Shader = Shader {
    name: "score",
    files: &[wgsl!("score.wgsl")],
    needs_subgroups: false,
};

pub const ATTENTION: Shader = Shader {
    name: "attention",
    files: &[wgsl!("attention_common.wgsl"), wgsl!("attention.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const ATTENTION_STATS: Shader = Shader {
    name: "attention_stats",
    files: &[wgsl!("attention_common.wgsl"), wgsl!("attention_stats.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const ATTENTION_SG: Shader = Shader {
    name: "attention_sg",
    files: &[wgsl!("attention_common.wgsl"), wgsl!("attention_sg.wgsl"), wgsl!("attention_sg_main.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: true,
};
pub const ATTENTION_STATS_SG: Shader = Shader {
    name: "attention_stats_sg",
    files: &[wgsl!("attention_common.wgsl"), wgsl!("attention_sg.wgsl"), wgsl!("attention_sg_stats.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: true,
};

pub const MHA: Shader = Shader {
    name: "mha",
    files: &[wgsl!("mha_f32.wgsl"), wgsl!("mha.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};
pub const MHA_V4: Shader = Shader {
    name: "mha_v4",
    files: &[wgsl!("mha_vec4.wgsl"), wgsl!("mha.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
};

/// Every module, for the portability test.
pub const ALL: &[&Shader] = &[&GEMM, &GEMM_SG, &NORM, &NORM_V4, &ELEMENTWISE, &ELEMENTWISE_V4, &SOFTMAX, &SOFTMAX_V4, &EMBED, &TIME, &PATCH, &SELECT, &SCORE, &ATTENTION, &ATTENTION_STATS, &ATTENTION_SG, &ATTENTION_STATS_SG, &MHA, &MHA_V4];
