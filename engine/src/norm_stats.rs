//! State normalization and action unnormalization (SPEC §7), from norm
//! stats in openpi's `norm_stats.json` layout:
//!
//! ```json
//! {"norm_stats": {"state":   {"mean": [..], "std": [..], "q01": [..], "q99": [..]},
//!                 "actions": {"mean": [..], "std": [..], "q01": [..], "q99": [..]}}}
//! ```
//!
//! π0.5 uses the quantiles: `x̂ = (x − q01)/(q99 − q01 + 1e-6)·2 − 1`, padded
//! with zeros to `D`; actions come back as `(a + 1)/2·(q99 − q01 + 1e-6) +
//! q01`, then the current state is added to the relative dims (arm joints),
//! grippers stay absolute, and padding is dropped.

use serde::Deserialize;

use crate::error::{EngineError, Result};

#[derive(Clone, Debug, Deserialize)]
struct Stats {
    q01: Vec<f64>,
    q99: Vec<f64>,
}

#[derive(Deserialize)]
struct Inner {
    state: Stats,
    actions: Stats,
}

#[derive(Deserialize)]
struct File {
    norm_stats: Inner,
}

/// Quantile norm stats for the robot's state and actions, and which action
/// dims are relative to the state.
#[derive(Clone, Debug)]
pub struct NormStats {
    state_q01: Vec<f64>,
    state_q99: Vec<f64>,
    action_q01: Vec<f64>,
    action_q99: Vec<f64>,
    /// `relative[i]`: action dim `i` is a delta on state dim `i` (arm
    /// joints); false for absolute dims (grippers).
    pub relative: Vec<bool>,
}

/// Which of the stats' two vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatsKey {
    State,
    Actions,
}

const EPS: f64 = 1e-6;

/// `(x − q01)/(q99 − q01 + 1e-6)·2 − 1`, in openpi's order of operations.
fn normalize(x: f64, q01: f64, q99: f64) -> f64 {
    (x - q01) / (q99 - q01 + EPS) * 2.0 - 1.0
}

/// `(a + 1)/2·(q99 − q01 + 1e-6) + q01`, in openpi's order of operations.
fn unnormalize(a: f64, q01: f64, q99: f64) -> f64 {
    (a + 1.0) / 2.0 * (q99 - q01 + EPS) + q01
}

impl NormStats {
    /// Parses openpi's `norm_stats.json`; `relative` marks the action dims
    /// that are deltas on the state (its length must equal the action dims).
    pub fn from_json(json: &str, relative: Vec<bool>) -> Result<Self> {
        let mut stats = NormStats::parse(json)?;
        if relative.len() != stats.action_dims() {
            return Err(EngineError::Config(format!(
                "{} relative-dim flags for {} action dims",
                relative.len(),
                stats.action_dims()
            )));
        }
        if relative
            .iter()
            .enumerate()
            .any(|(i, &r)| r && i >= stats.state_dims())
        {
            return Err(EngineError::Config(
                "a relative action dim has no state dim to add".into(),
            ));
        }
        stats.relative = relative;
        Ok(stats)
    }

    /// Parses openpi's `norm_stats.json` with no relative dims: for callers
    /// that apply them themselves (the policy presets, as openpi's
    /// `AbsoluteActions` does).
    pub fn parse(json: &str) -> Result<Self> {
        let f: File = serde_json::from_str(json)
            .map_err(|e| EngineError::Config(format!("norm_stats.json: {e}")))?;
        let (s, a) = (f.norm_stats.state, f.norm_stats.actions);
        for (what, st) in [("state", &s), ("actions", &a)] {
            if st.q01.len() != st.q99.len() || st.q01.is_empty() {
                return Err(EngineError::Config(format!(
                    "norm_stats.json: {what} q01 and q99 must be non-empty and of one length"
                )));
            }
            if st.q01.iter().chain(&st.q99).any(|v| !v.is_finite()) {
                return Err(EngineError::Config(format!(
                    "norm_stats.json: {what} quantiles must be finite"
                )));
            }
        }
        let relative = vec![false; a.q01.len()];
        Ok(NormStats {
            state_q01: s.q01,
            state_q99: s.q99,
            action_q01: a.q01,
            action_q99: a.q99,
            relative,
        })
    }

    /// Reads and parses a `norm_stats.json` file.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        let json = std::fs::read_to_string(path).map_err(|source| EngineError::Io {
            path: path.display().to_string(),
            source,
        })?;
        NormStats::parse(&json).map_err(|e| e.context(path.display()))
    }

    fn quantiles(&self, key: StatsKey) -> (&[f64], &[f64]) {
        match key {
            StatsKey::State => (&self.state_q01, &self.state_q99),
            StatsKey::Actions => (&self.action_q01, &self.action_q99),
        }
    }

    /// Dims the stats have for `key`.
    pub fn dims(&self, key: StatsKey) -> usize {
        self.quantiles(key).0.len()
    }

    /// openpi's `Normalize(use_quantiles=True)` of one vector: the stats are
    /// cut to `x`'s length, which may not exceed theirs.
    pub fn normalize_quantile(&self, key: StatsKey, x: &[f64]) -> Result<Vec<f64>> {
        let (q01, q99) = self.quantiles(key);
        if x.len() > q01.len() {
            return Err(EngineError::Input(format!(
                "{key:?} has {} values, the norm stats only {}",
                x.len(),
                q01.len()
            )));
        }
        Ok(x.iter()
            .zip(q01.iter().zip(q99))
            .map(|(&x, (&lo, &hi))| normalize(x, lo, hi))
            .collect())
    }

    /// openpi's `Unnormalize(use_quantiles=True)` of one vector in place:
    /// the dims the stats have; the rest pass through.
    pub fn unnormalize_quantile(&self, key: StatsKey, x: &mut [f64]) {
        let (q01, q99) = self.quantiles(key);
        for (x, (&lo, &hi)) in x.iter_mut().zip(q01.iter().zip(q99)) {
            *x = unnormalize(*x, lo, hi);
        }
    }

    pub fn state_dims(&self) -> usize {
        self.state_q01.len()
    }
    pub fn action_dims(&self) -> usize {
        self.action_q01.len()
    }

    /// The raw robot state → model space, zero-padded to `d`.
    pub fn normalize_state(&self, raw: &[f32], d: usize) -> Result<Vec<f32>> {
        if raw.len() != self.state_dims() || raw.len() > d {
            return Err(EngineError::Input(format!(
                "state has {} values, the norm stats have {} (at most {d})",
                raw.len(),
                self.state_dims()
            )));
        }
        if let Some(i) = raw.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Input(format!(
                "state value {i} is not finite ({})",
                raw[i]
            )));
        }
        let mut out: Vec<f32> = raw
            .iter()
            .enumerate()
            .map(|(i, &x)| normalize(x as f64, self.state_q01[i], self.state_q99[i]) as f32)
            .collect();
        out.resize(d, 0.0);
        Ok(out)
    }

    /// Model-space actions `[H, d]` → robot actions `[H, action_dims]`,
    /// relative dims added to the raw state of the call.
    pub fn unnormalize_actions(
        &self,
        actions: &[f32],
        d: usize,
        raw_state: &[f32],
    ) -> Result<Vec<f32>> {
        if d == 0 || !actions.len().is_multiple_of(d) || self.action_dims() > d {
            return Err(EngineError::Input(format!(
                "actions of {} values are not [H, {d}]",
                actions.len()
            )));
        }
        if raw_state.len() != self.state_dims() {
            return Err(EngineError::Input(format!(
                "state has {} values, the norm stats have {}",
                raw_state.len(),
                self.state_dims()
            )));
        }
        let n = self.action_dims();
        Ok(actions
            .chunks(d)
            .flat_map(|row| {
                (0..n).map(move |i| {
                    let a = unnormalize(row[i] as f64, self.action_q01[i], self.action_q99[i]);
                    (if self.relative[i] {
                        a + raw_state[i] as f64
                    } else {
                        a
                    }) as f32
                })
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const JSON: &str = r#"{"norm_stats": {
        "state": {"mean": [0, 0, 0], "std": [1, 1, 1], "q01": [-1.0, 0.0, 10.0], "q99": [1.0, 2.0, 20.0]},
        "actions": {"mean": [0, 0, 0], "std": [1, 1, 1], "q01": [-0.5, -0.5, 0.0], "q99": [0.5, 0.5, 1.0]}}}"#;

    #[test]
    fn state_round_trips_through_the_quantiles() {
        let ns = NormStats::from_json(JSON, vec![true, true, false]).unwrap();
        let x = ns.normalize_state(&[0.0, 2.0, 10.0], 8).unwrap();
        assert_eq!(x.len(), 8);
        assert!(
            (x[0] - 0.0).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5 && (x[2] + 1.0).abs() < 1e-5
        );
        assert!(x[3..].iter().all(|&v| v == 0.0));
        // Action 0 and 1 are relative: the state is added; 2 (gripper) is absolute.
        let a = ns
            .unnormalize_actions(
                &[0.0, 1.0, -1.0, 9.0, 0.0, 0.0, 1.0, 0.0],
                4,
                &[0.25, 1.0, 15.0],
            )
            .unwrap();
        assert_eq!(a.len(), 6);
        assert!((a[0] - 0.25).abs() < 1e-5, "{a:?}");
        assert!((a[1] - 1.5).abs() < 1e-5);
        assert!((a[2] - 0.0).abs() < 1e-5);
        assert!((a[5] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn bad_stats_and_inputs_are_errors() {
        assert!(NormStats::from_json("{}", vec![]).is_err());
        assert!(NormStats::from_json(JSON, vec![true]).is_err());
        let ns = NormStats::from_json(JSON, vec![true, true, false]).unwrap();
        assert!(ns.normalize_state(&[0.0, f32::NAN, 1.0], 8).is_err());
        assert!(ns.normalize_state(&[0.0, 1.0], 8).is_err());
        assert!(ns.unnormalize_actions(&[0.0; 7], 4, &[0.0; 3]).is_err());
    }
}
