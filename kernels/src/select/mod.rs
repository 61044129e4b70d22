//! Per-camera top-k read views (SPEC §4; shader `select.wgsl`).
//!
//! A consumer `g` reads its source memory through a *read view*: an ordered
//! list of (ring slot, position) entries. For every historical block the
//! visual slots of camera `c` are cut to its quota `κ_c` by the consumer's
//! scores `u[i] = max_l h[g][block][l][i]`; instruction slots are always kept;
//! the current block, when the consumer has one (`s`, `f`), follows complete.
//!
//! The quotas are plain Rust, computed once per configuration
//! ([`camera_quotas`], SPEC §4 steps 1–2); the ranking and the list itself
//! are built on the GPU by [`select`], so a recorded pass never reads back.
//!
//! # Buffers
//!
//! - `scores` f32 `[R, L, P]`: the consumer's `h`, by ring slot, layer, position.
//! - `validity` u32 `[R, P]`: 1 valid, 0 invalid, by ring slot and position.
//! - `blocks` u32 `[2 + max_history]` ([`ViewSpec::blocks_words`]): word 0 the
//!   number of historical blocks `n`, word 1 the call's current block's
//!   ring slot (or [`NONE`]; appended to the view only when the spec says
//!   [`ViewSpec::current`], but recorded for every consumer so the score
//!   kernels can read it — consumer `p` updates and zeroes the current
//!   block's scores without viewing it), words `2 .. 2 + n` the historical
//!   ring slots, oldest first. The host rewrites it each call; the dispatch
//!   stays the same.
//! - `entries` u32 `[capacity, 2]`, capacity ≥ [`ViewSpec::max_len`]: the
//!   view, **entry `i` = words `2i, 2i+1` = (ring slot, position in the
//!   block `0..P`)**, in view order, so entry `i` has compact position `i`
//!   (SPEC §2). Words past the count hold [`NONE`]. WGSL reads it as
//!   `array<vec2<u32>>`.
//! - `count` u32 `[1]`: the view's length.
//!
//! [`ViewBuffers`] allocates `blocks`, `entries` and `count` for a spec;
//! [`read_view`] downloads a view (tests, traces).
//!
//! # Versions
//!
//! 1. (`select_view`) one workgroup builds the whole view: segment after
//!    segment, lanes load keys into workgroup memory, rank by counting
//!    (O(T²) per camera; skipped where `κ_c = T`) and place kept slots with
//!    one workgroup prefix sum per segment. No subgroups, no f16.

use crate::dispatch::{dispatch, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// The word for "no slot" in `blocks` (no current block) and in `entries`
/// past the count (`-1` as i32, the trace format's padding).
pub const NONE: u32 = u32::MAX;
/// Most visual tokens per camera the kernel ranks (its workgroup key array).
pub const MAX_TOKENS: usize = 1024;
/// Most cameras (the quotas travel in the uniform block).
pub const MAX_CAMERAS: usize = 16;

/// The physical layout of one observation block: `C` cameras of `T` visual
/// tokens, then `S` instruction slots (`P = C·T + S` positions).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockShape {
    pub cameras: usize,
    pub tokens: usize,
    pub instruction_slots: usize,
}

impl BlockShape {
    /// `C·T`: the slots the budget is about.
    pub fn visual(&self) -> usize {
        self.cameras * self.tokens
    }
    /// `P = C·T + S`.
    pub fn positions(&self) -> usize {
        self.visual() + self.instruction_slots
    }
}

/// A consumer's selection setting: a ratio of the allocated visual slots, or
/// an explicit token budget that overrides it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Budget {
    pub ratio: f64,
    pub tokens: Option<usize>,
}

impl Budget {
    /// `ratio` of the visual slots, no explicit budget.
    pub fn ratio(ratio: f64) -> Self {
        Budget {
            ratio,
            tokens: None,
        }
    }
    /// The uncompressed read (ratio 1.0).
    pub fn full() -> Self {
        Budget::ratio(1.0)
    }
    /// An explicit budget of `tokens` visual slots per block.
    pub fn tokens(tokens: usize) -> Self {
        Budget {
            ratio: 1.0,
            tokens: Some(tokens),
        }
    }
}

fn check_shape(op: &'static str, shape: &BlockShape) -> Result<()> {
    if shape.cameras == 0 || shape.cameras > MAX_CAMERAS {
        return Err(Error::shape(
            op,
            format!("cameras must be 1..={MAX_CAMERAS}, got {}", shape.cameras),
        ));
    }
    if shape.tokens == 0 || shape.tokens > MAX_TOKENS {
        return Err(Error::shape(
            op,
            format!(
                "tokens per camera must be 1..={MAX_TOKENS}, got {}",
                shape.tokens
            ),
        ));
    }
    Ok(())
}

/// The block budget `κ` (SPEC §4 step 1): the explicit budget if set, else
/// `ceil(ratio·C·T − 1e-9)` in f64 (so 0.2 × 75 is 15, not 16).
pub fn block_budget(shape: &BlockShape, budget: Budget) -> Result<usize> {
    const OP: &str = "block budget";
    check_shape(OP, shape)?;
    if let Some(t) = budget.tokens {
        return Ok(t);
    }
    if !(budget.ratio.is_finite() && (0.0..=1.0).contains(&budget.ratio)) {
        return Err(Error::Invalid {
            op: OP,
            detail: format!("ratio must be in [0, 1], got {}", budget.ratio),
        });
    }
    Ok((budget.ratio * shape.visual() as f64 - 1e-9)
        .ceil()
        .max(0.0) as usize)
}

/// The camera quotas `κ_c` (SPEC §4 steps 1–2). With `κ ≥ 4C` each camera
/// gets 4 and the rest `κ − 4C` is split in proportion to the allocated slots
/// `n_c` (`floor(R·n_c/Σn)`, the leftover one each to cameras in index
/// order); with `κ < 4C` tokens go out one at a time, round-robin from camera
/// 0. Each quota is then capped at `n_c` (what the cap removes is dropped).
/// Every camera is allocated `T` slots, masked ones included: a masked
/// camera keeps its quota and selects nothing.
pub fn camera_quotas(shape: &BlockShape, budget: Budget) -> Result<Vec<usize>> {
    let kappa = block_budget(shape, budget)? as u128;
    let c = shape.cameras as u128;
    let allocated = vec![shape.tokens as u128; shape.cameras];
    let total: u128 = allocated.iter().sum();
    let mut quotas: Vec<u128> = if kappa >= 4 * c {
        let rest = kappa - 4 * c;
        let mut q: Vec<u128> = allocated.iter().map(|&n| 4 + rest * n / total).collect();
        let mut leftover = kappa - q.iter().sum::<u128>();
        for qc in q.iter_mut() {
            if leftover == 0 {
                break;
            }
            *qc += 1;
            leftover -= 1;
        }
        q
    } else {
        (0..c)
            .map(|i| kappa / c + u128::from(i < kappa % c))
            .collect()
    };
    for (q, &n) in quotas.iter_mut().zip(&allocated) {
        *q = (*q).min(n);
    }
    Ok(quotas.into_iter().map(|q| q as usize).collect())
}

/// The longest view `history` historical blocks (and the current block, if
/// `current`) can make: each historical block at most `Σ κ_c + S` entries,
/// the current block at most `P`.
pub fn max_len(shape: &BlockShape, quotas: &[usize], history: usize, current: bool) -> usize {
    let per_block =
        quotas.iter().map(|&q| q.min(shape.tokens)).sum::<usize>() + shape.instruction_slots;
    history * per_block + if current { shape.positions() } else { 0 }
}

/// Everything one consumer's views are built from, fixed per configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewSpec {
    block: BlockShape,
    layers: usize,
    ring: usize,
    max_history: usize,
    current: bool,
    quotas: Vec<usize>,
}

impl ViewSpec {
    /// A view over a source memory of `ring` slots whose scores have
    /// `layers` layers; views hold at most `max_history` historical blocks
    /// and, when `current`, end with the current block (consumers `s`, `f`).
    pub fn new(
        block: BlockShape,
        layers: usize,
        ring: usize,
        max_history: usize,
        current: bool,
        budget: Budget,
    ) -> Result<Self> {
        const OP: &str = "view spec";
        let quotas = camera_quotas(&block, budget)?;
        if layers == 0 || ring == 0 {
            return Err(Error::shape(
                OP,
                format!("layers ({layers}) and ring slots ({ring}) must be at least 1"),
            ));
        }
        if max_history > ring {
            return Err(Error::shape(
                OP,
                format!("max_history {max_history} exceeds the {ring} ring slots"),
            ));
        }
        let spec = ViewSpec {
            block,
            layers,
            ring,
            max_history,
            current,
            quotas,
        };
        let words = ring
            .checked_mul(layers)
            .and_then(|n| n.checked_mul(block.positions()))
            .filter(|&n| u32::try_from(n).is_ok() && u32::try_from(spec.max_len()).is_ok());
        if words.is_none() {
            return Err(Error::shape(
                OP,
                format!(
                    "[{ring}, {layers}, {}] scores do not fit u32 indexing",
                    block.positions()
                ),
            ));
        }
        Ok(spec)
    }

    pub fn block(&self) -> BlockShape {
        self.block
    }
    pub fn layers(&self) -> usize {
        self.layers
    }
    pub fn ring(&self) -> usize {
        self.ring
    }
    pub fn max_history(&self) -> usize {
        self.max_history
    }
    pub fn current(&self) -> bool {
        self.current
    }
    /// `κ_c` per camera.
    pub fn quotas(&self) -> &[usize] {
        &self.quotas
    }
    /// The longest view this spec makes: what `entries` must hold.
    pub fn max_len(&self) -> usize {
        max_len(&self.block, &self.quotas, self.max_history, self.current)
    }
    /// Words of the `blocks` buffer.
    pub fn blocks_len(&self) -> usize {
        2 + self.max_history
    }

    /// The `blocks` buffer for one call: `history` ring slots oldest first,
    /// and the current block's slot (viewed only when [`Self::current`]).
    /// Slots must be distinct and `< R`.
    pub fn blocks_words(&self, history: &[usize], current: Option<usize>) -> Result<Vec<u32>> {
        const OP: &str = "view blocks";
        if history.len() > self.max_history {
            return Err(Error::shape(
                OP,
                format!(
                    "{} historical blocks, the spec allows {}",
                    history.len(),
                    self.max_history
                ),
            ));
        }
        let all: Vec<usize> = history.iter().copied().chain(current).collect();
        for (i, &s) in all.iter().enumerate() {
            if s >= self.ring {
                return Err(Error::shape(
                    OP,
                    format!("ring slot {s} out of 0..{}", self.ring),
                ));
            }
            if all[..i].contains(&s) {
                return Err(Error::Invalid {
                    op: OP,
                    detail: format!("ring slot {s} appears twice"),
                });
            }
        }
        let mut words = vec![NONE; self.blocks_len()];
        words[0] = history.len() as u32;
        words[1] = current.map_or(NONE, |s| s as u32);
        for (w, &s) in words[2..].iter_mut().zip(history) {
            *w = s as u32;
        }
        Ok(words)
    }
}

/// One view entry: a ring slot and a position `0..P` in its block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ViewEntry {
    pub slot: u32,
    pub position: u32,
}

/// The three buffers a view is built in, sized for one spec.
pub struct ViewBuffers {
    /// u32 `[2 + max_history]`, see the module docs.
    pub blocks: Tensor,
    /// u32 `[max_len, 2]`.
    pub entries: Tensor,
    /// u32 `[1]`.
    pub count: Tensor,
}

impl ViewBuffers {
    pub fn new(gpu: &Gpu, spec: &ViewSpec) -> Result<Self> {
        Ok(ViewBuffers {
            blocks: Tensor::from_u32(gpu, &[spec.blocks_len()], &spec.blocks_words(&[], None)?)?,
            entries: Tensor::zeros(gpu, &[spec.max_len(), 2], DType::U32)?,
            count: Tensor::zeros(gpu, &[1], DType::U32)?,
        })
    }

    /// Writes which blocks the next [`select`] reads.
    pub fn set_blocks(
        &self,
        gpu: &Gpu,
        spec: &ViewSpec,
        history: &[usize],
        current: Option<usize>,
    ) -> Result<()> {
        self.blocks
            .write_u32(gpu, &spec.blocks_words(history, current)?)
    }

    /// Downloads the view.
    pub fn read(&self, gpu: &Gpu) -> Result<Vec<ViewEntry>> {
        read_view(gpu, &self.entries, &self.count)
    }
}

/// Downloads a view the GPU built: the first `count` entries.
pub fn read_view(gpu: &Gpu, entries: &Tensor, count: &Tensor) -> Result<Vec<ViewEntry>> {
    let n = *count
        .to_vec_u32(gpu)?
        .first()
        .ok_or_else(|| Error::shape("read_view", "count is empty"))? as usize;
    let words = entries.to_vec_u32(gpu)?;
    if 2 * n > words.len() {
        return Err(Error::shape(
            "read_view",
            format!("count {n} exceeds the {} entries held", words.len() / 2),
        ));
    }
    Ok(words[..2 * n]
        .chunks(2)
        .map(|e| ViewEntry {
            slot: e[0],
            position: e[1],
        })
        .collect())
}

uniform! {
    pub(crate) struct Params {
        cameras: u32,
        tokens: u32,
        positions: u32,
        layers: u32,
        ring: u32,
        max_hist: u32,
        current: u32,
        capacity: u32,
        quota: [u32; MAX_CAMERAS],
    }
}

/// Lanes of the one workgroup: few on CPU adapters (fewer scan steps and
/// barriers), more on hardware. `select_lanes=` in `D2VLA_KERNELS` (32, 64, 128 or 256)
/// overrides the choice, so the hardware configuration can be tested on a
/// CPU adapter (read once, by [`crate::KernelChoice`]). (At least 32: a lane
/// holds at most [`LANE_POSITIONS`] of a camera's [`MAX_TOKENS`] slots; at
/// most [`MAX_LANES`]: the scan array.)
pub(crate) fn workgroup_size(gpu: &Gpu, forced: Option<&str>) -> Result<u32> {
    if let Some(v) = forced {
        let max = gpu
            .limits()
            .max_compute_invocations_per_workgroup
            .min(MAX_LANES);
        return match v.parse::<u32>() {
            Ok(n)
                if n.is_power_of_two()
                    && (MAX_TOKENS as u32 / LANE_POSITIONS..=max).contains(&n) =>
            {
                Ok(n)
            }
            _ => Err(Error::version(
                "select_lanes",
                format!("'{v}' is not a power of two in 32..={max}"),
            )),
        };
    }
    Ok(if gpu.is_software() { 64 } else { 256 })
}

/// The most lanes of the select workgroup (`MAX_WG` in the shader: its scan array).
pub(crate) const MAX_LANES: u32 = 256;
/// Positions one lane holds per chunk (`LANE_MAX`: bits of a u32).
pub(crate) const LANE_POSITIONS: u32 = 32;

fn check_u32(op: &'static str, what: &str, t: &Tensor) -> Result<()> {
    if t.dtype() != DType::U32 {
        return Err(Error::DType {
            op,
            expected: format!("u32 {what}"),
            found: t.dtype().to_string(),
        });
    }
    Ok(())
}

/// Builds the view of `spec` into `entries` and `count` from the scores, the
/// validity and the `blocks` buffer (see the module docs for the layouts).
pub fn select(
    k: &Kernels,
    spec: &ViewSpec,
    scores: &Tensor,
    validity: &Tensor,
    blocks: &Tensor,
    entries: &Tensor,
    count: &Tensor,
) -> Result<Dispatch> {
    const OP: &str = "select";
    let (r, l, p) = (spec.ring, spec.layers, spec.block.positions());
    if scores.dtype() != DType::F32 || scores.shape() != [r, l, p] {
        return Err(Error::shape(
            OP,
            format!(
                "scores must be f32 [{r}, {l}, {p}], got {} {:?}",
                scores.dtype(),
                scores.shape()
            ),
        ));
    }
    check_u32(OP, "validity", validity)?;
    if validity.shape() != [r, p] {
        return Err(Error::shape(
            OP,
            format!("validity must be [{r}, {p}], got {:?}", validity.shape()),
        ));
    }
    check_u32(OP, "blocks", blocks)?;
    if blocks.len() < spec.blocks_len() {
        return Err(Error::shape(
            OP,
            format!(
                "blocks must hold {} words, got {:?}",
                spec.blocks_len(),
                blocks.shape()
            ),
        ));
    }
    check_u32(OP, "entries", entries)?;
    let capacity = match entries.shape() {
        [n, 2] => *n,
        s => {
            return Err(Error::shape(
                OP,
                format!("entries must be [n, 2], got {s:?}"),
            ))
        }
    };
    if capacity < spec.max_len() {
        return Err(Error::shape(
            OP,
            format!(
                "entries hold {capacity}, the view may be {} long",
                spec.max_len()
            ),
        ));
    }
    check_u32(OP, "count", count)?;
    if count.is_empty() {
        return Err(Error::shape(OP, "count must hold one word"));
    }
    let capacity =
        u32::try_from(capacity).map_err(|_| Error::shape(OP, "entries do not fit u32 indexing"))?;
    let mut quota = [0u32; MAX_CAMERAS];
    for (q, &v) in quota.iter_mut().zip(&spec.quotas) {
        *q = v.min(spec.block.tokens) as u32;
    }
    let params = Params {
        cameras: spec.block.cameras as u32,
        tokens: spec.block.tokens as u32,
        positions: p as u32,
        layers: l as u32,
        ring: r as u32,
        max_hist: spec.max_history as u32,
        current: spec.current as u32,
        capacity,
        quota,
    };
    let gpu = k.gpu();
    let pipeline = k.pipeline(
        &SELECT,
        "select_view",
        &[("WG", k.variants().select_lanes as f64)],
    )?;
    let buffers = [
        scores.buffer("scores")?,
        validity.buffer("validity")?,
        blocks.buffer("blocks")?,
        entries.buffer("entries")?,
        count.buffer("count")?,
    ];
    dispatch(gpu, OP, pipeline, Some(&params), &buffers, [1, 1, 1])
}

/// Comparisons the ranking makes for `history` blocks (for bench reports):
/// `T²` per camera and block, none where the quota keeps all `T` slots.
pub fn comparisons(spec: &ViewSpec, history: usize) -> f64 {
    let t = spec.block.tokens;
    let ranked = spec.quotas.iter().filter(|&&q| q < t).count();
    (history * ranked) as f64 * (t as f64).powi(2)
}

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/select/`), and the host constants
// generated into them.

const SELECT_CONSTS: &[(&str, u32)] = &[
    ("MAX_WG", MAX_LANES),
    ("MAX_T", MAX_TOKENS as u32),
    ("LANE_MAX", LANE_POSITIONS),
    ("NONE", NONE),
];

pub const SELECT: Shader = Shader {
    name: "select",
    files: &[wgsl!("select/select.wgsl")],
    needs_subgroups: false,
    consts: SELECT_CONSTS,
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&SELECT];
