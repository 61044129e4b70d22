//! The WGSL modules of the attention family (`shaders/attention/`), each
//! the files it joins, and the host constants generated into them.

use super::*;
use crate::shader::common;
use crate::wgsl;

pub(super) const ATTENTION_CONSTS: &[(&str, u32)] = &[
    ("INVALID", INVALID),
    ("BR", PORTABLE_ROWS),
    ("BK", KEY_TILE),
    ("SR", SUBGROUP_ROWS),
    ("SK", KEY_TILE),
];

pub const ATTENTION: Shader = Shader {
    name: "attention",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_STATS: Shader = Shader {
    name: "attention_stats",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_stats.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_SG: Shader = Shader {
    name: "attention_sg",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        wgsl!("attention/attention_sg_main.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_SG_FREE: Shader = Shader {
    name: "attention_sg_free",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        wgsl!("attention/attention_sg_free.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_SG_LANE: Shader = Shader {
    name: "attention_sg_lane",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_bcast.wgsl"),
        wgsl!("attention/attention_lane_rows.wgsl"),
        wgsl!("attention/attention_sg_lane.wgsl"),
        wgsl!("attention/attention_lane_core_out.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

/// `ATTENTION_SG_LANE` without subgroups (every lane loads every key), for
/// CPU adapters that have none: head dims up to 32.
pub const ATTENTION_LANE: Shader = Shader {
    name: "attention_lane",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_rows.wgsl"),
        wgsl!("attention/attention_lane.wgsl"),
        wgsl!("attention/attention_lane_core_out.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

/// `ATTENTION_SG_LANE` for head dims over 32 (up to 256): the head walked a
/// vec4 at a time.
pub const ATTENTION_SG_LANE_WIDE: Shader = Shader {
    name: "attention_sg_lane_wide",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_wide_core.wgsl"),
        common::LANE_WIDE,
        wgsl!("attention/attention_sg_lane_wide.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_STATS_LANE: Shader = Shader {
    name: "attention_stats_lane",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_bcast.wgsl"),
        wgsl!("attention/attention_lane_stats_keys.wgsl"),
        wgsl!("attention/attention_sg_lane_stats.wgsl"),
        wgsl!("attention/attention_lane_stats_body.wgsl"),
        wgsl!("attention/attention_sg_lane_stats_entry.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

/// `ATTENTION_STATS_LANE` without subgroups (every lane loads every row),
/// for CPU adapters that have none: head dims up to 32.
pub const ATTENTION_STATS_LANE_FREE: Shader = Shader {
    name: "attention_stats_lane_free",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_stats_keys.wgsl"),
        wgsl!("attention/attention_lane_stats.wgsl"),
        wgsl!("attention/attention_lane_stats_body.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

/// The statistics from the scores `ATTENTION_SG_LANE_WIDE` stored (no
/// scores computed again); its own small uniform, no subgroups.
pub const ATTENTION_STATS_STORED: Shader = Shader {
    name: "attention_stats_stored",
    files: &[wgsl!("attention/attention_stats_stored.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// `ATTENTION_STATS_LANE` for head dims over 32 (up to 256).
pub const ATTENTION_STATS_LANE_WIDE: Shader = Shader {
    name: "attention_stats_lane_wide",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_wide_core.wgsl"),
        wgsl!("attention/attention_sg_lane_wide_stats.wgsl"),
        wgsl!("attention/attention_lane_stats_body.wgsl"),
        wgsl!("attention/attention_sg_lane_stats_entry.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

pub const ATTENTION_STATS_SG: Shader = Shader {
    name: "attention_stats_sg",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_sg.wgsl"),
        wgsl!("attention/attention_sg_stats.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[
    &ATTENTION,
    &ATTENTION_STATS,
    &ATTENTION_SG,
    &ATTENTION_SG_FREE,
    &ATTENTION_SG_LANE,
    &ATTENTION_LANE,
    &ATTENTION_SG_LANE_WIDE,
    &ATTENTION_STATS_LANE,
    &ATTENTION_STATS_LANE_FREE,
    &ATTENTION_STATS_STORED,
    &ATTENTION_STATS_LANE_WIDE,
    &ATTENTION_STATS_SG,
];
