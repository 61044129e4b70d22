//! The real-time chunking keys of episode files (SPEC §9, §10):
//! `rtc_prev_actions` f32 `[calls, H, D]` (each call's previous chunk aligned
//! to it, model space), `rtc_delay` i32 `[calls]` (−1: no RTC on that call)
//! and `rtc_prefix_end` i32 `[calls]`, all three or none; the options
//! `rtc_schedule` and `rtc_max_guidance` live in `d2vla.options`.

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

use super::{f32_bytes, i32_bytes, tensor_err, EpisodeFile};
use crate::checkpoint::shape_str;
use crate::error::Result;
use crate::rtc::RtcPrefix;

/// The keys' names.
pub const RTC_KEYS: [&str; 3] = ["rtc_prev_actions", "rtc_delay", "rtc_prefix_end"];

/// An episode's real-time chunking inputs, per call.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRtc {
    /// `[calls, H, D]`
    pub prev_actions: Vec<f32>,
    /// `[calls]`: `d`, or −1 where the call has no prefix.
    pub delay: Vec<i32>,
    /// `[calls]`: `e`.
    pub prefix_end: Vec<i32>,
}

impl EpisodeFile {
    /// Call `i`'s prefix, `None` when the file has no RTC keys or the call's
    /// `rtc_delay` is −1.
    pub fn rtc_prefix(&self, i: usize) -> Option<RtcPrefix<'_>> {
        let rtc = self.rtc.as_ref()?;
        let d = usize::try_from(*rtc.delay.get(i)?).ok()?;
        let n = self.horizon * self.dim;
        Some(RtcPrefix {
            actions: &rtc.prev_actions[i * n..(i + 1) * n],
            delay: d,
            end: rtc.prefix_end[i] as usize,
        })
    }

    /// A call's prefix fits the file (an error naming the call otherwise).
    pub(super) fn check_prefix(&self, call: usize, prefix: Option<&RtcPrefix<'_>>) -> Result<()> {
        match prefix.map(|p| p.check(self.horizon, self.dim)) {
            Some(Err(e)) => Err(crate::error::EngineError::Input(format!(
                "call {call}: {e}"
            ))),
            _ => Ok(()),
        }
    }

    /// The RTC keys of the call being pushed (`calls` not yet counted): once
    /// a call brings a prefix the file keeps them for every call, `rtc_delay`
    /// −1 (and zeros) on the calls without one. The prefix was checked.
    pub(super) fn push_rtc(&mut self, prefix: Option<&RtcPrefix<'_>>) {
        let (n, before) = (self.horizon * self.dim, self.calls);
        if let (None, Some(_)) = (&self.rtc, prefix) {
            self.rtc = Some(EpisodeRtc {
                prev_actions: vec![0.0; before * n],
                delay: vec![-1; before],
                prefix_end: vec![0; before],
            });
        }
        let Some(rtc) = &mut self.rtc else { return };
        match prefix {
            Some(p) => {
                rtc.prev_actions.extend_from_slice(p.actions);
                rtc.delay.push(p.delay as i32);
                rtc.prefix_end.push(p.end as i32);
            }
            None => {
                rtc.prev_actions.resize(rtc.prev_actions.len() + n, 0.0);
                rtc.delay.push(-1);
                rtc.prefix_end.push(0);
            }
        }
    }

    /// Whether any call carries a prefix.
    pub fn has_rtc(&self) -> bool {
        self.rtc
            .as_ref()
            .is_some_and(|r| r.delay.iter().any(|&d| d >= 0))
    }

    /// The keys as tensors to write, none when the file has no RTC.
    pub(super) fn rtc_tensors(&self) -> Vec<super::FileTensor> {
        let Some(r) = &self.rtc else {
            return Vec::new();
        };
        let c = self.calls;
        vec![
            (
                RTC_KEYS[0],
                Dtype::F32,
                vec![c, self.horizon, self.dim],
                f32_bytes(&r.prev_actions),
            ),
            (RTC_KEYS[1], Dtype::I32, vec![c], i32_bytes(&r.delay)),
            (RTC_KEYS[2], Dtype::I32, vec![c], i32_bytes(&r.prefix_end)),
        ]
    }
}

/// Reads the keys: all three or none, shapes `[calls, H, D]` and `[calls]`,
/// finite actions, every `rtc_delay` in `−1..=H` and every `rtc_prefix_end`
/// in `0..=H`; each problem an error naming the key (and the call and value).
pub(super) fn read_rtc(
    path: &str,
    st: &SafeTensors<'_>,
    calls: usize,
    horizon: usize,
    dim: usize,
) -> Result<Option<EpisodeRtc>> {
    let present: Vec<bool> = RTC_KEYS.iter().map(|k| st.tensor(k).is_ok()).collect();
    if present.iter().all(|&p| !p) {
        return Ok(None);
    }
    if let Some(i) = present.iter().position(|&p| !p) {
        return Err(tensor_err(
            path,
            RTC_KEYS[i],
            format!(
                "missing: real-time chunking needs all of {}",
                RTC_KEYS.join(", ")
            ),
        ));
    }
    let prev_t = typed(path, st, RTC_KEYS[0], Dtype::F32)?;
    if prev_t.shape() != [calls, horizon, dim] {
        return Err(tensor_err(
            path,
            RTC_KEYS[0],
            format!(
                "shape {}, expected [{calls}, {horizon}, {dim}] (calls, H, D as in noise)",
                shape_str(prev_t.shape())
            ),
        ));
    }
    let prev_actions: Vec<f32> = prev_t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = prev_actions.iter().position(|v| !v.is_finite()) {
        let (hd, d) = (horizon * dim, dim);
        return Err(tensor_err(
            path,
            RTC_KEYS[0],
            format!(
                "value at [{}, {}, {}] ([call, h, d]) is {}: every value must be finite",
                i / hd,
                i % hd / d,
                i % d,
                prev_actions[i]
            ),
        ));
    }
    let mut ints = Vec::new();
    for (name, low) in [(RTC_KEYS[1], -1i64), (RTC_KEYS[2], 0)] {
        let t = typed(path, st, name, Dtype::I32)?;
        if t.shape() != [calls] {
            return Err(tensor_err(
                path,
                name,
                format!("shape {}, expected [{calls}]", shape_str(t.shape())),
            ));
        }
        let v: Vec<i32> = t
            .data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some((call, x)) = v
            .iter()
            .enumerate()
            .find(|(_, &x)| i64::from(x) < low || x as i64 > horizon as i64)
        {
            return Err(tensor_err(
                path,
                name,
                format!("call {call} has {x}, outside {low}..={horizon} (H = {horizon})"),
            ));
        }
        ints.push(v);
    }
    let prefix_end = ints.pop().unwrap_or_default();
    let delay = ints.pop().unwrap_or_default();
    Ok(Some(EpisodeRtc {
        prev_actions,
        delay,
        prefix_end,
    }))
}

/// A present tensor of the one dtype the key takes.
fn typed<'a>(
    path: &str,
    st: &'a SafeTensors<'a>,
    name: &str,
    dtype: Dtype,
) -> Result<safetensors::tensor::TensorView<'a>> {
    let t = st
        .tensor(name)
        .map_err(|e| tensor_err(path, name, format!("unreadable: {e}")))?;
    if t.dtype() != dtype {
        return Err(tensor_err(
            path,
            name,
            format!("dtype {:?}, expected {dtype:?}", t.dtype()),
        ));
    }
    Ok(t)
}
