//! The engine's thread: it owns the [`Engine`] and every connection's
//! [`Episode`] (which borrow it), takes calls from a channel, and steps the
//! calls waiting at the same moment in one submission
//! ([`Engine::step_batch_with_noise`]). Each call comes back from the GPU
//! in one mapped buffer (its episode's readout: the actions and the read
//! views the reply's history tokens count; kind and `t` are the host's), so
//! building a reply reads nothing more from the device. Nothing here
//! awaits: the async runtime's threads only decode, encode and move bytes.
//!
//! Every call is stepped with explicit noise: the client's `noise`, or the
//! next draw of its episode's generator, seeded from the run's seed, the
//! connection and the episode ([`episode_noise`]), so a run repeats under
//! `--seed` and every call's noise is known to the episode's record.

use std::collections::HashMap;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, OwnedSemaphorePermit};

use crate::engine::layout::SplitMix64;
use crate::engine::{ActionChunk, CallKind, Engine, EngineError, Episode, Observation, RobotCall};

use super::protocol::RtcUsed;
use super::record::{EpisodeRecord, Recorder};
use super::rtc::{RtcServe, ServedPrefix};
use super::ServeError;

/// The seed of episode `episode` (0, 1, …) of connection `connection` (0,
/// 1, … in the order they connected) of a run with `seed`: its generator
/// (SplitMix64, Box–Muller normals, `H·D` per call) starts there.
pub fn episode_noise(seed: u64, connection: u64, episode: u64) -> u64 {
    let mix =
        |a: u64, b: u64| SplitMix64::new(a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15)).next_u64();
    mix(
        mix(mix(seed, 0), connection.wrapping_add(1)),
        episode.wrapping_add(1),
    )
}

/// A connection's noise: one generator per episode, drawn only for calls
/// without a client's `noise`.
pub(crate) struct NoiseSource {
    seed: u64,
    connection: u64,
    /// Episodes started so far (the current one is `started − 1`).
    started: u64,
    rng: SplitMix64,
}

impl NoiseSource {
    pub fn new(seed: u64, connection: u64) -> Self {
        NoiseSource {
            seed,
            connection,
            started: 0,
            rng: SplitMix64::new(0),
        }
    }

    /// The next episode's generator.
    pub fn next_episode(&mut self) {
        self.rng = SplitMix64::new(episode_noise(self.seed, self.connection, self.started));
        self.started += 1;
    }

    /// The current episode's index.
    pub fn episode(&self) -> u64 {
        self.started.saturating_sub(1)
    }

    /// `n` standard normals.
    pub fn draw(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.rng.normal()).collect()
    }
}

/// What the worker runs with.
pub(crate) struct Run {
    pub max_batch: usize,
    pub seed: u64,
    pub record: Option<Recorder>,
    /// `--rtc`: guide each call of an episode toward its last chunk.
    pub rtc: Option<RtcServe>,
}

/// What the connections send the worker.
pub(crate) enum Msg {
    Call(Box<Job>),
    /// The connection is gone: its episode goes too.
    Close(u64),
}

/// One prepared call of one connection.
pub(crate) struct Job {
    pub conn: u64,
    pub call: RobotCall,
    pub reset: bool,
    pub noise: Option<Vec<f32>>,
    /// Environment steps since the previous call (`None`: `E`).
    pub executed: Option<usize>,
    /// The observation's `rtc_delay` (`--rtc`).
    pub rtc_delay: Option<usize>,
    /// The connection's previous call, message in to reply out (`--rtc`
    /// with `--control-hz`: the delay when the call brings none).
    pub prev_latency: Option<Duration>,
    /// The call's prefix, set when its episode is taken (`--rtc`).
    pub prefix: Option<ServedPrefix>,
    pub reply: oneshot::Sender<Result<Done, ServeError>>,
    /// Held while the call is queued or running (the queued-calls bound).
    pub _permit: OwnedSemaphorePermit,
    /// When it was handed to the worker (its queue time ends at the step).
    pub queued: Instant,
}

impl Job {
    /// The call's observation: its `executed`, its prefix.
    fn observation(&self) -> Observation<'_> {
        let mut obs = self.call.observation().with_executed(self.executed);
        obs.rtc = self.prefix.as_ref().map(ServedPrefix::prefix);
        obs
    }
}

/// A stepped call, handed back with its inputs for the robot's actions.
pub(crate) struct Done {
    pub call: RobotCall,
    pub chunk: ActionChunk,
    /// History tokens read per consumer that ran.
    pub history: Vec<(&'static str, usize)>,
    pub new_episode: bool,
    pub batch: usize,
    /// The connection's episode index (0 for its first).
    pub episode: u64,
    /// Milliseconds it waited for the GPU (handed over → stepped).
    pub queue_ms: f64,
    /// The prefix it was guided toward (`--rtc`).
    pub rtc: Option<RtcUsed>,
}

/// A connection's episode, the prompt text it runs, its noise and record.
struct Slot<'e> {
    episode: Episode<'e>,
    prompt: String,
    noise: NoiseSource,
    record: Option<EpisodeRecord>,
    /// The episode's last chunk, model space `[H, D]` (`--rtc`).
    last: Option<Vec<f32>>,
}

impl Slot<'_> {
    /// Ends the episode's record (written now).
    fn close_record(&mut self, run: &Run) {
        if let (Some(r), Some(rec)) = (&run.record, self.record.take()) {
            r.write(rec);
        }
    }
}

/// Serves calls until every sender is gone, then writes the records of the
/// episodes still open.
pub(crate) fn work(engine: &Engine, rx: Receiver<Msg>, run: &Run) {
    let max_batch = run.max_batch;
    let mut slots: HashMap<u64, Slot<'_>> = HashMap::new();
    while let Ok(first) = rx.recv() {
        let mut jobs = Vec::new();
        let mut closed = Vec::new();
        let mut take = |m: Msg, jobs: &mut Vec<Job>| match m {
            Msg::Call(j) => jobs.push(*j),
            Msg::Close(c) => closed.push(c),
        };
        take(first, &mut jobs);
        // Every call already waiting joins this submission, up to the bound.
        while jobs.len() < max_batch {
            match rx.try_recv() {
                Ok(m) => take(m, &mut jobs),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        if !jobs.is_empty() {
            step(engine, run, &mut slots, jobs);
        }
        // After the batch: a connection that left mid-call had its call run
        // (its reply is dropped); its episode goes now, its record written.
        for c in closed {
            if let Some(mut slot) = slots.remove(&c) {
                slot.close_record(run);
            }
        }
    }
    for slot in slots.values_mut() {
        slot.close_record(run);
    }
}

/// The calls that have an episode, their slots taken out of `slots`, and
/// whether each starts a new episode.
type Taken<'e> = (Vec<Job>, Vec<Slot<'e>>, Vec<bool>);

/// The calls' episodes: a connection's own, started over on `reset` or a new
/// prompt text, or a new one for its first call; each call's noise (the
/// client's or its episode's next draw). A call whose episode cannot start
/// is answered with the error here.
fn take<'e>(
    engine: &'e Engine,
    run: &Run,
    slots: &mut HashMap<u64, Slot<'e>>,
    all: Vec<Job>,
) -> Taken<'e> {
    let mut jobs = Vec::with_capacity(all.len());
    let mut taken = Vec::with_capacity(all.len());
    let mut news = Vec::with_capacity(all.len());
    let cfg = engine.config();
    let per_call = cfg.action_horizon * cfg.action_dim;
    for mut job in all {
        let prompt = &job.call.input.prompt;
        let (mut slot, new) = match slots.remove(&job.conn) {
            Some(s) if !job.reset && s.prompt == *prompt => (s, false),
            Some(mut s) => {
                s.close_record(run);
                s.episode.reset();
                s.prompt.clone_from(prompt);
                (s, true)
            }
            None => match engine.start_episode(&job.call.ids) {
                Ok(episode) => (
                    Slot {
                        episode,
                        prompt: prompt.clone(),
                        noise: NoiseSource::new(run.seed, job.conn),
                        record: None,
                        last: None,
                    },
                    true,
                ),
                Err(e) => {
                    let _ = job.reply.send(Err(e.into()));
                    continue;
                }
            },
        };
        if new {
            slot.noise.next_episode();
            slot.record = run
                .record
                .as_ref()
                .map(|r| r.start(engine, job.conn, slot.noise.episode(), &job.call));
        }
        if job.noise.is_none() {
            job.noise = Some(slot.noise.draw(per_call));
        }
        if new {
            slot.last = None;
        }
        job.prefix = match (&run.rtc, &slot.last) {
            (Some(rtc), Some(prev)) => Some(ServedPrefix::new(
                prev,
                cfg.action_dim,
                job.executed.unwrap_or(engine.options().e),
                job.rtc_delay,
                job.prev_latency,
                rtc.control_hz,
            )),
            _ => None,
        };
        jobs.push(job);
        taken.push(slot);
        news.push(new);
    }
    (jobs, taken, news)
}

/// One submission of the calls waiting now.
fn step<'e>(engine: &'e Engine, run: &Run, slots: &mut HashMap<u64, Slot<'e>>, all: Vec<Job>) {
    let (jobs, mut taken, news) = take(engine, run, slots, all);
    if jobs.is_empty() {
        return;
    }
    let batch = jobs.len();
    let stepped = Instant::now();
    let result = {
        let obs: Vec<Observation<'_>> = jobs.iter().map(Job::observation).collect();
        let noise: Vec<Option<&[f32]>> = jobs.iter().map(|j| j.noise.as_deref()).collect();
        let mut eps: Vec<&mut Episode<'e>> = taken.iter_mut().map(|s| &mut s.episode).collect();
        engine.step_batch_with_noise(&mut eps, &obs, &noise)
    };
    // Each call's chunk or error, and whether its episode is kept.
    let results: Vec<(Result<ActionChunk, ServeError>, bool)> = match result {
        Ok(chunks) => chunks.into_iter().map(|c| (Ok(c), true)).collect(),
        // Bad input in one call fails the batch before anything changed:
        // each call then runs alone, so only the bad one gets the error.
        Err(EngineError::Input(_)) if batch > 1 => jobs
            .iter()
            .zip(taken.iter_mut())
            .map(|(j, s)| {
                let obs = j.observation();
                let r = match &j.noise {
                    Some(x) => s.episode.step_with_noise(&obs, x),
                    None => s.episode.step(&obs),
                };
                let keep = matches!(&r, Ok(_) | Err(EngineError::Input(_)));
                (r.map_err(ServeError::from), keep)
            })
            .collect(),
        Err(e @ EngineError::Input(_)) => vec![(Err(e.into()), true)],
        // Anything else may have happened after some episodes moved on:
        // every call of the batch gets the error and its episode is dropped
        // (the connection's next call starts a new one).
        Err(e) => {
            let m = e.to_string();
            (0..batch)
                .map(|_| (Err(ServeError::Engine(m.clone())), false))
                .collect()
        }
    };
    for (((job, mut slot), new), (result, keep)) in
        jobs.into_iter().zip(taken).zip(news).zip(results)
    {
        let conn = job.conn;
        if let (Ok(_), Some(rec), Some(x)) = (&result, &mut slot.record, &job.noise) {
            rec.push(&job.call, job.executed, x, job.prefix.as_ref());
        }
        if let (Ok(chunk), Some(_)) = (&result, &run.rtc) {
            slot.last = Some(chunk.actions.clone());
        }
        let rtc = job.prefix.as_ref().map(|p| RtcUsed {
            delay: p.delay,
            end: p.end,
            delay_from: p.from.name(),
        });
        let queue_ms = stepped.duration_since(job.queued).as_secs_f64() * 1e3;
        let reply = result.and_then(|chunk| {
            let views = slot.episode.last_views()?;
            Ok(Done {
                history: history(chunk.kind, &views),
                chunk,
                call: job.call,
                new_episode: new,
                batch,
                episode: slot.noise.episode(),
                queue_ms,
                rtc,
            })
        });
        let _ = job.reply.send(reply);
        if keep {
            slots.insert(conn, slot);
        } else {
            slot.close_record(run);
        }
    }
}

/// History tokens each consumer that ran read (view entries outside the
/// current block, age 0).
pub(crate) fn history(
    kind: CallKind,
    views: &[Vec<(usize, usize)>; 3],
) -> Vec<(&'static str, usize)> {
    let hist = |v: &Vec<(usize, usize)>| v.iter().filter(|&&(age, _)| age != 0).count();
    match kind {
        CallKind::Slow => vec![("p", hist(&views[0])), ("s", hist(&views[1]))],
        CallKind::Fast => vec![("f", hist(&views[2]))],
    }
}
