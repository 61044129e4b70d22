//! A progress bar for the long jobs: the byte-moving ones (writing a
//! checkpoint, uploading weights to the GPU) and the engine's warm-up
//! (compiling and running every pipeline once while it loads).
//!
//! It draws only where someone is watching: on stderr, when stderr is a
//! terminal, and only for jobs large enough to take a noticeable time
//! (byte jobs of more than [`Progress::MIN_BYTES`]; the warm-up always,
//! since compiling pipelines takes seconds even for the tiny model when
//! the shader cache is cold). Everywhere else — tests, CI, pipes — it is a
//! no-op, so stdout stays clean for tools.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Progress over a known number of bytes. Cheap to call per tensor; shareable
/// (`advance` takes `&self`), `Send + Sync`.
pub struct Progress {
    bar: Option<ProgressBar>,
}

impl Progress {
    /// Jobs at or under this many bytes draw nothing (64 MiB: the tiny model,
    /// and anything that finishes in well under a second).
    pub const MIN_BYTES: u64 = 64 << 20;

    /// A bar labelled `label` over `total_bytes`, drawn only when stderr is a
    /// terminal and the total is above [`Progress::MIN_BYTES`].
    pub fn new(label: &str, total_bytes: u64) -> Self {
        Self::with_visibility(label, total_bytes, std::io::stderr().is_terminal())
    }

    /// A bar labelled `label` over `total` steps (the warm-up's stages),
    /// drawn only when stderr is a terminal; [`Progress::set_message`]
    /// names the step under way.
    pub fn steps(label: &str, total: u64) -> Self {
        Self::steps_with_visibility(label, total, std::io::stderr().is_terminal())
    }

    fn steps_with_visibility(label: &str, total: u64, terminal: bool) -> Self {
        if !terminal || total == 0 {
            return Self::hidden();
        }
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        let style = ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} {msg}")
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_prefix(label.to_string());
        Progress { bar: Some(bar) }
    }

    /// Changes the total (steps bars whose count is known only part way).
    pub fn set_total(&self, total: u64) {
        if let Some(bar) = &self.bar {
            bar.set_length(total);
        }
    }

    /// Names the step under way (steps bars).
    pub fn set_message(&self, msg: &str) {
        if let Some(bar) = &self.bar {
            bar.set_message(msg.to_string());
        }
    }

    /// A bar that never draws.
    pub fn hidden() -> Self {
        Progress { bar: None }
    }

    fn with_visibility(label: &str, total_bytes: u64, terminal: bool) -> Self {
        if !terminal || total_bytes <= Self::MIN_BYTES {
            return Self::hidden();
        }
        let bar = ProgressBar::with_draw_target(Some(total_bytes), ProgressDrawTarget::stderr());
        // The template is a constant; should indicatif ever reject it, a plain bar is fine.
        let style = ProgressStyle::with_template(
            "{msg} [{bar:40}] {bytes}/{total_bytes} {binary_bytes_per_sec} eta {eta}",
        )
        .map(|s| s.progress_chars("=> "))
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_message(label.to_string());
        Progress { bar: Some(bar) }
    }

    /// Whether this bar draws anything.
    pub fn is_visible(&self) -> bool {
        self.bar.is_some()
    }

    /// Records `bytes` more done.
    pub fn advance(&self, bytes: u64) {
        if let Some(bar) = &self.bar {
            bar.inc(bytes);
        }
    }

    /// Completes the bar, leaving it on screen at 100 %.
    pub fn finish(mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
    }
}

impl Drop for Progress {
    /// A job that failed part way leaves its bar where it stopped, so the
    /// error printed next starts on a line of its own.
    fn drop(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.abandon();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_only_for_large_jobs_on_a_terminal() {
        assert!(!Progress::with_visibility("x", 1 << 40, false).is_visible());
        assert!(!Progress::with_visibility("x", Progress::MIN_BYTES, true).is_visible());
        let p = Progress::with_visibility("x", Progress::MIN_BYTES + 1, true);
        assert!(p.is_visible());
        p.advance(10);
        p.finish();
        assert!(!Progress::steps_with_visibility("x", 5, false).is_visible());
        assert!(!Progress::steps_with_visibility("x", 0, true).is_visible());
        let s = Progress::steps_with_visibility("x", 5, true);
        assert!(s.is_visible());
        s.set_message("stage");
        s.set_total(6);
        s.advance(1);
        s.finish();
        let hidden = Progress::hidden();
        hidden.advance(1);
        hidden.finish();
    }

    #[test]
    fn is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<Progress>();
    }
}
