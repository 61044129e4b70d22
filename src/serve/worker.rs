//! The engine's thread: it owns the [`Engine`] and every connection's
//! [`Episode`] (which borrow it), takes calls from a channel, and steps the
//! calls waiting at the same moment in one submission
//! ([`Engine::step_batch_with_noise`]). Each call comes back from the GPU
//! in one mapped buffer (its episode's readout: the actions and the read
//! views the reply's history tokens count; kind and `t` are the host's), so
//! building a reply reads nothing more from the device. Nothing here
//! awaits: the async runtime's threads only decode, encode and move bytes.

use std::collections::HashMap;
use std::sync::mpsc::{Receiver, TryRecvError};

use tokio::sync::{oneshot, OwnedSemaphorePermit};

use crate::engine::{ActionChunk, CallKind, Engine, EngineError, Episode, Observation, RobotCall};

use super::ServeError;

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
    pub reply: oneshot::Sender<Result<Done, ServeError>>,
    /// Held while the call is queued or running (the queued-calls bound).
    pub _permit: OwnedSemaphorePermit,
}

/// A stepped call, handed back with its inputs for the robot's actions.
pub(crate) struct Done {
    pub call: RobotCall,
    pub chunk: ActionChunk,
    /// History tokens read per consumer that ran.
    pub history: Vec<(&'static str, usize)>,
    pub new_episode: bool,
    pub batch: usize,
}

/// A connection's episode and the prompt text it runs.
struct Slot<'e> {
    episode: Episode<'e>,
    prompt: String,
}

/// Serves calls until every sender is gone.
pub(crate) fn work(engine: &Engine, rx: Receiver<Msg>, max_batch: usize) {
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
            step(engine, &mut slots, jobs);
        }
        // After the batch: a connection that left mid-call had its call run
        // (its reply is dropped); its episode goes now.
        for c in closed {
            slots.remove(&c);
        }
    }
}

/// The calls' episodes: a connection's own, started over on `reset` or a new
/// prompt text, or a new one for its first call.
fn step<'e>(engine: &'e Engine, slots: &mut HashMap<u64, Slot<'e>>, all: Vec<Job>) {
    let mut jobs = Vec::with_capacity(all.len());
    let mut taken = Vec::with_capacity(all.len());
    let mut news = Vec::with_capacity(all.len());
    for job in all {
        let prompt = &job.call.input.prompt;
        let (slot, new) = match slots.remove(&job.conn) {
            Some(s) if !job.reset && s.prompt == *prompt => (s, false),
            Some(mut s) => {
                s.episode.reset();
                s.prompt.clone_from(prompt);
                (s, true)
            }
            None => match engine.start_episode(&job.call.ids) {
                Ok(episode) => (
                    Slot {
                        episode,
                        prompt: prompt.clone(),
                    },
                    true,
                ),
                Err(e) => {
                    let _ = job.reply.send(Err(e.into()));
                    continue;
                }
            },
        };
        jobs.push(job);
        taken.push(slot);
        news.push(new);
    }
    if jobs.is_empty() {
        return;
    }
    let batch = jobs.len();
    let result = {
        let obs: Vec<Observation<'_>> = jobs.iter().map(|j| j.call.observation()).collect();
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
                let obs = j.call.observation();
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
    for (((job, slot), new), (result, keep)) in jobs.into_iter().zip(taken).zip(news).zip(results) {
        let conn = job.conn;
        let reply = result.and_then(|chunk| {
            let views = slot.episode.last_views()?;
            Ok(Done {
                history: history(chunk.kind, &views),
                chunk,
                call: job.call,
                new_episode: new,
                batch,
            })
        });
        let _ = job.reply.send(reply);
        if keep {
            slots.insert(conn, slot);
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
