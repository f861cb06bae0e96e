//! The recorder process: subscribes to every stream of a run and writes each
//! message to the run log as it arrives.
//!
//! ```text
//! start:  open every stream, write the channels and the run's configuration,
//!         send a recorder status (the launcher waits for it before starting the rest)
//! loop:   drain transitions, policy, control, queries, labels, status, events -> the log
//!         every runtime.record_flush_every s: close the chunk (a kill loses at most this)
//!         every runtime.status_every s: a recorder status (rates, bytes, gaps)
//! end:    control says stop (then 1 s more for the last words), or SIGTERM/SIGINT:
//!         drain, keep the last policy weights, write the summary; started
//!         alone and the run's last process, remove the run's iceoryx2 files
//! ```
//!
//! Transitions are never dropped by the recorder: with `backpressure = block`
//! an actor waits for the slowest subscriber, the recorder included; with
//! `drop_oldest` a batch overwritten before the recorder took it shows as a
//! gap in its actor's sequence numbers and is counted (`batches_missed`).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use cdp_shared::ipc::{Inbox, Message, RunIpc, Stream};
use cdp_shared::runtime::{stop_requested, ProcessSettings, Reporter};
use cdp_shared::wire::{self, Control, Event, LabelerMsg, LogRecord, PolicyHeader, Query, RecorderStatus, Status};
use serde::Serialize;

use super::write::{now_ns, LogWriter, RunInfo};
use super::{PolicyInfo, Topic};

/// What `cdp record` was asked.
#[derive(Debug, Clone)]
pub struct RecordArgs {
    pub config: PathBuf,
    pub run_id: String,
    /// The log (its first segment).
    pub out: PathBuf,
    /// The segment to write: 0 `out` itself, n `out`'s `STEM.n.EXT`.
    pub segment: u32,
}

/// Seconds the recorder keeps listening after the learner said stop.
const LINGER: Duration = Duration::from_secs(1);

fn json<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("wire types serialise to JSON")
}

/// Which policy versions keep their full weights.
struct WeightsKeeper {
    every: u64,
    last_phase: Option<u32>,
    /// The newest weights not written yet (written at the end).
    pending: Option<Vec<u8>>,
}

impl WeightsKeeper {
    fn keep(&mut self, header: &PolicyHeader) -> bool {
        let first_of_phase = self.last_phase != Some(header.phase);
        self.last_phase = Some(header.phase);
        first_of_phase || header.version % self.every == 0
    }
}

/// The recorder's counters.
#[derive(Default)]
struct Counters {
    /// Next expected seq per (actor, incarnation).
    next_seq: HashMap<(u32, u32), u64>,
    batches_missed: u64,
    undecodable: u64,
}

impl Counters {
    /// `continued`: an earlier segment's recorder saw the batches before, so
    /// each sequence counts from the first batch seen here.
    fn batch(&mut self, actor: u32, incarnation: u32, seq: u64, continued: bool) {
        let next = self.next_seq.entry((actor, incarnation)).or_insert(if continued { seq } else { 0 });
        if seq > *next {
            self.batches_missed += seq - *next;
        }
        *next = seq + 1;
    }
}

pub fn run(args: RecordArgs) -> Result<()> {
    cdp_shared::runtime::install_stop_signals();
    let settings = ProcessSettings::from_file(&args.config)?;
    let rt = &settings.runtime;
    let config = std::fs::read_to_string(&args.config).with_context(|| format!("reading {}", args.config.display()))?;
    let qos = rt.qos(0, 0);
    // Started alone, the recorder may be the run's last process: then nothing else removes the run's files.
    let _files = cdp_shared::ipc::run_files_guard_if_alone(&args.run_id);
    let ipc = RunIpc::new(&args.run_id)?;
    let node = ipc.node("recorder")?;
    let ends = Ends::open(&ipc, &node, &qos, rt.queue_batches)?;
    let report = Reporter::new(&ipc, &node, &qos, "recorder")?;
    let mut log = open_log(&args, config)?;

    let mut keeper = WeightsKeeper { every: rt.record_weights_every, last_phase: None, pending: None };
    let mut counters = Counters::default();
    let (flush_every, status_every) = (Duration::from_secs_f64(rt.record_flush_every), Duration::from_secs_f64(rt.status_every));
    let (mut last_flush, mut last_status) = (Instant::now(), Instant::now() - status_every);
    let mut period = (0u64, 0u64); // messages and bytes since the last status
    let mut stop_at: Option<Instant> = None;
    // Idle, the recorder wakes every few ms, not every 0.5 ms (the queues hold
    // runtime.queue_batches batches per actor, far more than a few ms of a run).
    let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(4));
    loop {
        let before = (log.messages(), log.data_bytes());
        ends.drain(&mut log, &mut counters, &mut keeper, args.segment > 0, &mut stop_at)?;
        let (msgs, bytes) = (log.messages() - before.0, log.data_bytes() - before.1);
        (period.0, period.1) = (period.0 + msgs, period.1 + bytes);

        let ending = stop_requested() || stop_at.is_some_and(|t| Instant::now() >= t);
        if last_flush.elapsed() >= flush_every || ending {
            log.flush()?;
            last_flush = Instant::now();
        }
        if last_status.elapsed() >= status_every || ending {
            let status = Status::Recorder(recorder_status(&log, &counters, period, last_status.elapsed().as_secs_f64()));
            write_status(&mut log, &status)?;
            report.status(&status)?;
            period = (0, 0);
            last_status = Instant::now();
        }
        if ending {
            break;
        }
        idle.turn(msgs > 0);
    }
    if let Some(record) = keeper.pending.take() {
        log.write(Topic::PolicyWeights, now_ns(), &record)?;
    }
    let (messages, missed) = (log.messages(), counters.batches_missed);
    log.finish()?;
    if missed > 0 {
        tracing::warn!(missed, "transition batches were overwritten before the recorder took them (drop_oldest)");
    }
    tracing::info!(messages, out = %args.out.display(), "run log finished");
    Ok(())
}

/// The log's segment `args.segment` of `args.out`, created with the run's
/// id and configuration; a new log (segment 0) removes the later segments of
/// an earlier run in that folder.
fn open_log(args: &RecordArgs, config: String) -> Result<LogWriter> {
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    if args.segment == 0 {
        for old in super::segments(&args.out).iter().skip(1) {
            std::fs::remove_file(old).with_context(|| format!("removing {}, a segment of an earlier log", old.display()))?;
        }
    }
    let out = super::segment_path(&args.out, args.segment);
    let log = LogWriter::create(&out, &RunInfo { run_id: args.run_id.clone(), config })?;
    tracing::info!(run = %args.run_id, out = %out.display(), segment = args.segment, "recording");
    Ok(log)
}

/// The recorder's status: its totals, and the rates of `period` (messages,
/// bytes) over `secs`.
fn recorder_status(log: &LogWriter, counters: &Counters, period: (u64, u64), secs: f64) -> RecorderStatus {
    let secs = secs.max(1e-9);
    RecorderStatus {
        pid: std::process::id(),
        messages: log.messages(),
        data_bytes: log.data_bytes(),
        file_bytes: std::fs::metadata(log.path()).map_or(0, |m| m.len()),
        messages_per_s: period.0 as f64 / secs,
        data_mb_per_s: period.1 as f64 / secs / 1e6,
        batches_missed: counters.batches_missed,
        undecodable: counters.undecodable,
    }
}

/// The recorder's reading end of every stream.
struct Ends {
    transitions: cdp_shared::ipc::BatchIn,
    policy: cdp_shared::ipc::PolicyIn,
    control: Inbox<Control>,
    queries: Inbox<Query>,
    labels: Inbox<LabelerMsg>,
    status: Inbox<Status>,
    events: Inbox<Event>,
}

impl Ends {
    fn open(ipc: &RunIpc, node: &cdp_shared::ipc::Node<cdp_shared::ipc::Service>, qos: &cdp_shared::ipc::Qos, queue_batches: usize) -> Result<Self> {
        Ok(Self {
            transitions: ipc.batch_subscriber(node, qos, Some(queue_batches))?,
            policy: ipc.policy_subscriber(node, qos)?,
            control: ipc.subscribe(node, qos)?,
            queries: ipc.subscribe(node, qos)?,
            labels: ipc.subscribe(node, qos)?,
            status: ipc.subscribe(node, qos)?,
            events: ipc.subscribe(node, qos)?,
        })
    }

    /// Write what waits on every stream; a stop on control sets `stop_at`
    /// (LINGER on). `continued`: a later segment, whose first batch of each
    /// actor continues the sequence numbers of the segment before.
    fn drain(&self, log: &mut LogWriter, counters: &mut Counters, keeper: &mut WeightsKeeper, continued: bool, stop_at: &mut Option<Instant>) -> Result<()> {
        while let Some(s) = self.transitions.receive()? {
            let h = *s.header();
            counters.batch(h.actor, h.incarnation, h.seq, continued);
            log.write(Topic::Transitions, now_ns(), &h.record(s.payload()))?;
        }
        while let Some(s) = self.policy.receive()? {
            let h = *s.header();
            let keep = keeper.keep(&h);
            let t = now_ns();
            log.write(Topic::Policy, t, &json(&PolicyInfo::of(&h, s.payload().len(), keep)))?;
            let record = h.record(s.payload());
            if keep {
                log.write(Topic::PolicyWeights, t, &record)?;
                keeper.pending = None;
            } else {
                keeper.pending = Some(record);
            }
        }
        while let Some(c) = self.control.next()? {
            match c {
                Ok(c) => {
                    log.write(Topic::Control, now_ns(), &json(&c))?;
                    if c.stop && stop_at.is_none() {
                        *stop_at = Some(Instant::now() + LINGER);
                    }
                }
                Err(e) => undecodable(counters, Stream::Control, &e),
            }
        }
        record_all(&self.queries, Topic::Queries, log, counters)?;
        record_all(&self.labels, Topic::Labels, log, counters)?;
        while let Some(st) = self.status.next()? {
            match st {
                // Its own status is written where it is made (the last one never comes back).
                Ok(Status::Recorder(r)) if r.pid == std::process::id() => {}
                Ok(st) => write_status(log, &st)?,
                Err(e) => undecodable(counters, Stream::Status, &e),
            }
        }
        while let Some(e) = self.events.next()? {
            match e {
                Ok(e) => write_event(log, &e)?,
                Err(e) => undecodable(counters, Stream::Events, &e),
            }
        }
        Ok(())
    }
}

/// Write every waiting message of `inbox` to `topic` as JSON; count those that do not decode.
fn record_all<T: Message>(inbox: &Inbox<T>, topic: Topic, log: &mut LogWriter, counters: &mut Counters) -> Result<()> {
    while let Some(m) = inbox.next()? {
        match m {
            Ok(m) => log.write(topic, now_ns(), &json(&m))?,
            Err(e) => undecodable(counters, T::STREAM, &e),
        }
    }
    Ok(())
}

fn write_status(log: &mut LogWriter, status: &Status) -> Result<()> {
    let (topic, body) = match status {
        Status::Learner(s) => (Topic::StatusLearner, json(s)),
        Status::Actor(s) => (Topic::StatusActor, json(s)),
        Status::Labeler(s) => (Topic::StatusLabeler, json(s)),
        Status::Recorder(s) => (Topic::StatusRecorder, json(s)),
        Status::Bridge(s) => (Topic::StatusBridge, json(s)),
    };
    log.write(topic, now_ns(), &body)
}

fn write_event(log: &mut LogWriter, event: &Event) -> Result<()> {
    let (topic, body) = match event {
        Event::RewardRound(e) => (Topic::RewardRound, json(e)),
        Event::Discovery(e) => (Topic::Discovery, json(e)),
        Event::Region(e) => (Topic::Region, json(e)),
        // The report itself, so a reader sees eval.json's fields directly.
        Event::Evaluation(e) => (Topic::Evaluation, e.json.as_bytes().to_vec()),
        Event::Log(e) => (Topic::Log, json(e)),
        Event::Expired(e) => (Topic::Expired, json(e)),
    };
    log.write(topic, now_ns(), &body)
}

fn undecodable(counters: &mut Counters, stream: Stream, e: &wire::WireError) {
    counters.undecodable += 1;
    if counters.undecodable <= 5 {
        tracing::warn!(stream = stream.name(), "not recorded: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::Phase;

    #[test]
    fn gaps_in_sequence_numbers_are_counted_per_actor_and_incarnation() {
        let mut c = Counters::default();
        for (actor, inc, seq) in [(0, 0, 0), (0, 0, 1), (0, 0, 4), (1, 0, 0), (0, 1, 0), (0, 1, 2)] {
            c.batch(actor, inc, seq, false);
        }
        assert_eq!(c.batches_missed, 2 + 1);
        // A recorder continuing a log counts from the first batch it sees, not from 0.
        let mut later = Counters::default();
        for seq in [500, 501, 503] {
            later.batch(0, 0, seq, true);
        }
        assert_eq!(later.batches_missed, 1);
    }

    #[test]
    fn weights_are_kept_at_the_first_of_each_phase_and_every_nth() {
        let mut k = WeightsKeeper { every: 3, last_phase: None, pending: None };
        let h = |version, phase: Phase| PolicyHeader { version, phase: phase.code(), ..PolicyHeader::default() };
        let kept: Vec<u64> = [(1, Phase::Exploration), (2, Phase::Exploration), (3, Phase::Exploration), (4, Phase::Exploration), (5, Phase::SkillLearning), (6, Phase::SkillLearning), (7, Phase::SkillLearning)]
            .into_iter()
            .filter(|&(v, p)| k.keep(&h(v, p)))
            .map(|(v, _)| v)
            .collect();
        assert_eq!(kept, vec![1, 3, 5, 6]);
    }
}
