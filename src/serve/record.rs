//! `--record DIR`: each robot episode becomes one episode file (SPEC §9),
//! so a bad episode on a robot can be looked at and replayed bit for bit
//! (`d2vla replay --checkpoint M --episode F`, with `--policy` and
//! `--norm-stats` the robot actions too).
//!
//! A file holds every call's inputs as the engine stepped them: the
//! prompt ids, the normalized state, the camera frames as received, the
//! camera flags, the noise and `executed` (and under `--rtc` each call's
//! prefix: `rtc_prev_actions`, `rtc_delay` −1 where a call had none,
//! `rtc_prefix_end`), with the engine options under
//! `d2vla.options`, and beside them in the header metadata the policy
//! preset (`d2vla.policy`), the norm stats used (`d2vla.norm_stats`, the
//! JSON file's text), the prompt text and where the episode came from
//! (`d2vla.serve`: connection, episode, seed). It is written when the
//! episode ends (a reset, a new prompt, the disconnect, the server's stop)
//! by a thread of its own, to a temporary name renamed into place, so no
//! half file is ever seen. A folder that cannot be written is a logged
//! warning: serving goes on.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc;

use tracing::{info, warn};

use crate::engine::rtc::RtcPrefix;
use crate::engine::{Engine, EngineOptions, EpisodeFile, RobotCall};

use super::rtc::ServedPrefix;

/// One episode being recorded.
pub(crate) struct EpisodeRecord {
    file: EpisodeFile,
    name: String,
    meta: HashMap<String, String>,
    /// Why it stopped recording (a frame of another size): logged once.
    broken: Option<String>,
}

impl EpisodeRecord {
    /// Appends a stepped call (its inputs, the noise and the prefix it ran
    /// with).
    pub fn push(
        &mut self,
        call: &RobotCall,
        executed: Option<usize>,
        noise: &[f32],
        prefix: Option<&ServedPrefix>,
    ) {
        if self.broken.is_some() {
            return;
        }
        let rtc = prefix.map(|p| RtcPrefix {
            actions: &p.actions,
            delay: p.delay,
            end: p.end,
        });
        let obs = call.observation().with_executed(executed).with_rtc(rtc);
        if let Err(e) = self.file.push(&obs, noise) {
            warn!(file = %self.name, error = %e, "not recording the rest of this episode");
            self.broken = Some(e.to_string());
        }
    }
}

/// Where and how episodes are written.
pub(crate) struct Recorder {
    options: EngineOptions,
    policy: String,
    norm_stats: String,
    seed: u64,
    /// The run's start, in every file name: a restarted server never
    /// replaces an earlier run's files.
    run: u64,
    writer: Option<(mpsc::Sender<EpisodeRecord>, std::thread::JoinHandle<()>)>,
}

impl Recorder {
    /// Checks that `dir` can be written (a warning if not) and starts the
    /// writer thread.
    pub fn new(
        dir: PathBuf,
        options: EngineOptions,
        policy: String,
        norm_stats: &Path,
        seed: u64,
    ) -> Recorder {
        let norm_stats = std::fs::read_to_string(norm_stats).unwrap_or_default();
        match probe(&dir) {
            Ok(()) => info!(dir = %dir.display(), "recording episodes"),
            Err(e) => warn!(
                dir = %dir.display(),
                error = %e,
                "the record folder cannot be written: episodes will not be recorded until it can; serving goes on"
            ),
        }
        let (tx, rx) = mpsc::channel::<EpisodeRecord>();
        let target = dir.clone();
        let writer = std::thread::Builder::new()
            .name("d2vla-record".into())
            .spawn(move || {
                for rec in rx {
                    write(&target, rec);
                }
            })
            .ok()
            .map(|h| (tx, h));
        let run = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        Recorder {
            options,
            policy,
            norm_stats,
            seed,
            run,
            writer,
        }
    }

    /// A new episode of `connection`, starting with `call`'s ids.
    pub fn start(
        &self,
        engine: &Engine,
        connection: u64,
        episode: u64,
        call: &RobotCall,
    ) -> EpisodeRecord {
        let name = format!("{}-conn{connection}-ep{episode}.safetensors", self.run);
        let serve = serde_json::json!({
            "connection": connection,
            "episode": episode,
            "seed": self.seed,
        });
        let meta = HashMap::from([
            ("d2vla.policy".to_string(), self.policy.clone()),
            ("d2vla.norm_stats".to_string(), self.norm_stats.clone()),
            ("d2vla.prompt".to_string(), call.input.prompt.clone()),
            ("d2vla.serve".to_string(), serve.to_string()),
        ]);
        EpisodeRecord {
            file: EpisodeFile::new(self.options.clone(), &call.ids, engine.config()),
            name,
            meta,
            broken: None,
        }
    }

    /// Hands a finished episode to the writer (an empty one is dropped).
    pub fn write(&self, rec: EpisodeRecord) {
        if rec.file.calls == 0 {
            return;
        }
        if let Some((tx, _)) = &self.writer {
            let _ = tx.send(rec);
        }
    }
}

impl Drop for Recorder {
    /// Waits for the episodes handed over to be written.
    fn drop(&mut self) {
        if let Some((tx, handle)) = self.writer.take() {
            drop(tx);
            let _ = handle.join();
        }
    }
}

/// Creates the folder and a file in it.
fn probe(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let p = dir.join(".d2vla-record-probe");
    std::fs::write(&p, b"")?;
    std::fs::remove_file(&p)
}

/// The episode's bytes with the record's metadata, to `NAME.partial` then
/// renamed to `NAME`; any failure is a warning.
fn write(dir: &Path, rec: EpisodeRecord) {
    let path = dir.join(&rec.name);
    let calls = rec.file.calls;
    match bytes(&rec).and_then(|b| atomically(dir, &path, &b)) {
        Ok(()) => info!(file = %path.display(), calls, "episode recorded"),
        Err(e) => {
            warn!(file = %path.display(), error = %e, "cannot write the episode record; serving goes on")
        }
    }
}

fn bytes(rec: &EpisodeRecord) -> Result<Vec<u8>, String> {
    let plain = rec.file.to_bytes().map_err(|e| e.to_string())?;
    let st = safetensors::SafeTensors::deserialize(&plain).map_err(|e| e.to_string())?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&plain).map_err(|e| e.to_string())?;
    let mut meta = header.metadata().clone().unwrap_or_default();
    meta.extend(rec.meta.clone());
    if let Some(why) = &rec.broken {
        meta.insert("d2vla.record_cut".into(), why.clone());
    }
    safetensors::serialize(st.tensors(), &Some(meta)).map_err(|e| e.to_string())
}

fn atomically(dir: &Path, path: &Path, bytes: &[u8]) -> Result<(), String> {
    use std::io::Write;
    std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    let name = path.file_name().map(|n| n.to_string_lossy().to_string());
    let tmp = dir.join(format!(".{}.partial", name.unwrap_or_default()));
    let result = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
        .and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| e.to_string())
}
