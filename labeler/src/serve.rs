//! The labeler process: takes the learner's preference queries and sends
//! back answers, from whichever [`Answerer`] it runs.
//!
//! ```text
//! start:  Hello  (the learner sends its pending queries again)
//! loop:   control -> the stop ends it; any other (the hub repeats control
//!                    to a host that joins again after its link was down,
//!                    and it comes at each phase): Hello again, so that a
//!                    labeler whose host reconnected re-announces itself
//!         queries -> offer each unseen one to the answerer; one answered
//!                    already (a restarted learner lost the answer): send it again
//!         events  -> expired queries leave the answerer; reward rounds
//!         answers -> to the learner at once
//!         status  -> every runtime.status_every seconds
//! until the learner says stop (or SIGINT / SIGTERM).
//! ```
//!
//! The labeler knows queries and answers. The simulated teachers (B-Pref's)
//! are one [`Answerer`]; the human web page is another.

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use cdp_shared::ipc::RunIpc;
use cdp_shared::runtime::{stop_requested, ProcessSettings, Reporter};
use cdp_shared::wire::{Control, Event, LabelerMsg, LabelerStatus, LearnerStatus, Query, RewardRound, Status};
use cdp_shared::teacher::{Answer, Teacher};

/// Where answers come from.
pub trait Answerer {
    /// What it is, for logs and status (`oracle`, `human`, ...).
    fn kind(&self) -> String;
    /// A query not seen before.
    fn offer(&mut self, query: Query);
    /// The answers ready now, each (query id, answer).
    fn answers(&mut self) -> Vec<(u64, Answer)>;
    /// The learner stopped waiting for these queries (at exploration step `at_step`).
    fn expire(&mut self, ids: &[u64], at_step: u64);
    /// Queries offered and not answered yet.
    fn waiting(&self) -> usize;
    /// The learner's newest status (labels used of the budget), for a person.
    fn learner_status(&mut self, _status: &LearnerStatus) {}
    /// A reward-model round (its accuracy), for a person.
    fn reward_round(&mut self, _round: &RewardRound) {}
    /// Where a person answers, if a person does.
    fn url(&self) -> Option<String> {
        None
    }
}

/// A simulated teacher: answers every query at once from the segments' true rewards.
pub struct Simulated {
    teacher: Teacher,
    queue: VecDeque<Query>,
}

impl Simulated {
    pub fn new(teacher: Teacher) -> Self {
        Self { teacher, queue: VecDeque::new() }
    }
}

impl Answerer for Simulated {
    fn kind(&self) -> String {
        serde_json::to_value(self.teacher.config().kind).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_else(|| "simulated".into())
    }

    fn offer(&mut self, query: Query) {
        self.queue.push_back(query);
    }

    fn answers(&mut self) -> Vec<(u64, Answer)> {
        self.queue.drain(..).map(|q| (q.id, self.teacher.answer(&q.left.true_rewards, &q.right.true_rewards))).collect()
    }

    fn waiting(&self) -> usize {
        self.queue.len()
    }

    fn expire(&mut self, ids: &[u64], _at_step: u64) {
        self.queue.retain(|q| !ids.contains(&q.id));
    }
}


/// Answer the run's queries with `answerer` until the learner says stop.
pub fn serve(ipc: &RunIpc, settings: &ProcessSettings, mut answerer: impl Answerer) -> Result<LabelerStatus> {
    let node = ipc.node("labeler")?;
    let qos = settings.runtime.qos(0, 0);
    let queries = ipc.subscribe::<Query>(&node, &qos)?;
    let control = ipc.subscribe::<Control>(&node, &qos)?;
    let labels = ipc.publisher::<LabelerMsg>(&node, &qos)?;
    let report = Reporter::new(ipc, &node, &qos, "labeler")?;
    // What the learner reports, for an answerer that shows it to a person.
    let status_in = ipc.subscribe::<Status>(&node, &qos)?;
    let events_in = ipc.subscribe::<Event>(&node, &qos)?;
    let kind = answerer.kind();
    let mut status = LabelerStatus { kind: kind.clone(), url: answerer.url().unwrap_or_default(), pid: std::process::id(), ..Default::default() };
    let hello = LabelerMsg::Hello { labeler: format!("{kind} (pid {})", status.pid) };
    labels.send(&hello)?;
    tracing::info!(%kind, "labeler ready");
    let mut seen: HashSet<u64> = HashSet::new();
    let mut given: HashMap<u64, Answer> = HashMap::new();
    let mut last_status = Instant::now();
    // Idle, it wakes every 8 ms at most: an answer waits that long at worst,
    // and the learner's threads lose fewer time slices to it.
    let mut backoff = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(8));
    loop {
        if stop_requested() {
            tracing::info!("stop signal: leaving");
            return last_word(&report, status, &answerer);
        }
        while let Some(c) = control.next()? {
            if c.context("a control message")?.stop {
                tracing::info!(answered = status.answered, "the learner says stop");
                return last_word(&report, status, &answerer);
            }
            labels.send(&hello).context("saying hello again")?;
        }
        let mut idle = true;
        while let Some(q) = queries.next()? {
            idle = false;
            match q {
                Ok(q) if seen.insert(q.id) => answerer.offer(q),
                // Sent again: by a restarted learner that lost our answer, after our
                // Hello, or unanswered for a while (the query or the answer lost between hosts).
                Ok(q) => {
                    if let Some(&answer) = given.get(&q.id) {
                        tracing::info!(query = q.id, ?answer, "the learner asks again: sending the answer again");
                        labels.send(&LabelerMsg::Answer { query: q.id, answer }).with_context(|| format!("sending the answer to query {} again", q.id))?;
                        status.answers_resent += 1;
                    }
                }
                Err(e) => tracing::error!("refused a query: {e}"),
            }
        }
        while let Some(s) = status_in.next()? {
            if let Ok(Status::Learner(l)) = s {
                answerer.learner_status(&l);
            }
        }
        while let Some(e) = events_in.next()? {
            match e {
                Ok(Event::RewardRound(r)) => answerer.reward_round(&r),
                Ok(Event::Expired(e)) => {
                    tracing::info!(count = e.ids.len(), at_step = e.at_step, "queries expired unanswered");
                    answerer.expire(&e.ids, e.at_step);
                }
                _ => {}
            }
        }
        for (query, answer) in answerer.answers() {
            idle = false;
            labels.send(&LabelerMsg::Answer { query, answer }).with_context(|| format!("sending the answer to query {query}"))?;
            given.insert(query, answer);
            status.answered += 1;
        }
        if last_status.elapsed().as_secs_f64() >= settings.runtime.status_every {
            status.waiting = answerer.waiting();
            report.status(&Status::Labeler(status.clone()))?;
            last_status = Instant::now();
        }
        backoff.turn(!idle);
    }
}

/// The final status, so that the launcher's count of the answers sent is the
/// whole run's (runtime.json's `hosts`), then the status to return.
fn last_word(report: &Reporter, mut status: LabelerStatus, answerer: &impl Answerer) -> Result<LabelerStatus> {
    status.waiting = answerer.waiting();
    report.status(&Status::Labeler(status.clone()))?;
    Ok(status)
}
