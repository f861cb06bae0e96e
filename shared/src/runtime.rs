//! What the processes of a multi-process run share besides the wire: the
//! `[runtime]` table, the part of a run's config file every process reads,
//! how a process reports its status and events, and the stop signal.

use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::{ensure, ensure_range, overlay, ConfigError};
use crate::env::EnvConfig;
use crate::ipc::{Backpressure, Outbox, Qos, RunIpc, Service};
use crate::wire::{Event, Status};
use iceoryx2::prelude::Node;
use crate::teacher::TeacherConfig;

/// `[runtime]`: how a multi-process run (`cdp run`) is laid out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Actor processes.
    pub actors: usize,
    /// Environments each actor steps together (one policy call for all).
    pub envs_per_actor: usize,
    /// Env steps of each env in one transition batch.
    pub batch_steps: usize,
    /// Batches queued per actor at the learner before backpressure applies.
    pub queue_batches: usize,
    /// block (actors wait for the learner) or drop_oldest (actors never wait; losses are counted).
    pub backpressure: Backpressure,
    /// SAC updates between two policy publishes.
    pub policy_every: u64,
    /// Seconds between status messages of each process.
    pub status_every: f64,
    /// Times the launcher restarts a failed actor, labeler or learner (each) before giving up.
    pub max_restarts: usize,
    /// Start the recorder: every stream of the run into OUT/run.mcap.
    pub record: bool,
    /// The recorder keeps the full policy weights of every this-many-th
    /// version (and the first of each phase, and the last); every version's
    /// number and checksum are always kept.
    pub record_weights_every: u64,
    /// Seconds between two flushes of the log (a closed chunk each): what a
    /// killed recorder can lose.
    pub record_flush_every: f64,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            actors: 2,
            envs_per_actor: 1,
            batch_steps: 10,
            queue_batches: 8,
            backpressure: Backpressure::Block,
            policy_every: 50,
            status_every: 1.0,
            max_restarts: 5,
            record: true,
            record_weights_every: 50,
            record_flush_every: 2.0,
        }
    }
}

impl RuntimeConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, v, lo, hi) in [
            ("runtime.actors", self.actors, 1, 64),
            ("runtime.envs_per_actor", self.envs_per_actor, 1, 4096),
            ("runtime.batch_steps", self.batch_steps, 1, 100_000),
            ("runtime.queue_batches", self.queue_batches, 1, 4096),
        ] {
            ensure_range(name, v, lo, hi)?;
        }
        ensure(self.policy_every >= 1, "runtime.policy_every", self.policy_every, "must be at least 1")?;
        for (name, v) in [("runtime.status_every", self.status_every), ("runtime.record_flush_every", self.record_flush_every)] {
            ensure(v.is_finite() && v > 0.0, name, v, "must be a positive number of seconds")?;
        }
        ensure(self.record_weights_every >= 1, "runtime.record_weights_every", self.record_weights_every, "must be at least 1")
    }

    /// Transitions in one batch.
    pub fn batch_transitions(&self) -> usize {
        self.envs_per_actor * self.batch_steps
    }

    /// Service sizes for batches of `batch_words` f32 and policies up to `policy_words`.
    pub fn qos(&self, batch_words: usize, policy_words: usize) -> Qos {
        Qos { actors: self.actors, queue_batches: self.queue_batches, backpressure: self.backpressure, batch_words, policy_words }
    }
}

/// The part of a run's config file every process reads, parsed by one
/// function ([`ProcessSettings::from_table`]) for all of them: the learner's
/// whole configuration takes these tables from it, so no process can read
/// them with other defaults or rules. The learner and the launcher validate
/// the whole file (unknown fields and impossible values refused); actors and
/// the labeler only pick these tables.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessSettings {
    /// `[env]`: which environment (default: nav2d with its defaults).
    pub env: EnvConfig,
    /// K, the number of skills (default 10).
    pub skills: usize,
    /// Seed of every generator (default 0).
    pub seed: u64,
    pub runtime: RuntimeConfig,
    pub teacher: TeacherConfig,
    pub network: crate::network::NetworkConfig,
}

impl ProcessSettings {
    /// Read the tables of `path` this process needs.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the run configuration {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The same from a configuration's text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let table: toml::Table = toml::from_str(text).with_context(|| format!("parsing the run configuration {origin}"))?;
        Self::from_table(&table, origin)
    }

    /// K when a configuration names none.
    pub const DEFAULT_SKILLS: usize = 10;

    /// The top-level keys of a configuration these settings hold.
    pub const KEYS: [&'static str; 6] = ["env", "skills", "seed", "runtime", "teacher", "network"];

    /// These settings from a parsed configuration (its other keys are not
    /// looked at): each table overlaid on its defaults, then checked.
    pub fn from_table(table: &toml::Table, origin: &str) -> Result<Self> {
        let inside = || format!("in the run configuration {origin}");
        let value = |key: &str| table.get(key).cloned();
        let sub = |key: &str| -> Result<Option<toml::Table>> {
            match value(key) {
                None => Ok(None),
                Some(toml::Value::Table(t)) => Ok(Some(t)),
                Some(other) => bail!("{key} = {other} is not a table [{key}] ({})", inside()),
            }
        };
        let env = match value("env") {
            Some(v) => v.try_into().with_context(|| format!("in [env] ({})", inside()))?,
            None => EnvConfig::by_name("nav2d").expect("nav2d exists"),
        };
        let number = |key: &str, default: u64| -> Result<u64> {
            value(key).map_or(Ok(default), |v| v.clone().try_into().with_context(|| format!("{key} = {v} must be a whole number ({})", inside())))
        };
        let s = Self {
            env,
            skills: number("skills", Self::DEFAULT_SKILLS as u64)? as usize,
            seed: number("seed", 0)?,
            runtime: overlay(RuntimeConfig::default(), sub("runtime")?, "runtime").with_context(inside)?,
            // Whole, not overlaid: its optional typical_return has no default to overlay on.
            teacher: sub("teacher")?.map_or(Ok(TeacherConfig::default()), |t| t.try_into().with_context(|| format!("in [teacher] ({})", inside())))?,
            network: overlay(crate::network::NetworkConfig::default(), sub("network")?, "network").with_context(inside)?,
        };
        s.env.validate().with_context(inside)?;
        ensure(s.skills >= 1, "skills", s.skills, "must be at least 1").with_context(inside)?;
        s.teacher.validate().with_context(inside)?;
        s.runtime.validate().with_context(inside)?;
        s.network.validate(s.runtime.actors).with_context(inside)?;
        Ok(s)
    }
}

/// How long a polling loop sleeps after a turn that found nothing to do:
/// from [`IdleBackoff::MIN`], doubling while it stays idle up to a cap, and
/// back to the minimum as soon as work arrives. An idle process then wakes a
/// few hundred times a second instead of two thousand, which on a machine
/// the learner's threads keep busy is time given back to them.
#[derive(Debug, Clone)]
pub struct IdleBackoff {
    next: std::time::Duration,
    max: std::time::Duration,
}

impl IdleBackoff {
    pub const MIN: std::time::Duration = std::time::Duration::from_micros(500);

    pub fn new(max: std::time::Duration) -> Self {
        Self { next: Self::MIN, max: max.max(Self::MIN) }
    }

    /// The sleep the next idle turn takes.
    pub fn next(&self) -> std::time::Duration {
        self.next
    }

    /// End a loop turn: sleep if it did no work.
    pub fn turn(&mut self, worked: bool) {
        if worked {
            self.next = Self::MIN;
        } else {
            std::thread::sleep(self.next);
            self.next = (self.next * 2).min(self.max);
        }
    }
}

/// CPU seconds (user + system) this process has used so far.
pub fn process_cpu_seconds() -> f64 {
    // SAFETY: getrusage writes one rusage struct; RUSAGE_SELF is always valid.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return 0.0;
    }
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}

/// CPU seconds (user + system) process `pid` has used, from /proc/PID/stat;
/// `None` when there is no such process or /proc cannot tell.
pub fn cpu_seconds_of(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat.get(stat.rfind(')')? + 2..)?.split(' ').collect();
    // utime and stime: fields 14 and 15 of proc_pid_stat(5), 12 and 13 after the name.
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    // SAFETY: sysconf reads a constant of the system.
    let per_second = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (per_second > 0).then(|| ticks / per_second as f64)
}

/// How a process reports: its status on the status stream, events (rounds,
/// evaluation) and its captured warnings on the events stream.
pub struct Reporter {
    process: String,
    status: Outbox<Status>,
    events: Outbox<Event>,
}

impl Reporter {
    pub fn new(ipc: &RunIpc, node: &Node<Service>, qos: &Qos, process: &str) -> Result<Self> {
        Ok(Self {
            process: process.to_string(),
            status: ipc.publisher(node, qos)?,
            events: ipc.publisher(node, qos)?,
        })
    }

    /// Send a status, and the warnings logged since the last one.
    pub fn status(&self, status: &Status) -> Result<()> {
        self.status.send(status)?;
        self.warnings()
    }

    pub fn event(&self, event: &Event) -> Result<()> {
        self.events.send(event)
    }

    /// Send the warnings and errors logged since the last call.
    pub fn warnings(&self) -> Result<()> {
        for mut line in crate::logging::take_captured() {
            line.process.clone_from(&self.process);
            self.event(&Event::Log(line))?;
        }
        Ok(())
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_stop_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Turn SIGINT and SIGTERM into a flag ([`stop_requested`]) so a process
/// finishes its loop and drops its iceoryx2 ports instead of dying mid-write.
pub fn install_stop_signals() {
    // SAFETY: the handler only stores into an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_stop_signal as extern "C" fn(libc::c_int) as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_stop_signal as extern "C" fn(libc::c_int) as libc::sighandler_t);
    }
}

/// A stop signal arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

#[cfg(test)]
mod tests {
    use super::IdleBackoff;
    use std::time::Duration;

    #[test]
    fn idle_turns_sleep_longer_up_to_the_cap_and_work_resets() {
        let mut b = IdleBackoff::new(Duration::from_millis(2));
        let seen: Vec<Duration> = (0..4)
            .map(|_| {
                let d = b.next();
                b.turn(false);
                d
            })
            .collect();
        assert_eq!(seen, [500, 1000, 2000, 2000].map(Duration::from_micros));
        b.turn(true);
        assert_eq!(b.next(), IdleBackoff::MIN);
    }
}
