//! Replaying an episode file ([`replay`]) and what it produced
//! ([`ReplayOutput`], with the [`Trace`] when asked), written as a
//! safetensors file.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::Dtype;

use super::{f32_bytes, i32_bytes, serialize, write_bytes, EpisodeFile, OPTIONS_KEY};
use crate::call::CallKind;
use crate::engine::Engine;
use crate::error::{EngineError, Result};
use crate::options::EngineOptions;

/// What a replay produced: per call the actions, kind and step, and
/// optionally the trace.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayOutput {
    pub calls: usize,
    pub horizon: usize,
    pub dim: usize,
    /// `[calls, H, D]`, model space.
    pub actions: Vec<f32>,
    pub kind: Vec<CallKind>,
    pub t: Vec<usize>,
    pub trace: Option<Trace>,
    /// `actions_robot` `[calls, H, dims]`: the actions in a robot's units,
    /// when the caller adds them (`d2vla replay --policy`).
    pub robot_actions: Option<(usize, Vec<f32>)>,
}

/// Each call's read views and the scores after it.
#[derive(Clone, Debug, PartialEq)]
pub struct Trace {
    /// `view_p`, `view_s`, `view_f`: `[calls, max_len, 2]` of (block age,
    /// slot), −1 padding.
    pub views: [Vec<i32>; 3],
    /// Each consumer's `max_len`: its longest view in the episode.
    pub max_len: [usize; 3],
    /// `scores_p`, `scores_s` `[calls, n_slow, L, P]`, `scores_f` `[calls, n_fast, L, P]`, −1 where no block.
    pub scores: [Vec<f32>; 3],
    pub n_slow: usize,
    pub n_fast: usize,
    pub layers: usize,
    pub block_len: usize,
}

/// The consumers' names in trace order.
pub const CONSUMERS: [&str; 3] = ["p", "s", "f"];

/// Replays `file` on `engine`, which must run the file's options (load it
/// with `Engine::load(gpu, src, &file.options, …)`): every call with the
/// file's noise, the trace read back after each call when asked.
pub fn replay(engine: &Engine, file: &EpisodeFile, trace: bool) -> Result<ReplayOutput> {
    let cfg = engine.config();
    file.check_model(cfg, "(in memory)")?;
    let resolved = file.options.resolve(cfg)?;
    if &resolved != engine.options() {
        return Err(EngineError::Input(format!(
            "the engine runs other options than the episode's {OPTIONS_KEY} ({:?} vs {:?}): load it with the file's options",
            engine.options(), resolved
        )));
    }
    let mut episode = engine.start_episode(file.prompt())?;
    // A trace reports every consumer's scores (SPEC §9), read again or not.
    episode.keep_scores(trace);
    let (mut actions, mut kind, mut t) = (Vec::new(), Vec::new(), Vec::new());
    let mut views: Vec<[Vec<(usize, usize)>; 3]> = Vec::new();
    let (l, p) = (cfg.vlm.depth, cfg.block_len());
    let caps = [
        engine.options().n_slow,
        engine.options().n_slow,
        engine.options().n_fast,
    ];
    let mut scores: [Vec<f32>; 3] = Default::default();
    for i in 0..file.calls {
        // The call's index, the error's kind unchanged: a lost device is
        // still a GPU error, not the file's fault.
        let chunk = episode
            .step_with_noise(&file.observation(i), file.noise(i))
            .map_err(|e| e.context(format_args!("call {i}")))?;
        actions.extend_from_slice(&chunk.actions);
        kind.push(chunk.kind);
        t.push(chunk.t);
        if trace {
            views.push(episode.last_views()?);
            let by_age = episode.scores_by_age()?;
            for (g, blocks) in by_age.iter().enumerate() {
                let mut out = vec![-1.0f32; caps[g] * l * p];
                for (age, block) in blocks.iter().enumerate().take(caps[g]) {
                    for (li, layer) in block.iter().enumerate() {
                        out[(age * l + li) * p..(age * l + li + 1) * p].copy_from_slice(layer);
                    }
                }
                scores[g].extend(out);
            }
        }
    }
    let trace = trace.then(|| {
        let max_len: [usize; 3] =
            std::array::from_fn(|g| views.iter().map(|v| v[g].len()).max().unwrap_or(0));
        let views = std::array::from_fn(|g| {
            let mut out = vec![-1i32; file.calls * max_len[g] * 2];
            for (call, v) in views.iter().enumerate() {
                for (j, &(age, slot)) in v[g].iter().enumerate() {
                    let at = (call * max_len[g] + j) * 2;
                    out[at] = i32::try_from(age).unwrap_or(-1);
                    out[at + 1] = slot as i32;
                }
            }
            out
        });
        Trace {
            views,
            max_len,
            scores,
            n_slow: caps[0],
            n_fast: caps[2],
            layers: l,
            block_len: p,
        }
    });
    Ok(ReplayOutput {
        calls: file.calls,
        horizon: file.horizon,
        dim: file.dim,
        actions,
        kind,
        t,
        trace,
        robot_actions: None,
    })
}

impl ReplayOutput {
    /// The output file's bytes; `options` goes into the metadata as the input had it.
    pub fn to_bytes(&self, options: &EngineOptions) -> Result<Vec<u8>> {
        let c = self.calls;
        let kind: Vec<u8> = self
            .kind
            .iter()
            .map(|k| matches!(k, CallKind::Fast) as u8)
            .collect();
        let t: Vec<i32> = self
            .t
            .iter()
            .map(|&t| i32::try_from(t).unwrap_or(i32::MAX))
            .collect();
        let mut tensors = vec![
            (
                "actions",
                Dtype::F32,
                vec![c, self.horizon, self.dim],
                f32_bytes(&self.actions),
            ),
            ("kind", Dtype::U8, vec![c], kind),
            ("t", Dtype::I32, vec![c], i32_bytes(&t)),
        ];
        if let Some((dims, values)) = &self.robot_actions {
            if values.len() != c * self.horizon * dims {
                return Err(EngineError::Input(format!(
                    "actions_robot holds {} values, [{c}, {}, {dims}] needs {}",
                    values.len(),
                    self.horizon,
                    c * self.horizon * dims
                )));
            }
            tensors.push((
                "actions_robot",
                Dtype::F32,
                vec![c, self.horizon, *dims],
                f32_bytes(values),
            ));
        }
        if let Some(tr) = &self.trace {
            for (g, name) in ["view_p", "view_s", "view_f"].into_iter().enumerate() {
                tensors.push((
                    name,
                    Dtype::I32,
                    vec![c, tr.max_len[g], 2],
                    i32_bytes(&tr.views[g]),
                ));
            }
            let caps = [tr.n_slow, tr.n_slow, tr.n_fast];
            for (g, name) in ["scores_p", "scores_s", "scores_f"].into_iter().enumerate() {
                tensors.push((
                    name,
                    Dtype::F32,
                    vec![c, caps[g], tr.layers, tr.block_len],
                    f32_bytes(&tr.scores[g]),
                ));
            }
        }
        serialize(
            &tensors,
            HashMap::from([(OPTIONS_KEY.to_string(), options.to_json())]),
        )
    }

    /// Writes the output file (through a temporary file renamed into place).
    pub fn write(&self, path: impl AsRef<Path>, options: &EngineOptions) -> Result<()> {
        write_bytes(path.as_ref(), &self.to_bytes(options)?)
    }

    /// FNV-1a (64-bit) over the actions' f32 bit patterns, little-endian: a
    /// checksum that changes with any bit of any action.
    pub fn checksum(&self) -> u64 {
        fnv1a(&self.actions)
    }
}

/// FNV-1a (64-bit) over f32 bit patterns, little-endian.
pub fn fnv1a(values: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in values {
        for b in v.to_bits().to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}
