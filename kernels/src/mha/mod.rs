//! Dense multi-head attention without RoPE (shader `mha.wgsl`): SigLIP's
//! per-image self-attention and the adapter's attentions (SPEC §6) — context
//! self-attention with a key mask, the pooler's cross-attention, and the
//! editor's single-head attentions with head dim 1024.
//!
//! Rows are grouped in `segments` (images, or one batch) that never see each
//! other: query row `i` of segment `s` is row `s·nq + i` of `q`, key row `j`
//! is row `s·nk + j` of `k` and `v`, and head `h` is columns
//! `[h·dh, (h+1)·dh)` of a row. Each of q, k, v and out is a column slice of
//! a row tensor (an element offset and a row stride), so a fused `[q|k|v]`
//! projection is read in place. For every row and head,
//!
//! `out[row, h·dh + d] = Σ_j softmax_j(scale · q·k_j) v_j[d]`
//!
//! over the segment's valid keys (`key_valid`, 0 = masked). A query whose
//! keys are all masked gets a zero row. The K and V rows of masked keys are
//! never read. f32 throughout, accumulated in f32 with an online
//! (max-subtracted) softmax over key tiles, so any nk works.
//!
//! One workgroup per (block of 16 queries, or 32 when keys are few; head;
//! segment); within it, 16 × 16 register blocks of scores and 16 queries × 4
//! head-dim units of output per lane (see the shader). A head dim wider than 4 units × 256 lanes is split
//! over several workgroups (d-slices), each recomputing the scores. Where the
//! head dim, offsets and strides are all multiples of 4 the vec4 version
//! runs (a quarter of the loads). `mha_rows=` (16 or 32 queries per
//! workgroup), `mha_keys=` (keys per tile, a multiple of 16 up to 64)
//! and `mha_lanes=` (lanes per workgroup at most) override the tile
//! sizes, for tests and tuning ([`MhaTiling`], read once by
//! [`crate::KernelChoice`]). The large blocks make big shaders: on
//! llvmpipe each pipeline (version × mask × lanes × tiles) takes a few
//! seconds to compile the first time it is built (Mesa keeps it in its disk
//! cache), so build them when the model loads.
//!
//! On CPU adapters with 8-lane subgroups (lavapipe) vec4 layouts with head
//! dims up to 256 take the one-softmax-per-lane versions instead: one
//! subgroup per 64 queries, the keys shared by broadcast (`mha_lane.wgsl`
//! with `mha_lane_sg.wgsl` up to dh 32, `mha_lane_wide.wgsl` above). On CPU
//! adapters without them (llvmpipe through GL) head dims up to 32 take the
//! same layout with every lane loading every key (`mha_lane_free.wgsl`).

use crate::dispatch::{dispatch, Dispatch};
use crate::error::{Error, Result};
use crate::shader::{common, Shader};
use crate::slot::{check_whole, Offset, SlotRef, SlotTable};
use crate::tensor::{rows_and_len, DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// One attention call. Offsets and strides count elements; each offset may
/// be a ring slot read per call ([`Offset::Slot`]).
pub struct MhaArgs<'a> {
    /// Query row i of segment s is row s*nq + i; its head h is columns [h*dh, (h+1)*dh).
    pub q: &'a Tensor,
    pub q_offset: Offset<'a>,
    pub q_stride: usize,
    /// Key row j of segment s is row s*nk + j.
    pub k: &'a Tensor,
    pub k_offset: Offset<'a>,
    pub k_stride: usize,
    pub v: &'a Tensor,
    pub v_offset: Offset<'a>,
    pub v_stride: usize,
    /// Optional key validity, u32 [segments*nk] (0 = masked: gets no probability).
    pub key_valid: Option<&'a Tensor>,
    pub segments: usize,
    pub nq: usize,
    pub nk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub scale: f32,
    /// Written at the queries' rows and heads only; a buffer of its own
    /// (not q's, k's, v's or the mask's).
    pub out: &'a Tensor,
    pub out_offset: Offset<'a>,
    pub out_stride: usize,
}

uniform! {
    pub(crate) struct Params {
        nq: u32,
        nk: u32,
        dh: u32,
        scale: f32,
        q_stride: u32,
        k_stride: u32,
        v_stride: u32,
        o_stride: u32,
        slices: u32,
        slice: u32,
        _pad: [u32; 2],
        q_off: SlotRef,
        k_off: SlotRef,
        v_off: SlotRef,
        o_off: SlotRef,
    }
}

const OP: &str = "mha";

// The shader's bounds (mha.wgsl): queries per workgroup 16 or 32, keys per
// tile a multiple of 16 up to 64, BR·BK ≤ 1024.
const BLOCK: usize = 16;
pub(crate) const MAX_ROWS: usize = 2 * BLOCK;
pub(crate) const MAX_KEYS: usize = 64;
pub(crate) const MAX_TILE: usize = 1024;
const DEFAULT_KEYS: usize = 64;
/// The lane version (`mha_lane.wgsl`): queries per workgroup (8 lanes × 8)
/// and the widest head it holds, in vec4s.
const LANE_ROWS: usize = 64;
const LANE_MAX_VEC4: usize = 8;
/// The widest head the lane version that walks the head a vec4 at a time
/// (`mha_lane_wide.wgsl`) takes, in vec4s: above `LANE_MAX_VEC4`, up to 256.
const LANE_WIDE_MAX_VEC4: usize = 64;
/// Lanes per workgroup at most (more head dim goes to d-slices).
const DEFAULT_LANES: usize = 256;

/// The tile sizes every call starts from: the defaults, or what the
/// sizes `D2VLA_KERNELS` forces ([`crate::KernelChoice`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MhaTiling {
    /// Queries per workgroup (16 or 32); `None`: 32 where keys are few, else 16.
    pub rows: Option<usize>,
    /// Keys per tile (a multiple of 16 up to 64).
    pub keys: usize,
    /// Lanes per workgroup at most.
    pub max_lanes: usize,
    /// Whether calls the one-softmax-per-lane versions run (vec4 layouts;
    /// head dims ≤ 256 with 8-lane subgroups, ≤ 32 without) take them: the
    /// default on CPU adapters; `mha=lane|tiled` in `D2VLA_KERNELS` chooses. Head dims
    /// ≤ 32 hold the head in registers (`mha_lane.wgsl`, the keys by
    /// broadcast in `mha_lane_sg.wgsl` or loaded by every lane in
    /// `mha_lane_free.wgsl`), wider ones walk it a vec4 at a time
    /// (`mha_lane_wide.wgsl`, subgroups only).
    pub lane: bool,
    /// The adapter has 8-lane subgroups (the lane versions use them).
    pub subgroups: bool,
}

impl MhaTiling {
    /// The rule (the lane versions on CPU adapters, the default tiles) with
    /// what `D2VLA_KERNELS` forces: `mha=lane|tiled`, `mha_rows=16|32`,
    /// `mha_keys=` (a multiple of 16 up to 64), `mha_lanes=` (a multiple of 8
    /// up to 1024).
    pub(crate) fn choose(
        gpu: &crate::Gpu,
        forced: impl Fn(&str) -> Option<String>,
    ) -> Result<Self> {
        let subgroups = gpu.subgroup_size() == Some(8);
        let lane = match forced("mha").as_deref() {
            None => gpu.is_software(),
            Some("tiled") => false,
            Some("lane") => true,
            Some(other) => {
                return Err(Error::version(
                    "mha",
                    format!("unknown version '{other}' (lane or tiled)"),
                ))
            }
        };
        Ok(MhaTiling {
            lane,
            subgroups,
            rows: forced_size(
                "mha_rows",
                forced("mha_rows"),
                |n| n == BLOCK || n == MAX_ROWS,
                "16 or 32",
            )?,
            keys: forced_size(
                "mha_keys",
                forced("mha_keys"),
                |n| n.is_multiple_of(BLOCK) && (BLOCK..=MAX_KEYS).contains(&n),
                "a multiple of 16 up to 64",
            )?
            .unwrap_or(DEFAULT_KEYS),
            max_lanes: forced_size(
                "mha_lanes",
                forced("mha_lanes"),
                |n| n.is_multiple_of(8) && (8..=1024).contains(&n),
                "a multiple of 8 up to 1024",
            )?
            .unwrap_or(DEFAULT_LANES),
        })
    }
}

/// Tile sizes of one call (the shader's overrides) and its d-slices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Tiles {
    vec4: bool,
    lanes: usize,
    rows: usize,
    keys: usize,
    slice: usize,
    slices: usize,
}

fn u32_of(v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(OP, format!("size {v} does not fit in u32")))
}

/// A tile size `D2VLA_KERNELS` forces (tests and tuning), checked.
fn forced_size(
    family: &str,
    value: Option<String>,
    ok: impl Fn(usize) -> bool,
    what: &str,
) -> Result<Option<usize>> {
    match value {
        None => Ok(None),
        Some(s) => match s.parse::<usize>() {
            Ok(n) if ok(n) => Ok(Some(n)),
            _ => Err(Error::version(family, format!("'{s}' is not {what}"))),
        },
    }
}

/// Checks that rows `0..rows` of a column slice lie inside an f32 tensor:
/// element `offset + r·stride + c` for `c < width`, at every offset a slot
/// offset can take.
fn check_slice(
    what: &str,
    t: &Tensor,
    offset: Offset<'_>,
    stride: usize,
    rows: usize,
    width: usize,
) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    let (_, row_len) = rows_and_len(t.shape());
    if t.row_words() != row_len {
        return Err(Error::Invalid {
            op: OP,
            detail: format!(
                "{what} {:?} has padded rows; mha reads dense storage",
                t.shape()
            ),
        });
    }
    if stride < width {
        return Err(Error::shape(
            OP,
            format!("{what} row stride {stride} is below heads × head_dim = {width}: rows would overlap"),
        ));
    }
    check_whole(OP, what, t, &[offset])?;
    let extent = (rows - 1)
        .checked_mul(stride)
        .and_then(|e| e.checked_add(width))
        .ok_or_else(|| {
            Error::shape(
                OP,
                format!("{what}: {rows} rows at stride {stride} overflow"),
            )
        })?;
    offset.check_fits(
        OP,
        &format!(
            "{what} ({rows} rows of {width}, stride {stride}, in {:?})",
            t.shape()
        ),
        extent,
        t.len(),
    )
}

impl MhaArgs<'_> {
    fn validate(&self) -> Result<()> {
        for (what, n) in [
            ("segments", self.segments),
            ("nq", self.nq),
            ("nk", self.nk),
            ("heads", self.heads),
            ("head_dim", self.head_dim),
        ] {
            if n == 0 {
                return Err(Error::shape(OP, format!("{what} must be at least 1")));
            }
        }
        if !self.scale.is_finite() {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("scale must be finite, got {}", self.scale),
            });
        }
        let width = self
            .heads
            .checked_mul(self.head_dim)
            .ok_or_else(|| Error::shape(OP, "heads × head_dim overflows"))?;
        let q_rows = self
            .segments
            .checked_mul(self.nq)
            .ok_or_else(|| Error::shape(OP, "segments × nq overflows"))?;
        let k_rows = self
            .segments
            .checked_mul(self.nk)
            .ok_or_else(|| Error::shape(OP, "segments × nk overflows"))?;
        check_slice("q", self.q, self.q_offset, self.q_stride, q_rows, width)?;
        check_slice("k", self.k, self.k_offset, self.k_stride, k_rows, width)?;
        check_slice("v", self.v, self.v_offset, self.v_stride, k_rows, width)?;
        check_slice(
            "out",
            self.out,
            self.out_offset,
            self.out_stride,
            q_rows,
            width,
        )?;
        if let Some(m) = self.key_valid {
            if m.dtype() != DType::U32 {
                return Err(Error::DType {
                    op: OP,
                    expected: "u32 key_valid".into(),
                    found: m.dtype().to_string(),
                });
            }
            if m.len() != k_rows {
                return Err(Error::shape(
                    OP,
                    format!(
                        "key_valid must hold segments × nk = {k_rows} values, got {:?}",
                        m.shape()
                    ),
                ));
            }
        }
        Ok(())
    }

    fn tiles(&self, tiling: &MhaTiling, max_lanes: usize) -> Result<Tiles> {
        let vec4 = self.head_dim.is_multiple_of(4)
            && [self.q_stride, self.k_stride, self.v_stride, self.out_stride]
                .iter()
                .all(|x| x.is_multiple_of(4))
            && [self.q_offset, self.k_offset, self.v_offset, self.out_offset]
                .iter()
                .all(|o| o.is_multiple_of(4));
        let units = if vec4 {
            self.head_dim / 4
        } else {
            self.head_dim
        };
        // Few keys (the editor's Dl: 32) leave a 16-query block with only
        // two score tasks; 32 queries give the lanes twice the work per load
        // of values (measured 10 % faster there).
        let rows = match tiling.rows {
            Some(r) => r,
            None if self.nk <= 32 && self.nq >= 64 => MAX_ROWS,
            None => BLOCK,
        };
        let keys = tiling.keys.min(MAX_TILE / rows);
        let max_lanes = tiling.max_lanes.min(max_lanes / 8 * 8).max(8);
        // A lane owns 16 queries × 4 head-dim units; the units of a head
        // beyond what the lanes hold go to further d-slices.
        let groups = rows / BLOCK;
        let quads = units.div_ceil(4);
        let (slice, lanes) = if groups * quads <= max_lanes {
            (units, (groups * quads).next_multiple_of(8))
        } else {
            (4 * (max_lanes / groups), max_lanes / groups * groups)
        };
        Ok(Tiles {
            vec4,
            lanes,
            rows,
            keys,
            slice,
            slices: units.div_ceil(slice),
        })
    }
}

/// The attention dispatch (see the module docs).
pub fn mha(k: &Kernels, a: &MhaArgs<'_>) -> Result<Dispatch> {
    a.validate()?;
    let gpu = k.gpu();
    let n = gpu.limits().max_storage_buffers_per_shader_stage;
    if n < 6 {
        return Err(Error::Invalid {
            op: OP,
            detail: format!("needs 6 storage buffers per shader stage, the device allows {n}"),
        });
    }
    let max_lanes = gpu.limits().max_compute_invocations_per_workgroup as usize;
    let t = a.tiles(&k.variants().mha, max_lanes)?;
    let (qb, kb, vb, ob) = (
        a.q.buffer("mha q")?,
        a.k.buffer("mha k")?,
        a.v.buffer("mha v")?,
        a.out.buffer("mha out")?,
    );
    let mb = match a.key_valid {
        Some(m) => Some(m.buffer("mha key_valid")?),
        None => None,
    };
    if [Some(qb), Some(kb), Some(vb), mb].contains(&Some(ob)) {
        return Err(Error::Invalid {
            op: OP,
            detail: "out shares a buffer with an input; it must be a tensor of its own".into(),
        });
    }
    let unit = if t.vec4 { 4 } else { 1 };
    let tiling = &k.variants().mha;
    let lane_ok = tiling.lane && t.vec4;
    let lane = lane_ok && a.head_dim <= 4 * LANE_MAX_VEC4;
    let wide = lane_ok && tiling.subgroups && !lane && a.head_dim <= 4 * LANE_WIDE_MAX_VEC4;
    // Both lane versions cover the whole head in one workgroup: no d-slices.
    let whole_head = lane || wide;
    let mut slots = SlotTable::default();
    let q_off = slots.encode(OP, "q offset", a.q_offset, unit)?;
    let k_off = slots.encode(OP, "k offset", a.k_offset, unit)?;
    let v_off = slots.encode(OP, "v offset", a.v_offset, unit)?;
    let o_off = slots.encode(OP, "out offset", a.out_offset, unit)?;
    let params = Params {
        nq: u32_of(a.nq)?,
        nk: u32_of(a.nk)?,
        dh: u32_of(a.head_dim / unit)?,
        scale: a.scale,
        q_stride: u32_of(a.q_stride / unit)?,
        k_stride: u32_of(a.k_stride / unit)?,
        v_stride: u32_of(a.v_stride / unit)?,
        o_stride: u32_of(a.out_stride / unit)?,
        slices: u32_of(if whole_head { 1 } else { t.slices })?,
        slice: u32_of(if whole_head { a.head_dim / 4 } else { t.slice })?,
        _pad: [0; 2],
        q_off,
        k_off,
        v_off,
        o_off,
    };
    let dummy = k.dummy.buffer("dummy")?;
    let (pipeline, grid) = version(k, a, &t, (lane, wide), &slots)?;
    dispatch(
        gpu,
        OP,
        pipeline,
        Some(&params),
        &[qb, kb, vb, mb.unwrap_or(dummy), ob, slots.buffer(dummy)?],
        grid,
    )
}

/// The version's pipeline and grid: the wide lane version, the lane
/// version (with or without subgroups), or the tiled one.
fn version(
    k: &Kernels,
    a: &MhaArgs<'_>,
    t: &Tiles,
    (lane, wide): (bool, bool),
    slots: &SlotTable<'_>,
) -> Result<(wgpu::ComputePipeline, [u32; 3])> {
    let tiling = &k.variants().mha;
    let lane_grid = || -> Result<[u32; 3]> {
        Ok([
            u32_of(a.nq.div_ceil(LANE_ROWS))?,
            u32_of(a.heads)?,
            u32_of(a.segments)?,
        ])
    };
    Ok(if wide {
        let constants = [
            ("HAS_MASK", a.key_valid.is_some() as u32 as f64),
            slots.constant(),
        ];
        (
            k.pipeline(&MHA_LANE_WIDE, "mha_lane_wide", &constants)?,
            lane_grid()?,
        )
    } else if lane {
        let constants = [
            ("DC", (a.head_dim / 4) as f64),
            ("HAS_MASK", a.key_valid.is_some() as u32 as f64),
            slots.constant(),
        ];
        let shader = if tiling.subgroups {
            &MHA_LANE
        } else {
            &MHA_LANE_FREE
        };
        (k.pipeline(shader, "mha_lane", &constants)?, lane_grid()?)
    } else {
        let shader = if t.vec4 { &MHA_V4 } else { &MHA };
        let constants = [
            ("WG", t.lanes as f64),
            ("BR", t.rows as f64),
            ("BK", t.keys as f64),
            ("HAS_MASK", a.key_valid.is_some() as u32 as f64),
            slots.constant(),
        ];
        let grid = [
            u32_of(a.nq.div_ceil(t.rows))?,
            u32_of(
                a.heads
                    .checked_mul(t.slices)
                    .ok_or_else(|| Error::shape(OP, "heads × slices overflows"))?,
            )?,
            u32_of(a.segments)?,
        ];
        (k.pipeline(shader, "mha", &constants)?, grid)
    })
}

/// FLOPs of one call: QKᵀ and PV, multiply and add counted apart.
pub fn flops(segments: usize, nq: usize, nk: usize, heads: usize, head_dim: usize) -> f64 {
    4.0 * segments as f64 * nq as f64 * nk as f64 * heads as f64 * head_dim as f64
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/mha/`), and the host constants
// generated into them.

const MHA_CONSTS: &[(&str, u32)] = &[
    ("MAX_BR", MAX_ROWS as u32),
    ("MAX_BK", MAX_KEYS as u32),
    ("MAX_TILE", MAX_TILE as u32),
];

pub const MHA: Shader = Shader {
    name: "mha",
    files: &[
        wgsl!("mha/mha_f32.wgsl"),
        wgsl!("mha/mha.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};

pub const MHA_V4: Shader = Shader {
    name: "mha_v4",
    files: &[
        wgsl!("mha/mha_vec4.wgsl"),
        wgsl!("mha/mha.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};

pub const MHA_LANE: Shader = Shader {
    name: "mha_lane",
    files: &[
        wgsl!("mha/mha_vec4.wgsl"),
        wgsl!("mha/mha.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("mha/mha_lane.wgsl"),
        wgsl!("mha/mha_lane_sg.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: MHA_CONSTS,
};

/// `MHA_LANE` without subgroups (every lane loads every key of a tile), for
/// CPU adapters that have none: head dims up to 32.
pub const MHA_LANE_FREE: Shader = Shader {
    name: "mha_lane_free",
    files: &[
        wgsl!("mha/mha_vec4.wgsl"),
        wgsl!("mha/mha.wgsl"),
        common::LANE_SOFTMAX,
        wgsl!("mha/mha_lane.wgsl"),
        wgsl!("mha/mha_lane_free.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: MHA_CONSTS,
};

/// `MHA_LANE` for head dims over 32 (up to 256): the head walked a vec4 at a
/// time, the outputs kept in `out`.
pub const MHA_LANE_WIDE: Shader = Shader {
    name: "mha_lane_wide",
    files: &[
        wgsl!("mha/mha_vec4.wgsl"),
        wgsl!("mha/mha.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        common::LANE_WIDE,
        wgsl!("mha/mha_lane_wide.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: MHA_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&MHA, &MHA_V4, &MHA_LANE, &MHA_LANE_FREE, &MHA_LANE_WIDE];
