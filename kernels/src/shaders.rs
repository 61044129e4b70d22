//! Every WGSL module the kernels build, as embedded source. A module may be
//! several hand-written files joined (the subgroup GEMM extends `gemm.wgsl`).
//!
//! Numbers the host and a shader must agree on (tile sizes, rows per
//! workgroup, epilogue codes, sentinels, array bounds) are Rust constants,
//! written once in the kernel's module; [`Shader::source`] generates their
//! WGSL `const` declarations ahead of the files, so no shader file repeats
//! them. Values chosen per adapter (lanes per workgroup) are WGSL `override`s
//! the host sets whenever it builds a pipeline; their WGSL defaults only
//! serve the translation test (`tests/shaders.rs`). Uniform structs are
//! checked against their Rust definitions in [`crate::uniforms`].

use crate::{attention, gemm, mha, norm, select};

/// One shader module.
#[derive(Debug)]
pub struct Shader {
    pub name: &'static str,
    pub files: &'static [&'static str],
    /// Uses subgroup builtins: built only where the device has `SUBGROUP`.
    pub needs_subgroups: bool,
    /// `const NAME: u32` declarations generated ahead of the files, from
    /// the Rust constants of the same meaning.
    pub consts: &'static [(&'static str, u32)],
}

impl Shader {
    pub fn source(&self) -> String {
        let mut src = String::new();
        if !self.consts.is_empty() {
            src.push_str("// Generated from the host's constants (kernels/src/shaders.rs).\n");
            for (name, value) in self.consts {
                src.push_str(&format!("const {name}: u32 = {value}u;\n"));
            }
        }
        src + &self.files.concat()
    }
}

const GEMM_CONSTS: &[(&str, u32)] = &[
    ("EPI_NONE", gemm::epilogue_code::NONE),
    ("EPI_GELU_TANH", gemm::epilogue_code::GELU_TANH),
    ("EPI_SILU", gemm::epilogue_code::SILU),
    ("EPI_RESIDUAL", gemm::epilogue_code::RESIDUAL),
    ("EPI_GATED_RESIDUAL", gemm::epilogue_code::GATED_RESIDUAL),
    ("EPI_GEGLU", gemm::epilogue_code::GEGLU),
    ("EPI_KV_RESIDUAL", gemm::epilogue_code::KV_RESIDUAL),
    ("EPI_FIRST_ROW", gemm::epilogue_code::FIRST_ROW),
    ("TM", gemm::TILED.m),
    ("TN", gemm::TILED.n),
    ("TK", gemm::TILED_K),
    ("SG_ROWS", gemm::SG_ROWS),
];
const ATTENTION_CONSTS: &[(&str, u32)] = &[
    ("INVALID", attention::INVALID),
    ("BR", attention::PORTABLE_ROWS),
    ("BK", attention::KEY_TILE),
    ("SR", attention::SUBGROUP_ROWS),
    ("SK", attention::KEY_TILE),
];
const MHA_CONSTS: &[(&str, u32)] = &[
    ("MAX_BR", mha::MAX_ROWS as u32),
    ("MAX_BK", mha::MAX_KEYS as u32),
    ("MAX_TILE", mha::MAX_TILE as u32),
];
const ROW_CONSTS: &[(&str, u32)] = &[("MAX_WG", norm::MAX_ROW_LANES)];
const SELECT_CONSTS: &[(&str, u32)] = &[
    ("MAX_WG", select::MAX_LANES),
    ("MAX_T", select::MAX_TOKENS as u32),
    ("LANE_MAX", select::LANE_POSITIONS),
    ("NONE", select::NONE),
];

macro_rules! wgsl {
    ($f:literal) => {
        include_str!(concat!("../../shaders/", $f))
    };
}

pub const GEMM: Shader = Shader {
    name: "gemm",
    files: &[
        wgsl!("gemm.wgsl"),
        wgsl!("gemm_nosplit.wgsl"),
        wgsl!("kv_residual.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: GEMM_CONSTS,
};
pub const GEMM_SG: Shader = Shader {
    name: "gemm_sg",
    files: &[
        wgsl!("gemm.wgsl"),
        wgsl!("gemm_sg.wgsl"),
        wgsl!("gemm_nosplit.wgsl"),
        wgsl!("kv_residual.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: GEMM_CONSTS,
};
/// The GEMM with a split output (a joined Q|K|V projection): one storage
/// binding more than the plain modules.
pub const GEMM_SPLIT: Shader = Shader {
    name: "gemm_split",
    files: &[
        wgsl!("gemm.wgsl"),
        wgsl!("gemm_split.wgsl"),
        wgsl!("kv_residual.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: GEMM_CONSTS,
};
pub const GEMM_SG_SPLIT: Shader = Shader {
    name: "gemm_sg_split",
    files: &[
        wgsl!("gemm.wgsl"),
        wgsl!("gemm_sg.wgsl"),
        wgsl!("gemm_split.wgsl"),
        wgsl!("kv_residual.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: GEMM_CONSTS,
};
pub const NORM: Shader = Shader {
    name: "norm",
    files: &[wgsl!("norm_f32.wgsl"), wgsl!("norm.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};
pub const NORM_V4: Shader = Shader {
    name: "norm_v4",
    files: &[wgsl!("norm_vec4.wgsl"), wgsl!("norm.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};
pub const ELEMENTWISE: Shader = Shader {
    name: "elementwise",
    files: &[
        wgsl!("elementwise_f32.wgsl"),
        wgsl!("elementwise.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: &[],
};
pub const ELEMENTWISE_V4: Shader = Shader {
    name: "elementwise_v4",
    files: &[
        wgsl!("elementwise_vec4.wgsl"),
        wgsl!("elementwise.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: &[],
};
pub const SOFTMAX: Shader = Shader {
    name: "softmax",
    files: &[wgsl!("softmax_f32.wgsl"), wgsl!("softmax.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};
pub const SOFTMAX_V4: Shader = Shader {
    name: "softmax_v4",
    files: &[wgsl!("softmax_vec4.wgsl"), wgsl!("softmax.wgsl")],
    needs_subgroups: false,
    consts: ROW_CONSTS,
};
pub const EMBED: Shader = Shader {
    name: "embed",
    files: &[wgsl!("embed.wgsl")],
    needs_subgroups: false,
    consts: &[],
};
pub const TIME: Shader = Shader {
    name: "time",
    files: &[wgsl!("time.wgsl")],
    needs_subgroups: false,
    consts: &[],
};
pub const PATCH: Shader = Shader {
    name: "patch",
    files: &[wgsl!("patch.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const RESIZE: Shader = Shader {
    name: "resize",
    files: &[wgsl!("resize.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const RESIZE_SEPARABLE: Shader = Shader {
    name: "resize_separable",
    files: &[wgsl!("resize_separable.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const SELECT: Shader = Shader {
    name: "select",
    files: &[wgsl!("select.wgsl")],
    needs_subgroups: false,
    consts: SELECT_CONSTS,
};

pub const SCORE: Shader = Shader {
    name: "score",
    files: &[wgsl!("score.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

pub const ATTENTION: Shader = Shader {
    name: "attention",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_STATS: Shader = Shader {
    name: "attention_stats",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_stats.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_SG: Shader = Shader {
    name: "attention_sg",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("attention_sg_main.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_SG_FREE: Shader = Shader {
    name: "attention_sg_free",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("attention_sg_free.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_SG_LANE: Shader = Shader {
    name: "attention_sg_lane",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_core.wgsl"),
        wgsl!("attention_lane_bcast.wgsl"),
        wgsl!("attention_lane_rows.wgsl"),
        wgsl!("attention_sg_lane.wgsl"),
        wgsl!("attention_lane_core_out.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
/// `ATTENTION_SG_LANE` without subgroups (every lane loads every key), for
/// CPU adapters that have none: head dims up to 32.
pub const ATTENTION_LANE: Shader = Shader {
    name: "attention_lane",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_core.wgsl"),
        wgsl!("attention_lane_rows.wgsl"),
        wgsl!("attention_lane.wgsl"),
        wgsl!("attention_lane_core_out.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};
/// `ATTENTION_SG_LANE` for head dims over 32 (up to 256): the head walked a
/// vec4 at a time.
pub const ATTENTION_SG_LANE_WIDE: Shader = Shader {
    name: "attention_sg_lane_wide",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_wide_core.wgsl"),
        wgsl!("lane_wide.wgsl"),
        wgsl!("attention_sg_lane_wide.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_STATS_LANE: Shader = Shader {
    name: "attention_stats_lane",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_core.wgsl"),
        wgsl!("attention_lane_bcast.wgsl"),
        wgsl!("attention_lane_stats_keys.wgsl"),
        wgsl!("attention_sg_lane_stats.wgsl"),
        wgsl!("attention_lane_stats_body.wgsl"),
        wgsl!("attention_sg_lane_stats_entry.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
/// `ATTENTION_STATS_LANE` without subgroups (every lane loads every row),
/// for CPU adapters that have none: head dims up to 32.
pub const ATTENTION_STATS_LANE_FREE: Shader = Shader {
    name: "attention_stats_lane_free",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_core.wgsl"),
        wgsl!("attention_lane_stats_keys.wgsl"),
        wgsl!("attention_lane_stats.wgsl"),
        wgsl!("attention_lane_stats_body.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};
/// The statistics from the scores `ATTENTION_SG_LANE_WIDE` stored (no
/// scores computed again); its own small uniform, no subgroups.
pub const ATTENTION_STATS_STORED: Shader = Shader {
    name: "attention_stats_stored",
    files: &[wgsl!("attention_stats_stored.wgsl")],
    needs_subgroups: false,
    consts: &[],
};
/// `ATTENTION_STATS_LANE` for head dims over 32 (up to 256).
pub const ATTENTION_STATS_LANE_WIDE: Shader = Shader {
    name: "attention_stats_lane_wide",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("attention_lane_key.wgsl"),
        wgsl!("attention_lane_wide_core.wgsl"),
        wgsl!("attention_sg_lane_wide_stats.wgsl"),
        wgsl!("attention_lane_stats_body.wgsl"),
        wgsl!("attention_sg_lane_stats_entry.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};
pub const ATTENTION_STATS_SG: Shader = Shader {
    name: "attention_stats_sg",
    files: &[
        wgsl!("attention_common.wgsl"),
        wgsl!("attention_sg.wgsl"),
        wgsl!("attention_sg_stats.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

pub const MHA: Shader = Shader {
    name: "mha",
    files: &[wgsl!("mha_f32.wgsl"), wgsl!("mha.wgsl"), wgsl!("slot.wgsl")],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};
pub const MHA_V4: Shader = Shader {
    name: "mha_v4",
    files: &[
        wgsl!("mha_vec4.wgsl"),
        wgsl!("mha.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};
pub const MHA_LANE: Shader = Shader {
    name: "mha_lane",
    files: &[
        wgsl!("mha_vec4.wgsl"),
        wgsl!("mha.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("mha_lane.wgsl"),
        wgsl!("mha_lane_sg.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: MHA_CONSTS,
};
/// `MHA_LANE` without subgroups (every lane loads every key of a tile), for
/// CPU adapters that have none: head dims up to 32.
pub const MHA_LANE_FREE: Shader = Shader {
    name: "mha_lane_free",
    files: &[
        wgsl!("mha_vec4.wgsl"),
        wgsl!("mha.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("mha_lane.wgsl"),
        wgsl!("mha_lane_free.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};
/// `MHA_LANE` for head dims over 32 (up to 256): the head walked a vec4 at a
/// time, the outputs kept in `out`.
pub const MHA_LANE_WIDE: Shader = Shader {
    name: "mha_lane_wide",
    files: &[
        wgsl!("mha_vec4.wgsl"),
        wgsl!("mha.wgsl"),
        wgsl!("lane.wgsl"),
        wgsl!("lane_softmax.wgsl"),
        wgsl!("lane_wide.wgsl"),
        wgsl!("mha_lane_wide.wgsl"),
        wgsl!("slot.wgsl"),
    ],
    needs_subgroups: true,
    consts: MHA_CONSTS,
};

/// Every module, for the portability test.
pub const ALL: &[&Shader] = &[
    &GEMM,
    &GEMM_SG,
    &GEMM_SPLIT,
    &GEMM_SG_SPLIT,
    &NORM,
    &NORM_V4,
    &ELEMENTWISE,
    &ELEMENTWISE_V4,
    &SOFTMAX,
    &SOFTMAX_V4,
    &EMBED,
    &TIME,
    &PATCH,
    &RESIZE,
    &RESIZE_SEPARABLE,
    &SELECT,
    &SCORE,
    &ATTENTION,
    &ATTENTION_STATS,
    &ATTENTION_SG,
    &ATTENTION_SG_FREE,
    &ATTENTION_SG_LANE,
    &ATTENTION_LANE,
    &ATTENTION_SG_LANE_WIDE,
    &ATTENTION_STATS_LANE,
    &ATTENTION_STATS_LANE_FREE,
    &ATTENTION_STATS_LANE_WIDE,
    &ATTENTION_STATS_STORED,
    &ATTENTION_STATS_SG,
    &MHA,
    &MHA_V4,
    &MHA_LANE,
    &MHA_LANE_FREE,
    &MHA_LANE_WIDE,
];
