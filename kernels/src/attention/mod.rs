//! Attention over a read view with compact-position RoPE (shaders
//! `attention_common.wgsl` + `attention.wgsl` / `attention_stats.wgsl`).
//!
//! The keys of a call are the read view's entries — `(ring slot, token)`
//! pairs into a ring buffer of raw, pre-RoPE keys and values, gathered by
//! index, never copied — followed by the call's own tokens, which are also
//! its queries. Entry `i` of the view has position `i`; own token `j` has
//! position `n_view + rank_j`, its rank among the valid own tokens. RoPE is
//! applied to keys and queries as they are read, from a cos/sin table
//! ([`rope_table`]) computed in f64. Visibility (SPEC §2): every query sees
//! every view entry; own tokens see each other, except that in the expert's
//! D²-VLA mode (`state_first`) own token 0, the state token, sees only itself.
//!
//! Five versions, chosen per adapter by [`AttentionVariant::for_gpu`] (and
//! `attention=sg|sg-split|sg-free|sg-lane|lane|portable` in `D2VLA_KERNELS` forces one,
//! [`crate::KernelChoice`]):
//! - `Subgroup` (`attention_sg.wgsl` + `attention_sg_main.wgsl` /
//!   `attention_sg_stats.wgsl`): adapters with 8-lane subgroups (lavapipe).
//!   16 query rows per workgroup, lane = key for the scores and invocation =
//!   output vec4 for P·V over all 64 keys of a tile, shared operands by
//!   `subgroupBroadcast`;
//! - `SubgroupSplit`: the same, except that the P·V goes in key groups of
//!   just enough subgroups to cover the head's vec4s (`PV_GROUP`, from the
//!   head dim: 1 subgroup at dh ≤ 32, 2 at 64, 8 at 256), summed once at the
//!   end through workgroup memory. At dh 16 the first version has 60 of 64
//!   invocations repeat a vec4 nobody reads; this one 4 of 8;
//! - `SubgroupFree` (`attention_sg_free.wgsl`, head dims ≤ 32; larger ones
//!   run `SubgroupSplit`): no barrier inside the key loop — each subgroup
//!   keeps an online softmax of its own over an eighth of the keys, its P·V
//!   fed from its own lanes by `subgroupBroadcast`, and the eight are merged
//!   once at the end;
//! - `SubgroupLane` (`attention_sg_lane.wgsl`, head dims ≤ 32;
//!   `attention_sg_lane_wide.wgsl` up to 256; larger ones run
//!   `SubgroupSplit`): one subgroup per workgroup, each lane a plain
//!   online softmax over 8 rows of its own; per tile of 8 keys each lane
//!   loads one key and the tile reaches every lane by `subgroupBroadcast`.
//!   No barrier, no workgroup memory, no cross-lane reduction; each loaded
//!   value feeds 64 rows. Up to dh 32 the rows' queries and outputs sit in
//!   registers; over it the head is walked a vec4 at a time over 32-key
//!   tiles, queries roped as they are read and outputs kept in `out` (see
//!   [`LANE_MAX_HEAD_DIM`]);
//!   its statistics pass likewise. The default on lavapipe;
//! - `Portable` (`attention.wgsl` / `attention_stats.wgsl`): everything else
//!   (GL, hardware). 8 query rows per workgroup, scores in workgroup memory.
//!
//! [`attention_stats`] adds, per key, the softmax probability it received
//! summed over heads and valid queries — the `ā` of SPEC §3 before the
//! division by heads × queries (× flow steps, when several calls accumulate).

use crate::dispatch::{dispatch, Dispatch};
use crate::error::{Error, Result};
use crate::shader::Shader;
use crate::slot::{check_whole, Offset, SlotRef, SlotTable};
use crate::tensor::{DType, Tensor};
use crate::Kernels;

/// Which shader version runs the attention and its statistics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionVariant {
    Subgroup,
    SubgroupSplit,
    SubgroupFree,
    SubgroupLane,
    /// `SubgroupLane` without subgroups (every lane loads every key of a
    /// tile, and for the statistics every row): CPU adapters without 8-lane
    /// subgroups (llvmpipe through GL), head dims up to
    /// [`LANE_MAX_HEAD_DIM`] (wider ones run the portable version).
    Lane,
    Portable,
}

/// Every version, oldest first (the portable one last).
pub const ATTENTION_VARIANTS: [AttentionVariant; 6] = [
    AttentionVariant::Subgroup,
    AttentionVariant::SubgroupSplit,
    AttentionVariant::SubgroupFree,
    AttentionVariant::SubgroupLane,
    AttentionVariant::Lane,
    AttentionVariant::Portable,
];

/// The largest head dim `SubgroupFree` runs itself (a subgroup's 8 lanes
/// cover its vec4s).
pub const FREE_MAX_HEAD_DIM: usize = 32;

/// The largest head dim `SubgroupLane` runs with the head vectors of its
/// rows in registers (`attention_lane_core.wgsl`, written for up to 8 vec4s
/// a half); wider heads run the wide layout. At dh 64 the wide layout (32-key
/// tiles) is about as fast and lavapipe compiles it 4× faster: `mid`'s
/// prefill attention 20.5–21.3 ms against 19.2–20.0 (with ā 31–37 ms
/// against 26–28), its pipelines built in 26–31 s against 110–114 s with
/// Mesa's shader cache off (alternating runs of `cargo bench --bench
/// attention -- sg-lane/mid/prefill/ratio0.7`). With the earlier 16-key
/// tiles the wide layout was half as fast there, and dh 64 stayed in
/// registers.
pub const LANE_MAX_HEAD_DIM: usize = 32;

/// The largest head dim `SubgroupLane` runs itself, those over
/// [`LANE_MAX_HEAD_DIM`] with `attention_sg_lane_wide.wgsl` and
/// `attention_sg_lane_wide_stats.wgsl` (the head walked a vec4 at a time,
/// outputs kept in `out`).
pub const LANE_WIDE_MAX_HEAD_DIM: usize = 256;

/// Whether `variant` runs a head dim with `attention_sg_lane_wide.wgsl`
/// (the version that can store its scores).
fn runs_lane_wide(variant: AttentionVariant, head_dim: usize) -> bool {
    variant == AttentionVariant::SubgroupLane
        && head_dim > LANE_MAX_HEAD_DIM
        && head_dim <= LANE_WIDE_MAX_HEAD_DIM
}

/// The lane module and entry for a head dim (at most
/// [`LANE_WIDE_MAX_HEAD_DIM`]).
fn lane_shader(head_dim: usize) -> (&'static Shader, &'static str) {
    if head_dim <= LANE_MAX_HEAD_DIM {
        (&ATTENTION_SG_LANE, "attention_sg_lane")
    } else {
        (&ATTENTION_SG_LANE_WIDE, "attention_sg_lane_wide")
    }
}

/// The lane statistics module and entry for a head dim (at most
/// [`LANE_WIDE_MAX_HEAD_DIM`]).
fn lane_stats_shader(head_dim: usize) -> (&'static Shader, &'static str) {
    if head_dim <= LANE_MAX_HEAD_DIM {
        (&ATTENTION_STATS_LANE, "attention_stats_lane")
    } else {
        (&ATTENTION_STATS_LANE_WIDE, "attention_stats_lane")
    }
}

/// Query rows per workgroup of the portable version (`BR` in the shader,
/// whose register blocks are written for 8).
pub(crate) const PORTABLE_ROWS: u32 = 8;
/// Query rows per workgroup of the subgroup version (`SR`: two groups of 8).
pub(crate) const SUBGROUP_ROWS: u32 = 16;
/// Query rows per workgroup of `SubgroupLane` (one subgroup, 8 rows a lane).
pub(crate) const LANE_ROWS: u32 = 64;
/// Keys per tile, one per invocation (`BK`, `SK`); the statistics dispatch
/// has a workgroup per tile.
pub(crate) const KEY_TILE: u32 = 64;

impl AttentionVariant {
    /// The subgroup version where subgroups are exactly 8 lanes on a CPU
    /// adapter (lavapipe: ~100× faster there, see `attention_sg.wgsl`), its
    /// twin without subgroups on other CPU adapters (llvmpipe through GL),
    /// the portable one on hardware.
    pub fn for_gpu(gpu: &crate::Gpu) -> Self {
        match (gpu.is_software(), gpu.subgroup_size() == Some(8)) {
            (true, true) => AttentionVariant::SubgroupLane,
            (true, false) => AttentionVariant::Lane,
            (false, _) => AttentionVariant::Portable,
        }
    }

    /// [`AttentionVariant::for_gpu`], unless `attention=` in `D2VLA_KERNELS`
    /// (`sg`, …, `portable`) names one.
    pub(crate) fn choose(gpu: &crate::Gpu, forced: Option<&str>) -> Result<Self> {
        match forced {
            Some(name) => {
                let v = Self::from_name(name).ok_or_else(|| {
                    Error::version(
                        "attention",
                        format!(
                            "unknown version '{name}' (sg, sg-split, sg-free, sg-lane, lane or portable)"
                        ),
                    )
                })?;
                v.check(gpu)?;
                Ok(v)
            }
            None => Ok(Self::for_gpu(gpu)),
        }
    }

    /// The name `attention=` takes in `D2VLA_KERNELS`.
    pub fn name(self) -> &'static str {
        match self {
            AttentionVariant::Subgroup => "sg",
            AttentionVariant::SubgroupSplit => "sg-split",
            AttentionVariant::SubgroupFree => "sg-free",
            AttentionVariant::SubgroupLane => "sg-lane",
            AttentionVariant::Lane => "lane",
            AttentionVariant::Portable => "portable",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        ATTENTION_VARIANTS.into_iter().find(|v| v.name() == name)
    }

    /// Whether the adapter can run this version.
    pub fn check(self, gpu: &crate::Gpu) -> Result<()> {
        let portable = matches!(self, AttentionVariant::Portable | AttentionVariant::Lane);
        if !portable && gpu.subgroup_size() != Some(8) {
            return Err(Error::Invalid {
                op: "attention version",
                detail: format!(
                    "the subgroup attention ({}) needs subgroups of exactly 8 lanes",
                    self.name()
                ),
            });
        }
        Ok(())
    }
}

/// Subgroups per key group of the split P·V: the fewest (1, 2, 4 or 8)
/// whose 8 lanes each cover the head's `dh / 4` vec4s.
pub fn pv_group(head_dim: usize) -> u32 {
    let chunks = head_dim.div_ceil(4);
    match chunks.div_ceil(8) {
        0 | 1 => 1,
        2 => 2,
        3 | 4 => 4,
        _ => 8,
    }
}

/// Marks an invalid own token in `own_rank`.
pub const INVALID: u32 = u32::MAX;

/// The RoPE table: for each position, `dh/2` cosines then `dh/2` sines of
/// `pos · θ^(−2i/dh)`, computed in f64 and rounded once.
pub fn rope_table(theta: f64, dh: usize, rows: usize) -> Vec<f32> {
    let half = dh / 2;
    let mut out = Vec::with_capacity(rows * dh);
    for pos in 0..rows {
        let angles: Vec<f64> = (0..half)
            .map(|i| pos as f64 * theta.powf(-2.0 * i as f64 / dh as f64))
            .collect();
        out.extend(angles.iter().map(|a| a.cos() as f32));
        out.extend(angles.iter().map(|a| a.sin() as f32));
    }
    out
}

/// Ranks of the valid own tokens (`INVALID` where invalid), as `own_rank` wants them.
pub fn own_ranks(valid: &[bool]) -> Vec<u32> {
    let mut next = 0;
    valid
        .iter()
        .map(|&v| {
            if v {
                next += 1;
                next - 1
            } else {
                INVALID
            }
        })
        .collect()
}

/// Where the ring buffer's keys and values are, in elements.
#[derive(Clone, Copy, Debug)]
pub struct RingLayout {
    /// Stored blocks (ring slots).
    pub slots: usize,
    /// Positions per block (`P`).
    pub positions: usize,
    /// First element of K `[slots, P, nkv, dh]` in the ring tensor.
    pub k_offset: usize,
    /// First element of V, same layout.
    pub v_offset: usize,
}

/// Everything one attention call reads and writes.
pub struct AttentionArgs<'a> {
    /// Queries `[nq, nh, dh]`, pre-RoPE.
    pub q: &'a Tensor,
    /// The ring buffer holding this layer's raw K and V (f32).
    pub ring: &'a Tensor,
    pub ring_layout: RingLayout,
    /// The call's own K and V, `[nq, nkv, dh]` each, at these element
    /// offsets (multiples of 4), fixed or a ring slot read per call
    /// ([`Offset::Slot`]: the prefill's own block is the slot it writes).
    pub own: &'a Tensor,
    pub own_k_offset: Offset<'a>,
    pub own_v_offset: Offset<'a>,
    /// The read view: u32 pairs `(slot, token)`, and its length at `view_len[0]`.
    pub view: &'a Tensor,
    pub view_len: &'a Tensor,
    /// The most entries the view can hold (positions are sized for it).
    pub view_capacity: usize,
    /// `own_rank[j]`: rank of own token j among the valid ones, or [`INVALID`].
    pub own_rank: &'a Tensor,
    /// [`rope_table`] rows `[rows, dh]`.
    pub rope: &'a Tensor,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// Expert in D²-VLA mode: own token 0 is the state token.
    pub state_first: bool,
    /// Output `[nq, nh, dh]`.
    pub out: &'a Tensor,
    /// Log-sum-exp per (query, head) `[nq, nh]`: written here, read by the stats pass.
    pub lse: &'a Tensor,
    /// Where the attention stores its scores for the statistics pass to
    /// read instead of computing them again: f32, at least
    /// [`ScoreLayout::len`] values of [`score_layout`] (which says whether
    /// this version and size store them at all). `None`: the statistics
    /// compute the scores again.
    pub scores: Option<&'a Tensor>,
}

/// How the attention stores its scores for the statistics pass
/// ([`AttentionArgs::scores`]): `cols` columns (view entry `i` at column
/// `i`, own token `j` at `own_col + j`) of `rows` f32s each, column-major,
/// the row of query `q` and head `h` at its lse's index `q·nh + h`; then
/// one more column, the rows' lse.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScoreLayout {
    pub rows: usize,
    pub cols: usize,
    pub own_col: usize,
}

impl ScoreLayout {
    /// f32 values the scores take.
    pub fn len(&self) -> usize {
        (self.cols + 1) * self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Where the attention of `nq` queries over a view of up to
/// `view_capacity` entries stores its scores, or `None` where this version
/// and size compute them again in the statistics pass: only `SubgroupLane`
/// over [`LANE_MAX_HEAD_DIM`] stores them (at dh 64 and 256 a score costs
/// 128–512 multiply-adds to compute again and 8 bytes to store and read
/// back), and only while they fit one storage binding.
pub fn score_layout(
    k: &Kernels,
    nq: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    view_capacity: usize,
) -> Option<ScoreLayout> {
    let lane_wide = k.variants().stored_scores && runs_lane_wide(k.variants().attention, head_dim);
    if !lane_wide || kv_heads == 0 || !heads.is_multiple_of(kv_heads) || nq == 0 {
        return None;
    }
    // Columns padded to the 32-key tiles the attention writes whole (and
    // the 4 columns a statistics invocation reads), rows to the vec4s it
    // reads.
    let own_col = view_capacity.checked_next_multiple_of(32)?;
    let layout = ScoreLayout {
        rows: nq.checked_mul(heads)?.checked_next_multiple_of(4)?,
        cols: own_col.checked_add(nq.checked_next_multiple_of(32)?)?,
        own_col,
    };
    let bytes = layout.len().checked_mul(4)? as u64;
    let fits = bytes <= k.gpu().max_binding_size()
        && u32::try_from(layout.len()).is_ok()
        && k.gpu().limits().max_storage_buffers_per_shader_stage >= 11;
    fits.then_some(layout)
}

/// `attention_stats=` in `D2VLA_KERNELS`: `stored` (the default) or `recompute`.
pub(crate) fn stored_scores(name: Option<&str>) -> Result<bool> {
    match name {
        None | Some("stored") => Ok(true),
        Some("recompute") => Ok(false),
        Some(other) => Err(Error::version(
            "attention_stats",
            format!("unknown version '{other}' (stored or recompute)"),
        )),
    }
}

uniform! {
    pub(crate) struct StoredParams {
        rows: u32,
        cols: u32,
        own_col: u32,
        nq: u32,
        nh: u32,
        a_off: u32,
        own_a_off: u32,
        _pad0: u32,
    }
}

uniform! {
    pub(crate) struct Params {
        nq: u32,
        nh: u32,
        nkv: u32,
        dh: u32,
        ring_p: u32,
        k_off: u32,
        v_off: u32,
        rope_rows: u32,
        state_first: u32,
        a_off: u32,
        own_a_off: u32,
        view_tiles: u32,
        own_k_off: SlotRef,
        own_v_off: SlotRef,
        s_rows: u32,
        s_own: u32,
        s_lse: u32,
        _s_pad: u32,
    }
}

fn u32_of(v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape("attention", format!("size {v} does not fit in u32")))
}

fn check_f32(what: &str, t: &Tensor, min_len: usize) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(Error::DType {
            op: "attention",
            expected: format!("f32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    if t.len() < min_len {
        return Err(Error::shape(
            "attention",
            format!("{what} holds {} values, needs at least {min_len}", t.len()),
        ));
    }
    Ok(())
}

pub mod backward;
mod plan;

/// The attention dispatch: `out` and `lse` from the view and own tokens.
pub fn attention(k: &Kernels, a: &AttentionArgs<'_>) -> Result<Dispatch> {
    let (mut params, slots) = a.validate()?;
    check_storage(k)?;
    let stored = a.stored(k)?;
    if let Some((layout, _)) = stored {
        params.s_rows = u32_of(layout.rows)?;
        params.s_own = u32_of(layout.own_col)?;
        params.s_lse = u32_of(layout.cols * layout.rows)?;
    }
    let variant = k.variants().attention;
    let constants = [slots.constant()];
    let pv = |group: u32| [slots.constant(), ("PV_GROUP", group as f64)];
    let (pipeline, rows_per_wg) = match variant {
        AttentionVariant::Subgroup => (
            k.pipeline(&ATTENTION_SG, "attention_sg", &pv(8))?,
            SUBGROUP_ROWS,
        ),
        AttentionVariant::SubgroupFree if a.head_dim <= FREE_MAX_HEAD_DIM => (
            k.pipeline(&ATTENTION_SG_FREE, "attention_sg_free", &constants)?,
            SUBGROUP_ROWS,
        ),
        AttentionVariant::SubgroupLane if a.head_dim <= LANE_WIDE_MAX_HEAD_DIM => {
            let (shader, entry) = lane_shader(a.head_dim);
            (
                k.pipeline(
                    shader,
                    entry,
                    &[slots.constant(), ("HC", (a.head_dim / 8) as f64)],
                )?,
                LANE_ROWS,
            )
        }
        AttentionVariant::SubgroupSplit
        | AttentionVariant::SubgroupFree
        | AttentionVariant::SubgroupLane => (
            k.pipeline(&ATTENTION_SG, "attention_sg", &pv(pv_group(a.head_dim)))?,
            SUBGROUP_ROWS,
        ),
        AttentionVariant::Lane if a.head_dim <= LANE_MAX_HEAD_DIM => (
            k.pipeline(
                &ATTENTION_LANE,
                "attention_lane",
                &[slots.constant(), ("HC", (a.head_dim / 8) as f64)],
            )?,
            LANE_ROWS,
        ),
        AttentionVariant::Lane | AttentionVariant::Portable => (
            k.pipeline(&ATTENTION, "attention", &constants)?,
            PORTABLE_ROWS,
        ),
    };
    let slot_buf = slots.buffer(k.dummy.buffer("dummy")?)?;
    let rows = a.nq() * (a.heads / a.kv_heads);
    let mut buffers = a.bindings(a.out.buffer("attention out")?, slot_buf)?;
    // The wide lane version's binding 11: the scores, or the dummy when it
    // stores none.
    if runs_lane_wide(variant, a.head_dim) {
        buffers.push(match stored {
            Some((_, t)) => t.buffer("attention scores")?,
            None => k.dummy_out.buffer("dummy output")?,
        });
    }
    dispatch(
        k.gpu(),
        "attention",
        pipeline,
        Some(&params),
        &buffers,
        [
            u32_of(rows.div_ceil(rows_per_wg as usize))?,
            u32_of(a.kv_heads)?,
            1,
        ],
    )
}

/// The statistics dispatch (run after [`attention`], which writes `lse`):
/// `a_sum[a_offset + i] += Σ_{valid q, heads} p(q, view entry i)` and
/// `a_sum[a_offset + view_capacity + j] += Σ p(q, own token j)`: the own
/// tokens' columns sit after the view's capacity, where they stay whatever
/// the view's length (the score EMA of the prefill's block reads them there).
pub fn attention_stats(
    k: &Kernels,
    a: &AttentionArgs<'_>,
    a_sum: &Tensor,
    a_offset: usize,
) -> Result<Dispatch> {
    let (mut params, slots) = a.validate()?;
    check_storage(k)?;
    let keys = a.view_capacity + a.nq();
    check_f32("a_sum", a_sum, a_offset + keys)?;
    if let Some((layout, scores)) = a.stored(k)? {
        return stats_stored(k, a, layout, scores, a_sum, a_offset);
    }
    let constants = [slots.constant()];
    let slot_buf = slots.buffer(k.dummy.buffer("dummy")?)?;
    params.a_off = u32_of(a_offset)?;
    params.own_a_off = u32_of(a_offset + a.view_capacity)?;
    let tile = KEY_TILE as usize;
    let (pipeline, workgroups) = match k.variants().attention {
        AttentionVariant::SubgroupLane if a.head_dim <= LANE_WIDE_MAX_HEAD_DIM => {
            // As below: view tiles, then own-token tiles, 64 keys each.
            let view_tiles = a.view_capacity.div_ceil(tile);
            params.view_tiles = u32_of(view_tiles)?;
            let (shader, entry) = lane_stats_shader(a.head_dim);
            (
                k.pipeline(
                    shader,
                    entry,
                    &[slots.constant(), ("HC", (a.head_dim / 8) as f64)],
                )?,
                view_tiles + a.nq().div_ceil(tile),
            )
        }
        AttentionVariant::Subgroup
        | AttentionVariant::SubgroupSplit
        | AttentionVariant::SubgroupFree
        | AttentionVariant::SubgroupLane => {
            // View tiles (enough for the capacity; those past the view's
            // length return at once), then own-token tiles.
            let view_tiles = a.view_capacity.div_ceil(tile);
            params.view_tiles = u32_of(view_tiles)?;
            (
                k.pipeline(&ATTENTION_STATS_SG, "attention_stats_sg", &constants)?,
                view_tiles + a.nq().div_ceil(tile),
            )
        }
        AttentionVariant::Lane if a.head_dim <= LANE_MAX_HEAD_DIM => {
            // As the subgroup lane version: view tiles, then own-token tiles.
            let view_tiles = a.view_capacity.div_ceil(tile);
            params.view_tiles = u32_of(view_tiles)?;
            (
                k.pipeline(
                    &ATTENTION_STATS_LANE_FREE,
                    "attention_stats_lane",
                    &[slots.constant(), ("HC", (a.head_dim / 8) as f64)],
                )?,
                view_tiles + a.nq().div_ceil(tile),
            )
        }
        AttentionVariant::Lane | AttentionVariant::Portable => (
            k.pipeline(&ATTENTION_STATS, "attention_stats", &constants)?,
            keys.div_ceil(tile),
        ),
    };
    dispatch(
        k.gpu(),
        "attention_stats",
        pipeline,
        Some(&params),
        &a.bindings(a_sum.buffer("attention a_sum")?, slot_buf)?,
        [u32_of(workgroups)?, 1, 1],
    )
}

/// The statistics pass over the scores the attention stored.
fn stats_stored(
    k: &Kernels,
    a: &AttentionArgs<'_>,
    layout: ScoreLayout,
    scores: &Tensor,
    a_sum: &Tensor,
    a_offset: usize,
) -> Result<Dispatch> {
    let params = StoredParams {
        rows: u32_of(layout.rows)?,
        cols: u32_of(layout.cols)?,
        own_col: u32_of(layout.own_col)?,
        nq: u32_of(a.nq())?,
        nh: u32_of(a.heads)?,
        a_off: u32_of(a_offset)?,
        own_a_off: u32_of(a_offset + a.view_capacity)?,
        _pad0: 0,
    };
    let pipeline = k.pipeline(&ATTENTION_STATS_STORED, "attention_stats_stored", &[])?;
    dispatch(
        k.gpu(),
        "attention_stats",
        pipeline,
        Some(&params),
        &[
            a.view_len.buffer("attention view length")?,
            scores.buffer("attention scores")?,
            a_sum.buffer("attention a_sum")?,
        ],
        [u32_of(layout.cols.div_ceil(STORED_COLS))?, 1, 1],
    )
}

/// Columns per workgroup of the stored statistics (64 invocations of 4).
const STORED_COLS: usize = 256;

fn check_storage(k: &Kernels) -> Result<()> {
    let n = k.gpu().limits().max_storage_buffers_per_shader_stage;
    if n < 10 {
        return Err(Error::Invalid {
            op: "attention",
            detail: format!("needs 10 storage buffers per shader stage, the device allows {n}"),
        });
    }
    Ok(())
}

/// FLOPs of one attention call (QKᵀ and PV, multiply and add counted apart),
/// over `keys` keys.
pub fn flops(nq: usize, nh: usize, dh: usize, keys: usize) -> f64 {
    4.0 * nq as f64 * nh as f64 * dh as f64 * keys as f64
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

mod shaders;
pub use shaders::*;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_source_defaults_to_stored_and_names_a_bad_value() {
        assert!(stored_scores(None).unwrap());
        assert!(stored_scores(Some("stored")).unwrap());
        assert!(!stored_scores(Some("recompute")).unwrap());
        let e = stored_scores(Some("cached")).unwrap_err();
        assert!(e.to_string().contains("attention_stats"), "{e}");
        assert!(e.to_string().contains("cached"), "{e}");
    }
}
