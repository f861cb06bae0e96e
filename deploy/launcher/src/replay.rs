//! `cdp replay run.mcap`: train a new learner offline from a run log.
//!
//! ```text
//! the recorded configuration (or --config, with --set) -> resolved (schema) -> OUT/config.toml
//! refuse it if it cannot learn from these transitions: [env] or skills differ (named)
//! start cdp-learner serve on a fresh run id
//! loop over /transitions in file order:
//!     wait until the learner is in the batch's phase (as an actor would act in it);
//!     a batch of a phase the learner has left is skipped; publish it (sequence numbers renumbered)
//!     at --speed recorded, no sooner than its recorded time
//!   meanwhile, the replay labeler answers the learner's queries with the recorded labels
//! evaluation: the recorded episodes were the old policy's, so N fresh actors roll out the new one
//! the learner writes OUT/eval.json; its table is printed
//! ```
//!
//! The replay labeler answers a query with the label recorded for the same
//! pair of segments (either way round, the answer flipped for a swapped
//! pair). A learner fed the same transitions in the same order asks the same
//! queries; if one is new (answers arrived at other times than in the
//! recorded run, so a round fitted on other labels), it gets the label of
//! the recorded pair nearest to it (mean squared difference of the
//! segments' observations), and the summary says how many did.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::ipc::{Inbox, Outbox, RunIpc};
use cdp_shared::runtime::{stop_requested, ProcessSettings};
use cdp_shared::wire::{BatchHeader, BatchLayout, Control, LabelerMsg, LogRecord, Phase, Query, Status};
use cdp_shared::teacher::Answer;

use cdp_runlog::read::scan;
use cdp_runlog::{Topic, RUN_METADATA};
use crate::procs::{self, describe, Proc, Role};

/// After the last batch, a learner that has taken every step fed to it in
/// its phase and stays put this long (not evaluating) is starved: the log
/// held fewer steps than its schedule.
const STARVED: Duration = Duration::from_secs(5);
/// The same for a learner that has not reported taking them all (a long
/// round may be running).
const STARVED_UNSURE: Duration = Duration::from_secs(120);
/// Status periods without a learner status after which it counts as busy
/// (in a round, which sends no status), not idle: the starvation clock
/// starts again when it reports next.
const BUSY_PERIODS: f64 = 2.5;

/// How fast the transitions go out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Speed {
    /// As fast as the learner takes them (it sets the pace through backpressure).
    Max,
    /// No sooner than they were recorded, relative to the first.
    Recorded,
}

#[derive(Debug, Clone)]
pub struct ReplayArgs {
    pub log: PathBuf,
    pub config: Option<PathBuf>,
    pub sets: Vec<String>,
    pub out: PathBuf,
    pub speed: Speed,
}

/// What a replay did, printed at its end.
#[derive(Debug, Default)]
struct Tally {
    replayed: u64,
    skipped: u64,
    exact: u64,
    nearest: u64,
    nearest_distance: f64,
    unanswered: u64,
}

/// The recorded labels: each recorded query with the answer it got.
struct Labels {
    pairs: Vec<(Query, Answer)>,
}

impl Labels {
    /// The recorded answer for `q`, and the distance of the pair it came from (0: the same pair).
    fn answer(&self, q: &Query) -> Option<(Answer, f64)> {
        let dist = |a: &[f32], b: &[f32]| -> f64 {
            if a.len() != b.len() {
                return f64::INFINITY;
            }
            a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>() / a.len().max(1) as f64
        };
        self.pairs
            .iter()
            .flat_map(|(r, ans)| {
                let same = dist(&q.left.obs, &r.left.obs) + dist(&q.right.obs, &r.right.obs);
                let swapped = dist(&q.left.obs, &r.right.obs) + dist(&q.right.obs, &r.left.obs);
                [(*ans, same), (ans.flipped(), swapped)]
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// Refuse a learner configuration that cannot learn from the recorded
/// transitions and labels, naming every difference that matters.
pub fn check_compatible(recorded: &toml::Table, learner: &toml::Table) -> Result<()> {
    let mut diffs = Vec::new();
    for key in ["env", "skills"] {
        let (a, b) = (recorded.get(key), learner.get(key));
        if a == b {
            continue;
        }
        match (a.and_then(|v| v.as_table()), b.and_then(|v| v.as_table())) {
            (Some(ta), Some(tb)) => {
                let fields: std::collections::BTreeSet<&String> = ta.keys().chain(tb.keys()).collect();
                for f in fields {
                    if ta.get(f) != tb.get(f) {
                        diffs.push(format!("{key}.{f}: recorded {}, learner {}", show(ta.get(f)), show(tb.get(f))));
                    }
                }
            }
            _ => diffs.push(format!("{key}: recorded {}, learner {}", show(a), show(b))),
        }
    }
    if !diffs.is_empty() {
        bail!("this learner cannot train on the log (its transitions and labels come from another environment or skill count): {}", diffs.join("; "));
    }
    Ok(())
}

fn show(v: Option<&toml::Value>) -> String {
    v.map_or("(unset)".into(), |v| v.to_string())
}

struct Labeler<'a> {
    labels: &'a Labels,
    queries: Inbox<Query>,
    out: Outbox<LabelerMsg>,
}

impl Labeler<'_> {
    /// Answer every query waiting.
    fn answer(&self, tally: &mut Tally) -> Result<()> {
        while let Some(q) = self.queries.next()? {
            let q = q.context("a query from the learner")?;
            let answer = match self.labels.answer(&q) {
                Some((a, d)) if d == 0.0 => {
                    tally.exact += 1;
                    a
                }
                Some((a, d)) => {
                    tally.nearest += 1;
                    tally.nearest_distance += d;
                    a
                }
                None => {
                    tally.unanswered += 1;
                    Answer::Skip
                }
            };
            self.out.send(&LabelerMsg::Answer { query: q.id, answer }).with_context(|| format!("answering query {}", q.id))?;
        }
        Ok(())
    }
}

pub fn run(args: ReplayArgs) -> Result<()> {
    cdp_shared::runtime::install_stop_signals();
    std::fs::create_dir_all(args.out.join("logs")).with_context(|| format!("creating {}", args.out.join("logs").display()))?;
    let (recorded_text, labels) = recorded(&args)?;

    // The learner's configuration, checked against the recorded one.
    let recorded_path = args.out.join("recorded_config.toml");
    std::fs::write(&recorded_path, &recorded_text).with_context(|| format!("writing {}", recorded_path.display()))?;
    let (config, settings) = procs::resolve_config(args.config.as_deref().unwrap_or(&recorded_path), &args.sets, &args.out)?;
    let config_text = std::fs::read_to_string(&config).with_context(|| format!("reading {}", config.display()))?;
    let table = |text: &str, what: &str| -> Result<toml::Table> { toml::from_str(text).with_context(|| format!("parsing {what}")) };
    check_compatible(&table(&recorded_text, "the recorded configuration")?, &table(&config_text, "the learner's configuration")?)?;
    let recorded = ProcessSettings::from_toml(&recorded_text, "the recorded configuration")?;

    // The run's services, then the learner.
    let run_id = procs::default_run_id();
    // The run is this replay's own: its iceoryx2 files go with it, on every way out.
    let _files = cdp_shared::ipc::RunFilesGuard(run_id.clone());
    let ipc = RunIpc::new(&run_id)?;
    let node = ipc.node("replayer")?;
    let spec = recorded.env.spec().context("the recorded env's shapes")?;
    let words = BatchLayout::for_run(&recorded.runtime, &spec).words();
    let qos = settings.runtime.qos(words, 0);
    let labeler = Labeler { labels: &labels, queries: ipc.subscribe(&node, &qos)?, out: ipc.publisher(&node, &qos)? };
    labeler.out.send(&LabelerMsg::Hello { labeler: format!("replay of {}", args.log.display()) })?;
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend(["--config".into(), config.display().to_string(), "--run-id".into(), run_id.clone()]);
        v
    };
    let mut learner = Proc::new(Role::Learner, [common(&["serve"]), vec!["--out".into(), args.out.display().to_string()]].concat(), false);
    learner.start(&args.out)?;
    tracing::info!(run = %run_id, log = %args.log.display(), out = %args.out.display(), "replaying into a new learner");

    let mut replay = Replay {
        args: &args,
        settings: &settings,
        common: &common,
        words,
        publisher: ipc.batch_publisher(&ipc.transitions(&node, &qos)?, &qos)?,
        control: ipc.subscribe::<Control>(&node, &qos)?,
        status: ipc.subscribe::<Status>(&node, &qos)?,
        labeler,
        learner,
        actors: Vec::new(),
        tally: Tally::default(),
        phase: None,
        next_seq: BTreeMap::new(),
        fed: BTreeMap::new(),
    };
    // Every way out, an error or Ctrl-C too, stops the learner and the actors,
    // so that none outlives the replay (and the run's files go with it).
    let result = replay.feed().and_then(|()| replay.evaluate());
    let stopped = procs::stop_all(&mut replay.actors, Duration::from_secs(5)).and_then(|()| procs::stop_all(std::slice::from_mut(&mut replay.learner), Duration::from_secs(5)));
    result?;
    stopped?;
    print!("{}", replay.learner.stdout());
    let tally = &replay.tally;
    let nearest = if tally.nearest > 0 { format!(", mean squared distance {:.4}", tally.nearest_distance / tally.nearest as f64) } else { String::new() };
    eprintln!(
        "replay: {} batches replayed, {} of left phases skipped; queries answered from the log: {} the same pair, {} the nearest recorded pair{nearest}, {} with no recorded label (skipped)",
        tally.replayed, tally.skipped, tally.exact, tally.nearest, tally.unanswered
    );
    Ok(())
}

/// The log's recorded configuration (its text) and its labels (each answered
/// query with its answer).
fn recorded(args: &ReplayArgs) -> Result<(String, Labels)> {
    let mut recorded_config = None;
    let (mut queries, mut answers) = (BTreeMap::<u64, Query>::new(), BTreeMap::<u64, Answer>::new());
    let end = scan(&args.log, |m| {
        match Topic::from_name(m.topic) {
            Some(Topic::Queries) => {
                let q: Query = serde_json::from_slice(m.data).context("a recorded query")?;
                queries.insert(q.id, q);
            }
            Some(Topic::Labels) => {
                if let LabelerMsg::Answer { query, answer } = serde_json::from_slice(m.data).context("a recorded label")? {
                    answers.insert(query, answer);
                }
            }
            _ => {}
        }
        Ok(true)
    })?;
    if let Some(w) = end.warning(&args.log) {
        tracing::warn!("{w}");
    }
    if let Some(meta) = end.metadata.get(RUN_METADATA) {
        recorded_config = meta.get("config").cloned();
    }
    let recorded_text = recorded_config.with_context(|| format!("{} has no recorded configuration (metadata {RUN_METADATA})", args.log.display()))?;
    let labels = Labels { pairs: answers.iter().filter_map(|(id, a)| queries.remove(id).map(|q| (q, *a))).collect() };
    tracing::info!(labels = labels.pairs.len(), "recorded labels");
    Ok((recorded_text, labels))
}

/// A replay under way: the new learner, the replayer's ends (an actor's
/// transitions, a labeler answering from the log), and what it has fed.
struct Replay<'a> {
    args: &'a ReplayArgs,
    settings: &'a ProcessSettings,
    common: &'a dyn Fn(&[&str]) -> Vec<String>,
    /// The run's batch size in words (a larger recorded batch is refused).
    words: usize,
    publisher: cdp_shared::ipc::BatchOut,
    control: Inbox<Control>,
    status: Inbox<Status>,
    labeler: Labeler<'a>,
    learner: Proc,
    /// The actors that roll the new policy out in its evaluation.
    actors: Vec<Proc>,
    tally: Tally,
    /// The learner's phase, as its control says.
    phase: Option<Phase>,
    next_seq: BTreeMap<(u32, u32), u64>,
    /// Env steps published per phase code.
    fed: BTreeMap<u32, u64>,
}

impl Replay<'_> {
    /// Publish the log's transitions, each once the learner is in its phase
    /// (those of a phase it has left are skipped), answering its queries meanwhile.
    fn feed(&mut self) -> Result<()> {
        let started = Instant::now();
        let mut first_time = None;
        let log = self.args.log.clone();
        scan(&log, |m| {
            if m.topic != Topic::Transitions.name() {
                return Ok(true);
            }
            let (mut h, payload) = BatchHeader::split_record(m.data).map_err(|e| anyhow!("a recorded batch: {e}"))?;
            let batch_phase = Phase::from_code(h.phase).map_err(|e| anyhow!("a recorded batch: {e}"))?;
            if batch_phase == Phase::Evaluation {
                return Ok(false);
            }
            if !self.wait_for_phase(batch_phase)? {
                self.tally.skipped += 1;
                return Ok(true);
            }
            if self.args.speed == Speed::Recorded {
                let t0 = *first_time.get_or_insert(m.log_time);
                let due = Duration::from_nanos(m.log_time.saturating_sub(t0));
                if let Some(wait) = due.checked_sub(started.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            if payload.len() > self.words {
                bail!("a recorded batch of {} words is larger than the run's batches ({})", payload.len(), self.words);
            }
            let seq = self.next_seq.entry((h.actor, h.incarnation)).or_insert(0);
            // A log of an older protocol with this batch layout is sent in today's.
            (h.protocol, h.seq, h.policy_version) = (cdp_shared::wire::PROTOCOL_VERSION, *seq, 0);
            *seq += 1;
            self.publisher.send(h, &payload).context("publishing a replayed batch")?;
            self.tally.replayed += 1;
            *self.fed.entry(batch_phase.code()).or_insert(0) += u64::from(h.count);
            Ok(true)
        })?;
        tracing::info!(replayed = self.tally.replayed, skipped = self.tally.skipped, "the log's transitions are out; waiting for the learner's evaluation phase");
        Ok(())
    }

    /// As an actor: wait for the learner to be in `batch_phase`; false if it
    /// has left that phase already.
    fn wait_for_phase(&mut self, batch_phase: Phase) -> Result<bool> {
        loop {
            if let Some(exit) = self.learner.poll()? {
                bail!("the learner ended ({}) while the log was replayed; the end of {}:\n{}", describe(exit), self.learner.log_path(&self.args.out).display(), self.learner.log_tail(&self.args.out, 15));
            }
            if stop_requested() {
                bail!("interrupted");
            }
            if let Some(c) = self.control.latest().context("a control message from the learner")? {
                self.phase = Some(c.phase);
            }
            self.labeler.answer(&mut self.tally)?;
            match self.phase {
                Some(p) if p == batch_phase => return Ok(true),
                Some(p) if phase_order(p) > phase_order(batch_phase) => return Ok(false),
                _ => std::thread::sleep(Duration::from_millis(1)),
            }
        }
    }

    /// After the log's last batch: answer on until the learner evaluates,
    /// then start actors to roll its policy out, until it ends. A learner
    /// that keeps reporting without moving on has run out of log (its
    /// schedule is longer than the recorded run's): refused with the reason.
    fn evaluate(&mut self) -> Result<()> {
        // (steps, since when the learner has reported them without a break), and its last status.
        let mut progress = (0u64, Instant::now());
        let mut heard = Instant::now();
        let busy_gap = Duration::from_secs_f64(BUSY_PERIODS * self.settings.runtime.status_every);
        let mut took_all = false;
        loop {
            if let Some(c) = self.control.latest().context("a control message from the learner")? {
                self.phase = Some(c.phase);
            }
            while let Some(s) = self.status.next()? {
                if let Ok(Status::Learner(l)) = s {
                    let steps = l.explore_steps + l.skill_steps;
                    if steps != progress.0 || heard.elapsed() > busy_gap {
                        progress = (steps, Instant::now());
                    }
                    heard = Instant::now();
                    let in_phase = if l.phase == Some(Phase::SkillLearning) { l.skill_steps } else { l.explore_steps };
                    took_all = l.phase.is_some_and(|p| in_phase >= self.fed.get(&p.code()).copied().unwrap_or(0));
                }
            }
            self.labeler.answer(&mut self.tally)?;
            if let Some(exit) = self.learner.poll()? {
                procs::stop_all(&mut self.actors, Duration::from_secs(5))?;
                if !exit.success() {
                    bail!("the learner failed ({}); the end of {}:\n{}", describe(exit), self.learner.log_path(&self.args.out).display(), self.learner.log_tail(&self.args.out, 15));
                }
                return Ok(());
            }
            if stop_requested() {
                self.learner.signal(libc::SIGTERM);
                procs::stop_all(&mut self.actors, Duration::from_secs(3))?;
                bail!("interrupted");
            }
            if self.phase == Some(Phase::Evaluation) && self.actors.is_empty() {
                for a in 0..self.settings.runtime.actors {
                    let mut p = Proc::new(Role::Actor(a), [(self.common)(&["run"]), vec!["--actor".into(), a.to_string()]].concat(), false);
                    p.start(&self.args.out)?;
                    self.actors.push(p);
                }
                tracing::info!(actors = self.actors.len(), "evaluation: actors roll the new policy out");
            }
            let patience = if took_all { STARVED } else { STARVED_UNSURE };
            if self.phase != Some(Phase::Evaluation) && heard.elapsed() > STARVED_UNSURE {
                self.learner.signal(libc::SIGTERM);
                bail!("the learner has sent no status for {} s after every recorded batch; see {}", STARVED_UNSURE.as_secs(), self.learner.log_path(&self.args.out).display());
            }
            // Starved only while it keeps reporting: a silent learner is busy in a round.
            if self.phase != Some(Phase::Evaluation) && progress.1.elapsed() > patience && heard.elapsed() <= busy_gap {
                self.learner.signal(libc::SIGTERM);
                bail!(
                    "the log ran out before the learner's schedule did: it is still in {} after every recorded batch ({} replayed, {} skipped); \
                     a log of a shorter or interrupted run cannot train this schedule (lower schedule.explore_steps / skill_steps with --set)",
                    self.phase.map_or("its start".to_string(), |p| p.to_string()),
                    self.tally.replayed,
                    self.tally.skipped
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Phases run in the order of their codes (exploration, skill learning, evaluation).
fn phase_order(p: Phase) -> u32 {
    p.code()
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::Segment;

    fn seg(v: f32) -> Segment {
        Segment { obs: vec![v, v], states: vec![], true_rewards: vec![] }
    }

    #[test]
    fn recorded_labels_answer_the_same_pair_a_swapped_pair_and_the_nearest() {
        let q = |id, l, r| Query { id, asked_at: 0, left: seg(l), right: seg(r) };
        let labels = Labels { pairs: vec![(q(1, 0.0, 1.0), Answer::Left), (q(2, 5.0, 6.0), Answer::Equal)] };
        assert_eq!(labels.answer(&q(9, 0.0, 1.0)), Some((Answer::Left, 0.0)));
        assert_eq!(labels.answer(&q(9, 1.0, 0.0)), Some((Answer::Right, 0.0)));
        let (a, d) = labels.answer(&q(9, 5.5, 6.0)).unwrap();
        assert_eq!(a, Answer::Equal);
        assert!((d - 0.25).abs() < 1e-9, "{d}");
        assert_eq!(Labels { pairs: vec![] }.answer(&q(9, 0.0, 0.0)), None);
    }

    #[test]
    fn an_incompatible_learner_is_refused_with_the_differences_named() {
        let recorded: toml::Table = toml::from_str("skills = 4\n[env]\nname = \"nav2d\"\ngoal = [0.75, 0.75]\n[schedule]\nbatch_size = 64").unwrap();
        let same_env_other_schedule: toml::Table = toml::from_str("skills = 4\n[env]\nname = \"nav2d\"\ngoal = [0.75, 0.75]\n[schedule]\nbatch_size = 256").unwrap();
        check_compatible(&recorded, &same_env_other_schedule).unwrap();
        let other: toml::Table = toml::from_str("skills = 5\n[env]\nname = \"nav2d\"\ngoal = [-0.75, 0.75]").unwrap();
        let err = check_compatible(&recorded, &other).unwrap_err().to_string();
        assert!(err.contains("env.goal: recorded [0.75, 0.75], learner [-0.75, 0.75]") && err.contains("skills: recorded 4, learner 5"), "{err}");
    }
}
