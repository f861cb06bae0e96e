//! `cdp run`: start every process of a multi-process run, show its progress,
//! restart what fails and can be restarted, and stop everything at the end.
//!
//! ```text
//! resolve (schema)     -> OUT/config.toml (the whole configuration, checked)
//! start  cdp record -> OUT/run.mcap (runtime.record), and wait until it listens
//!        (restarted, it continues the log in OUT/run.1.mcap, run.2.mcap, ...)
//! start  cdp-learner serve, cdp-labeler run, cdp-actor run x N   (logs in OUT/logs/)
//! loop:  status stream -> one progress line every few seconds; a process silent
//!                         15 s is `busy` if it uses CPU, `STALLED?` if not
//!        a process fails -> restart it (runtime.max_restarts); a learner with
//!                           --restart: its checkpoint and query journal, no label lost
//!        a remote actor id the hub's bridge took over (its owner's liveliness
//!        token gone for network.host_timeout + 15 s) -> run that actor here, at
//!        the incarnation granted; a silent remote labeler is reported
//!        the learner exits 0 -> the others stop on its word; print its table
//!        restarts used up    -> stop the others; the error names the process and its log
//!        Ctrl-C              -> SIGTERM to all, SIGKILL after a grace period
//! end:   the figures of OUT/run.mcap into OUT/plots/ (cdp plot)
//! OUT/processes.json: every process started, its restarts, how it ended, its last status.
//! ```
//!
//! Children run in their own process group, so a Ctrl-C in the terminal
//! reaches only the launcher, which then stops them in order.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::{Inbox, RunIpc};
use cdp_shared::runtime::{stop_requested, ProcessSettings};
use cdp_shared::wire::{self, ActorStatus, BridgeStatus, LabelerStatus, LearnerStatus, RecorderStatus, Status};

use crate::procs::{actor_proc, default_run_id, describe, labeler_proc, resolve_config, stop_all, Proc, Role};

/// What `cdp run` was asked.
#[derive(Debug, Clone)]
pub struct RunArgs {
    pub config: PathBuf,
    pub actors: Option<usize>,
    pub out: PathBuf,
    pub run_id: Option<String>,
    pub sets: Vec<String>,
    /// Seconds between progress lines.
    pub progress_every: f64,
    /// `Some(bind)`: a person answers on the web labeler served there.
    pub human: Option<String>,
}

/// The newest status of each process, for the progress line.
///
/// The progress is a plain line every `--progress-every` seconds, not an
/// indicatif bar, on purpose: `cdp run` is mostly watched through a log (nohup,
/// CI, `tee`), where a redrawn bar is either hidden (no TTY) or a smear of
/// carriage returns, and its line carries a dozen counters from five processes
/// (rates, labels, lag, refusals, stalls) that a bar template would squeeze
/// into one message anyway. Each line stands alone, so `grep` and `tail` work.
#[derive(Default)]
struct Board {
    learner: Option<LearnerStatus>,
    actors: std::collections::BTreeMap<u32, ActorStatus>,
    labeler: Option<LabelerStatus>,
    recorder: Option<RecorderStatus>,
    /// The hub bridge's newest view of the remote actors' owners.
    bridge: Option<BridgeStatus>,
    /// When each process's newest status came, by its name (`learner`, `actor-N`, ...).
    heard: std::collections::BTreeMap<String, Instant>,
    /// Processes gone for good (remote actors taken over here, finished ones): not stalled.
    gone: std::collections::BTreeSet<String>,
    /// Each local process's CPU time, as last sampled.
    cpu: std::collections::BTreeMap<String, CpuSample>,
    /// What each host's actors sent, for runtime.json's `hosts`.
    hosts: crate::hosts::HostBook,
}

/// One process's CPU time at a sample.
#[derive(Debug, Clone, Copy)]
struct CpuSample {
    seconds: f64,
    at: Instant,
    /// Its share of a core since the sample before (none at the first).
    share: Option<f64>,
}

/// A silent process using at least this share of a core is computing (a long
/// reward fit, a discriminator round), not stopped or blocked.
const BUSY_SHARE: f64 = 0.25;

/// Seconds without a process's status after which the progress line says so
/// (a few status periods: runtime.status_every is 1 s by default).
const STALL_AFTER_S: f64 = 15.0;

impl Board {
    fn line(&self, started: Instant, expected_actors: usize) -> String {
        let t = started.elapsed().as_secs_f64();
        let Some(l) = &self.learner else { return format!("[{t:>6.0}s] waiting for the learner") };
        let phase = l.phase.map_or("starting".to_string(), |p| p.to_string());
        let done = l.explore_steps + l.skill_steps;
        let actor_rate: f64 = self.actors.values().map(|a| a.env_steps_per_s).sum();
        let actor_cores: f64 = self.actors.values().map(|a| a.cpu_cores).sum();
        let mut s = format!(
            "[{t:>6.0}s] {phase}: env steps {done}/{} ({:.0}%, {:.0}/s) | updates {} ({:.0}/s, {} threads, {}) | labels {}/{} ({} pending) | policy v{} lag {:.1} | actors {}/{expected_actors} {:.0} steps/s, {:.2} cores",
            l.total_steps,
            100.0 * done as f64 / l.total_steps.max(1) as f64,
            l.env_steps_per_s,
            l.updates,
            l.updates_per_s,
            l.threads,
            l.matmul,
            l.labels_used,
            l.budget,
            l.pending_queries,
            l.policy_version,
            l.policy_lag_mean,
            self.actors.len(),
            actor_rate,
            actor_cores
        );
        if l.batches_lost + l.batches_refused + l.transitions_dropped + l.batches_duplicated + l.batches_fenced > 0 {
            s += &format!(
                " | lost {} refused {} dropped {} duplicated {} fenced {}",
                l.batches_lost, l.batches_refused, l.transitions_dropped, l.batches_duplicated, l.batches_fenced
            );
        }
        if l.queries_resent + l.answers_duplicated > 0 {
            s += &format!(" | queries resent {} answers duplicated {}", l.queries_resent, l.answers_duplicated);
        }
        if l.eval_needed > 0 && l.eval_episodes > 0 {
            s += &format!(" | eval episodes {}/{}", l.eval_episodes, l.eval_needed);
        }
        let (mut busy, mut stalled) = (Vec::new(), Vec::new());
        for (name, t) in self.heard.iter().filter(|(name, t)| !self.gone.contains(*name) && t.elapsed().as_secs_f64() > STALL_AFTER_S) {
            let quiet = t.elapsed().as_secs_f64();
            match self.cpu.get(name).and_then(|c| c.share).filter(|&c| c >= BUSY_SHARE) {
                Some(c) => busy.push(format!("{name} ({quiet:.0} s, {:.0}% of a core)", 100.0 * c)),
                None => stalled.push(format!("{name} ({quiet:.0} s)")),
            }
        }
        if !busy.is_empty() {
            s += &format!(" | busy: no status from {} while it computes", busy.join(", "));
        }
        if !stalled.is_empty() {
            s += &format!(" | STALLED? no status from {}: stopped, or blocked? (see their logs)", stalled.join(", "));
        }
        if let Some(r) = &self.recorder {
            s += &format!(" | log {:.1} MB", r.file_bytes as f64 / 1e6);
            if r.batches_missed > 0 {
                s += &format!(" ({} batches missed)", r.batches_missed);
            }
        }
        s
    }

    /// Sample the CPU time of this host's processes (a silent one that
    /// computes is told apart from a stopped one).
    fn sample_cpu(&mut self, procs: &[Proc]) {
        let now = Instant::now();
        for p in procs {
            let Some(seconds) = p.cpu_seconds() else {
                self.cpu.remove(p.name());
                continue;
            };
            let before = self.cpu.get(p.name()).copied();
            // A sample taken at once after the one before keeps that one's share.
            let share = before.and_then(|b| {
                let wall = now.duration_since(b.at).as_secs_f64();
                if wall > 0.0 { Some(((seconds - b.seconds) / wall).max(0.0)) } else { b.share }
            });
            self.cpu.insert(p.name().to_string(), CpuSample { seconds, at: now, share });
        }
    }

    /// Take one status message; returns whether it was the recorder's.
    fn take(&mut self, status: Result<Status, wire::WireError>) -> bool {
        match status {
            Ok(Status::Learner(l)) => {
                self.heard.insert("learner".into(), Instant::now());
                self.learner = Some(l);
            }
            Ok(Status::Actor(a)) => {
                self.heard.insert(format!("actor-{}", a.actor), Instant::now());
                self.hosts.actor(&a);
                self.actors.insert(a.actor, a);
            }
            Ok(Status::Labeler(l)) => {
                self.heard.insert("labeler".into(), Instant::now());
                self.hosts.labeler(&l);
                if !l.url.is_empty() && self.labeler.as_ref().is_none_or(|old| old.url != l.url) {
                    eprintln!("answer the preference queries at {}", l.url);
                }
                self.labeler = Some(l);
            }
            Ok(Status::Recorder(r)) => {
                self.heard.insert("recorder".into(), Instant::now());
                self.recorder = Some(r);
                return true;
            }
            // A spoke's bridge status crosses too: the hub's alone grants.
            Ok(Status::Bridge(b)) => {
                self.hosts.bridge(&b);
                if b.side == "hub" {
                    self.bridge = Some(b);
                }
            }
            Err(e) => tracing::warn!("unreadable status message: {e}"),
        }
        false
    }
}

/// The parts of a run on other hosts. An actor id whose owner the hub's
/// bridge gave up on (`bridge/owners.rs`: its liveliness token gone for
/// `network.host_timeout` + 15 s, by which time the owner's bridge sends
/// nothing of it) is started here, at the incarnation the book granted the
/// hub, so the run completes; a silent labeler is reported (it may be a
/// person on a web page, which is not ours to replace: `cdp join --labeler`
/// anywhere takes up its queries).
struct Remote {
    actors: Vec<usize>,
    labeler: bool,
    /// Silence after which the labeler's host is reported.
    gone_after: Duration,
    taken: std::collections::BTreeSet<usize>,
    labeler_reported: bool,
}

impl Remote {
    fn new(net: &cdp_shared::network::NetworkConfig) -> Self {
        Self {
            actors: net.remote_actors.clone(),
            labeler: net.remote_labeler,
            gone_after: Duration::from_secs_f64(net.host_timeout + cdp_bridge::owners::TAKEOVER_SLACK_S),
            taken: Default::default(),
            labeler_reported: false,
        }
    }

    /// Start here every remote actor id the hub's bridge now owns; report a
    /// labeler silent for `gone_after`.
    fn take_over(&mut self, board: &Board, common: &dyn Fn(&[&str]) -> Vec<String>, procs: &mut Vec<Proc>, out: &Path) -> Result<()> {
        if let Some(bridge) = &board.bridge {
            for owner in bridge.owners.iter().filter(|o| o.host == bridge.host) {
                let a = owner.actor as usize;
                if !self.actors.contains(&a) || self.taken.contains(&a) {
                    continue;
                }
                tracing::warn!(
                    actor = a,
                    incarnation = owner.incarnation,
                    "a remote actor's host has been away longer than network.host_timeout + 15 s: running the actor on this host from now on"
                );
                let mut p = actor_proc(common, a);
                p.first_incarnation = owner.incarnation;
                p.taken_over = true;
                p.start(out)?;
                procs.push(p);
                self.taken.insert(a);
            }
        }
        let labeler_silent = board.heard.get("labeler").map(Instant::elapsed);
        if self.labeler && !self.labeler_reported && labeler_silent.is_some_and(|s| s >= self.gone_after) {
            tracing::error!(
                silent_s = labeler_silent.unwrap_or_default().as_secs_f64(),
                "the remote labeler's host has been silent longer than network.host_timeout: its queries wait \
                 (and expire after preference.expire_after); start `cdp join --labeler` on any host to answer them"
            );
            self.labeler_reported = true;
        }
        Ok(())
    }
}

/// Start the recorder and wait until it listens (its first status), so no
/// stream's first messages go unrecorded.
fn start_recorder(p: &mut Proc, out: &Path, status: &Inbox<Status>, board: &mut Board) -> Result<()> {
    p.start(out)?;
    let start = Instant::now();
    loop {
        while let Some(s) = status.next()? {
            if board.take(s) {
                return Ok(());
            }
        }
        if let Some(exit) = p.poll()? {
            bail!("the recorder failed to start ({}); the end of {}:\n{}", describe(exit), p.log_path(out).display(), p.log_tail(out, 15));
        }
        if start.elapsed() > Duration::from_secs(30) || stop_requested() {
            p.signal(libc::SIGKILL);
            bail!("the recorder did not start listening within 30 s; see {}", p.log_path(out).display());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Run every process of the run to its end.
pub fn run(args: RunArgs) -> Result<()> {
    cdp_shared::runtime::install_stop_signals();
    let started = Instant::now();
    let out = args.out.clone();
    std::fs::create_dir_all(out.join("logs")).with_context(|| format!("creating {}", out.join("logs").display()))?;
    let mut sets = args.sets.clone();
    if let Some(n) = args.actors {
        sets.push(format!("runtime.actors={n}"));
    }
    let (config, settings) = resolve_config(&args.config, &sets, &out)?;
    let run_id = args.run_id.clone().unwrap_or_else(default_run_id);
    cdp_shared::ipc::check_run_id(&run_id)?;
    // The run's files go on every way out, an early error included (the end removes them too).
    let files = cdp_shared::ipc::RunFilesGuard(run_id.clone());
    let ipc = RunIpc::new(&run_id)?;
    let node = ipc.node("launcher")?;
    let qos = settings.runtime.qos(0, 0);
    let status = ipc.subscribe::<Status>(&node, &qos)?;

    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend(["--config".into(), config.display().to_string(), "--run-id".into(), run_id.clone()]);
        v
    };
    let mut board = Board::default();
    let mut procs = start_processes(&settings, &common, &args, &status, &mut board)?;
    tracing::info!(run = %run_id, actors = settings.runtime.actors, out = %out.display(), "run started; logs in {}", out.join("logs").display());
    let result = watch(&mut procs, &mut board, &status, &settings, &common, &args, started);
    wind_down(&mut procs, &board, result.is_ok(), &settings.network, &out)?;
    // The run's files go with the guard once the launcher's own nodes are gone.
    drop((status, node, ipc));
    drop(files);
    let table = result?;
    eprintln!("{}", board.line(started, settings.runtime.actors));
    if settings.runtime.record {
        // The recorder has finished the log (it stopped on the learner's word): draw it.
        let log = out.join("run.mcap");
        match cdp_figures::plot::plot(&log, &out.join("plots")) {
            Ok(made) => tracing::info!(figures = made.len(), dir = %out.join("plots").display(), "figures drawn from the run log"),
            Err(e) => tracing::warn!("could not draw the figures from {}: {e:#}", log.display()),
        }
    }
    print!("{table}");
    tracing::info!(out = %out.display(), seconds = started.elapsed().as_secs_f64(), "run finished");
    Ok(())
}

/// Start the run's processes on this host: the recorder (waited for, so
/// that the log misses nothing), the hub's bridge across hosts, the learner,
/// the labeler and the actors that no other host runs.
fn start_processes(settings: &ProcessSettings, common: &dyn Fn(&[&str]) -> Vec<String>, args: &RunArgs, status: &Inbox<Status>, board: &mut Board) -> Result<Vec<Proc>> {
    let out = &args.out;
    let mut procs = Vec::new();
    if settings.runtime.record {
        let log = out.join("run.mcap");
        let mut recorder = Proc::new(Role::Recorder, [common(&["record"]), vec!["--out".into(), log.display().to_string()]].concat(), true);
        start_recorder(&mut recorder, out, status, board)?;
        procs.push(recorder);
    }
    let first = procs.len();
    let net = &settings.network;
    if net.enabled() {
        // Across hosts: the hub's bridge, before the processes whose streams it carries.
        procs.push(Proc::new(Role::Bridge, [common(&["bridge", "--side", "hub"]), vec!["--host".into(), cdp_bridge::host_name()]].concat(), true));
    }
    procs.push(Proc::new(Role::Learner, [common(&["serve"]), vec!["--out".into(), out.display().to_string()]].concat(), true));
    if !net.remote_labeler {
        procs.push(labeler_proc(common, args.human.as_deref()));
    }
    for a in (0..settings.runtime.actors).filter(|a| !net.remote_actors.contains(a)) {
        procs.push(actor_proc(common, a));
    }
    for p in procs[first..].iter_mut() {
        p.start(out)?;
    }
    Ok(procs)
}

/// Watch the run until the learner finishes (its evaluation table), a
/// process fails past its restarts, or a stop signal: statuses onto the
/// board, a progress line now and then, restarts, takeovers of remote actors.
fn watch(
    procs: &mut Vec<Proc>,
    board: &mut Board,
    status: &Inbox<Status>,
    settings: &ProcessSettings,
    common: &dyn Fn(&[&str]) -> Vec<String>,
    args: &RunArgs,
    started: Instant,
) -> Result<String> {
    let out = &args.out;
    let mut remote = Remote::new(&settings.network);
    let mut last_line = Instant::now();
    loop {
        if stop_requested() {
            tracing::warn!("interrupted: stopping every process");
            bail!("interrupted");
        }
        while let Some(s) = status.next()? {
            board.take(s);
        }
        if last_line.elapsed().as_secs_f64() >= args.progress_every {
            board.sample_cpu(procs);
            eprintln!("{}", board.line(started, settings.runtime.actors));
            last_line = Instant::now();
        }
        for p in procs.iter_mut() {
            let Some(exit) = p.poll()? else { continue };
            if p.role() == Role::Learner && exit.success() {
                return Ok(p.stdout().to_string());
            }
            if exit.success() {
                // It was told to stop (the learner's last word is on its way to us too).
                tracing::info!(name = %p.name, "finished");
                board.gone.insert(p.name.clone());
                continue;
            }
            p.restart_or_fail(exit, settings.runtime.max_restarts, out)?;
        }
        remote.take_over(board, common, procs, out)?;
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The end of a run: the others stop on the learner's word (given a moment,
/// then made sure; across hosts the hub's bridge repeats the stop until every
/// spoke heard it, for up to network.host_timeout: `bridge/farewell.rs`), then
/// processes.json with each one's last status, and runtime.json's hosts.
fn wind_down(procs: &mut [Proc], board: &Board, finished: bool, net: &cdp_shared::network::NetworkConfig, out: &Path) -> Result<()> {
    let linger = if net.enabled() { net.host_timeout + 5.0 } else { 0.0 };
    let grace = if finished { Duration::from_secs_f64(linger.max(10.0)) } else { Duration::from_secs(3) };
    let wait_start = Instant::now();
    while finished && wait_start.elapsed() < grace && procs.iter().any(Proc::running) {
        for p in procs.iter_mut() {
            p.poll()?;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    stop_all(procs, Duration::from_secs(3))?;
    for p in procs.iter_mut() {
        p.last_status = match p.role() {
            Role::Learner => board.learner.as_ref().and_then(|s| serde_json::to_value(s).ok()),
            Role::Labeler => board.labeler.as_ref().and_then(|s| serde_json::to_value(s).ok()),
            Role::Recorder => board.recorder.as_ref().and_then(|s| serde_json::to_value(s).ok()),
            Role::Actor(a) => board.actors.get(&(a as u32)).and_then(|s| serde_json::to_value(s).ok()),
            Role::Bridge => None,
        };
    }
    if finished {
        add_hosts(&out.join("runtime.json"), board)?;
    }
    let record = out.join("processes.json");
    std::fs::write(&record, serde_json::to_vec_pretty(&procs)?).with_context(|| format!("writing {}", record.display()))
}

/// runtime.json (the learner's) gets `hosts`: per host, its actors' batches
/// sent, taken, lost and duplicated, their policy lag, its bridge's redials,
/// and on the labeler's host the labels sent and taken.
fn add_hosts(path: &Path, board: &Board) -> Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading the learner's {}", path.display()))?;
    let mut runtime: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("reading the learner's {}", path.display()))?;
    // Its intake counts alone: other figures may be NaN, which JSON wrote as null
    // (an exploration return before any episode), and do not read back as f64.
    let intake: Vec<cdp_shared::wire::ActorIntake> =
        serde_json::from_value(runtime["actor_intake"].clone()).with_context(|| format!("the learner's actor_intake in {}", path.display()))?;
    let labels_used = runtime["labels_used"].as_u64().unwrap_or(0);
    runtime["hosts"] = serde_json::to_value(board.hosts.summary(&intake, labels_used))?;
    std::fs::write(path, serde_json::to_vec_pretty(&runtime)?).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A runtime.json whose learner never finished an exploration episode
    /// (its return NaN, written null) still gets its hosts.
    #[test]
    fn hosts_are_added_to_a_runtime_json_with_missing_figures() {
        let path = std::env::temp_dir().join(format!("cdp-runtime-{}.json", std::process::id()));
        let status = LearnerStatus { explore_oracle_return: f64::NAN, actor_intake: vec![cdp_shared::wire::ActorIntake { actor: 0, taken: 3, ..Default::default() }], ..Default::default() };
        let text = serde_json::to_string(&status).unwrap();
        assert!(text.contains("\"explore_oracle_return\":null"), "{text}");
        std::fs::write(&path, text).unwrap();
        add_hosts(&path, &Board::default()).unwrap();
        let back: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back["hosts"][0]["batches_taken"], 3, "{back}");
        std::fs::remove_file(&path).unwrap();
    }

    /// A silent process is told busy or stalled by the CPU it used; a heard one is neither.
    #[test]
    fn a_silent_process_is_busy_while_it_computes_and_stalled_when_it_does_not() {
        let mut board = Board { learner: Some(LearnerStatus::default()), ..Default::default() };
        let long_ago = Instant::now() - Duration::from_secs(40);
        for name in ["learner", "labeler", "actor-0"] {
            board.heard.insert(name.into(), long_ago);
        }
        board.heard.insert("actor-1".into(), Instant::now());
        for (name, share) in [("learner", 0.97), ("labeler", 0.01)] {
            board.cpu.insert(name.into(), CpuSample { seconds: 10.0, at: Instant::now(), share: Some(share) });
        }
        let line = board.line(Instant::now(), 2);
        assert!(line.contains("busy: no status from learner (40 s, 97% of a core) while it computes"), "{line}");
        assert!(line.contains("STALLED? no status from actor-0 (40 s), labeler (40 s)"), "{line}");
        assert!(!line.contains("actor-1 ("), "{line}");
    }

    /// A process's CPU time comes from /proc and grows while it computes.
    #[test]
    fn cpu_time_is_read_from_proc_and_grows_while_computing() {
        let me = std::process::id();
        let before = cdp_shared::runtime::cpu_seconds_of(me).expect("this process's CPU time");
        // Compute until /proc shows 0.1 s more (a loaded machine may give this thread little of a core).
        let start = Instant::now();
        let mut x = 0u64;
        let mut after = before;
        while after - before < 0.1 && start.elapsed() < Duration::from_secs(30) {
            for _ in 0..100_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            after = cdp_shared::runtime::cpu_seconds_of(me).unwrap();
        }
        assert!(after - before >= 0.1, "30 s of a busy loop showed {} CPU seconds", after - before);
        assert_eq!(cdp_shared::runtime::cpu_seconds_of(u32::MAX), None, "no such process");
    }
}
