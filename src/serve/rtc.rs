//! `d2vla serve --rtc`: real-time chunking served (SPEC §10). The worker
//! keeps each robot's last chunk (model space, all `H` actions); a call of
//! the same episode is guided toward it, aligned by the call's `executed`
//! (index 0 = this call's first action), with the prefix end
//! `e = H − executed` and the delay `d` from the observation's `rtc_delay`,
//! else from the server's own measured latency of the connection's previous
//! call times `--control-hz` (rounded up, capped at `e`), else 0. The first
//! call of an episode (connect, `reset`, a new prompt) has no prefix.

use std::time::Duration;

use crate::engine::rtc::{RtcOptions, RtcPrefix};

/// What `--rtc` serves with.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RtcServe {
    /// `--rtc-schedule` and `--rtc-max-guidance`.
    pub options: RtcOptions,
    /// `--control-hz`: the robot's control rate, for a delay from the
    /// measured latency when the observation brings no `rtc_delay`.
    pub control_hz: Option<f64>,
}

/// Where a call's delay came from, as the reply names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DelayFrom {
    /// The observation's `rtc_delay`.
    Client,
    /// The connection's previous call's latency × `--control-hz`.
    Latency,
    /// Neither: 0.
    Default,
}

impl DelayFrom {
    pub fn name(self) -> &'static str {
        match self {
            DelayFrom::Client => "rtc_delay",
            DelayFrom::Latency => "latency",
            DelayFrom::Default => "default",
        }
    }
}

/// One call's prefix, owned by its job.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ServedPrefix {
    /// `Y` `[H, D]`: the previous chunk shifted by `executed` (0 past its end).
    pub actions: Vec<f32>,
    pub delay: usize,
    pub end: usize,
    pub from: DelayFrom,
}

impl ServedPrefix {
    /// The previous chunk `prev` `[H, D]` aligned to a call `executed`
    /// actions later; the delay as [`delay`] picks it.
    pub fn new(
        prev: &[f32],
        dim: usize,
        executed: usize,
        client: Option<usize>,
        latency: Option<Duration>,
        control_hz: Option<f64>,
    ) -> Self {
        let horizon = prev.len() / dim.max(1);
        let end = horizon.saturating_sub(executed);
        let mut actions = vec![0.0f32; prev.len()];
        actions[..end * dim].copy_from_slice(&prev[(horizon - end) * dim..]);
        let (delay, from) = delay(client, latency, control_hz, end);
        ServedPrefix {
            actions,
            delay,
            end,
            from,
        }
    }

    pub fn prefix(&self) -> RtcPrefix<'_> {
        RtcPrefix {
            actions: &self.actions,
            delay: self.delay,
            end: self.end,
        }
    }
}

/// `d`: the client's `rtc_delay` as it is; else `⌈latency · hz⌉` capped at
/// the prefix end `end`; else 0.
pub(crate) fn delay(
    client: Option<usize>,
    latency: Option<Duration>,
    control_hz: Option<f64>,
    end: usize,
) -> (usize, DelayFrom) {
    if let Some(d) = client {
        return (d, DelayFrom::Client);
    }
    match (latency, control_hz) {
        (Some(l), Some(hz)) => {
            let actions = (l.as_secs_f64() * hz).ceil();
            let d = if actions >= end as f64 {
                end
            } else {
                actions.max(0.0) as usize
            };
            (d, DelayFrom::Latency)
        }
        _ => (0, DelayFrom::Default),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_previous_chunk_is_aligned_by_executed() {
        // H = 4, D = 2: actions 0..8.
        let prev: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let p = ServedPrefix::new(&prev, 2, 1, Some(2), None, None);
        assert_eq!(p.actions, [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 0.0, 0.0]);
        assert_eq!((p.delay, p.end, p.from), (2, 3, DelayFrom::Client));
        // Executed the whole chunk or more: nothing left to agree with.
        for k in [4, 9] {
            let p = ServedPrefix::new(&prev, 2, k, None, None, None);
            assert_eq!((p.end, p.delay), (0, 0));
            assert!(p.actions.iter().all(|&v| v == 0.0));
        }
        let p = ServedPrefix::new(&prev, 2, 3, None, None, None);
        assert_eq!(p.actions[..2], [6.0, 7.0]);
        assert_eq!(p.prefix().end, 1);
    }

    #[test]
    fn the_delay_is_the_clients_else_the_latency_in_actions_else_zero() {
        let ms = Duration::from_millis;
        assert_eq!(
            delay(Some(7), Some(ms(500)), Some(50.0), 3),
            (7, DelayFrom::Client)
        );
        // 90 ms at 50 Hz: 4.5 actions, rounded up.
        assert_eq!(
            delay(None, Some(ms(90)), Some(50.0), 6),
            (5, DelayFrom::Latency)
        );
        // 125 ms at 8 Hz is 1 action exactly.
        assert_eq!(
            delay(None, Some(ms(125)), Some(8.0), 6),
            (1, DelayFrom::Latency)
        );
        // Capped at the prefix end.
        assert_eq!(
            delay(None, Some(ms(900)), Some(50.0), 3),
            (3, DelayFrom::Latency)
        );
        assert_eq!(delay(None, Some(ms(90)), None, 6), (0, DelayFrom::Default));
        assert_eq!(delay(None, None, Some(50.0), 6), (0, DelayFrom::Default));
    }
}
