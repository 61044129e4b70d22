//! CPU references of the select family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

use super::*;

/// `u[i]` of one slot: the max over layers, NaN layers below every number
/// (NaN only when every layer is NaN).
fn max_over_layers(scores: &[f32], spec: &ViewSpec, slot: usize, pos: usize) -> f32 {
    let p = spec.block.positions();
    (0..spec.layers)
        .map(|l| scores[(slot * spec.layers + l) * p + pos])
        .fold(f32::NAN, |m, v| if m.is_nan() || v > m { v } else { m })
}

/// The view as SPEC §4 defines it, by sorting: for each (block, camera) the
/// valid slots ordered by `u` descending (NaN last; equal `u`, including
/// NaN with NaN, earlier slot first), the first `min(κ_c, valid)` kept,
/// then the block's kept visual and valid instruction slots in slot order;
/// the current block's valid slots last (when the spec views it).
pub fn select_reference(
    spec: &ViewSpec,
    scores: &[f32],
    validity: &[u32],
    history: &[usize],
    current: Option<usize>,
) -> Result<Vec<ViewEntry>> {
    const OP: &str = "select reference";
    let BlockShape {
        cameras, tokens, ..
    } = spec.block;
    let p = spec.block.positions();
    if scores.len() != spec.ring * spec.layers * p || validity.len() != spec.ring * p {
        return Err(Error::shape(OP, "scores or validity do not match the spec"));
    }
    spec.blocks_words(history, current)?;
    let ok = |slot: usize, pos: usize| validity[slot * p + pos] != 0;
    let entry = |slot: usize, pos: usize| ViewEntry {
        slot: slot as u32,
        position: pos as u32,
    };
    let mut view = Vec::new();
    for &slot in history {
        let mut kept = vec![false; p];
        for c in 0..cameras {
            let mut cand: Vec<(usize, f32)> = (c * tokens..(c + 1) * tokens)
                .filter(|&i| ok(slot, i))
                .map(|i| (i, max_over_layers(scores, spec, slot, i)))
                .collect();
            cand.sort_by(|a, b| {
                let by_u = match (a.1.is_nan(), b.1.is_nan()) {
                    (true, true) => std::cmp::Ordering::Equal,
                    (true, false) => std::cmp::Ordering::Greater,
                    (false, true) => std::cmp::Ordering::Less,
                    (false, false) => b.1.partial_cmp(&a.1).expect("not NaN"),
                };
                by_u.then(a.0.cmp(&b.0))
            });
            for &(i, _) in cand.iter().take(spec.quotas[c]) {
                kept[i] = true;
            }
        }
        for (pos, k) in kept.iter_mut().enumerate().skip(cameras * tokens) {
            *k = ok(slot, pos);
        }
        view.extend((0..p).filter(|&pos| kept[pos]).map(|pos| entry(slot, pos)));
    }
    if let Some(slot) = current.filter(|_| spec.current) {
        view.extend(
            (0..p)
                .filter(|&pos| ok(slot, pos))
                .map(|pos| entry(slot, pos)),
        );
    }
    Ok(view)
}

/// The uncompressed read: every valid slot of every block, in order.
pub fn full_view_reference(
    spec: &ViewSpec,
    validity: &[u32],
    history: &[usize],
    current: Option<usize>,
) -> Vec<ViewEntry> {
    let p = spec.block.positions();
    history
        .iter()
        .chain(current.as_ref())
        .flat_map(|&slot| {
            (0..p)
                .filter(move |&pos| validity[slot * p + pos] != 0)
                .map(move |pos| ViewEntry {
                    slot: slot as u32,
                    position: pos as u32,
                })
        })
        .collect()
}
