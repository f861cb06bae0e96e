//! What a process reports for the record on the `events` stream: rounds,
//! evaluation, expiries and its captured log lines.

use serde::{Deserialize, Serialize};
use schemars::JsonSchema;

/// What a process reports for the record (the `events` stream): the
/// recorder keeps each kind on a channel of its own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub enum Event {
    RewardRound(RewardRound),
    Discovery(DiscoveryRound),
    Region(RegionSnapshot),
    Evaluation(EvaluationReport),
    Log(LogLine),
    Expired(QueriesExpired),
}

/// Queries the learner stopped waiting for (`preference.expire_after`): an
/// answer to one of them is refused. They do not count against the budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct QueriesExpired {
    pub ids: Vec<u64>,
    /// Exploration env steps when they expired.
    pub at_step: u64,
}

/// One fit of the reward model (paper eqs. 4-5) and the region it implies (eq. 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RewardRound {
    pub round: usize,
    /// Exploration env steps when it ran.
    pub at_step: u64,
    pub labels_used: usize,
    /// Train accuracy of the ensemble on every label so far.
    pub accuracy: f64,
    pub loss: f64,
    pub epochs: usize,
    /// States of the buffer in S_hat, and their fraction of the buffer.
    pub region_states: usize,
    pub region_fraction: f64,
    /// The fraction of random pairs of buffer segments r_hat orders as the
    /// env's true reward does (absent when no pair could be judged, and in
    /// logs written before it existed).
    #[serde(default)]
    pub true_accuracy: Option<f64>,
    /// The fit's [`FitReport::guarded`] (false in logs written before it was
    /// recorded), [`FitReport::held_out`] and [`FitReport::held_out_loss`].
    #[serde(default)]
    pub guarded: bool,
    #[serde(default)]
    pub held_out: usize,
    #[serde(default)]
    pub held_out_loss: Option<f64>,
}

/// What one fit of the reward model did (paper eq. 5), as the learner
/// reports it and a run's report keeps it under `reward_fitted` events.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    pub labels: usize,
    pub epochs: usize,
    /// Mean over members of the training accuracy (equal labels excluded) in
    /// the epoch whose weights were kept: the last one, or in a guarded fit
    /// the one with the lowest held-out loss.
    pub accuracy: f64,
    /// The training loss (eq. 5) in that epoch.
    pub loss: f64,
    /// Whether this fit was guarded: labels held out, early stopping (the
    /// labels had contradicted one another in this fit or an earlier one).
    #[serde(default)]
    pub guarded: bool,
    /// Labels held out for early stopping (0 while unguarded, and in a guarded
    /// fit on fewer than `1 / holdout` labels).
    #[serde(default)]
    pub held_out: usize,
    /// The ensemble's loss (eq. 5) on the held-out labels, at the weights kept.
    #[serde(default)]
    pub held_out_loss: Option<f64>,
}

impl FitReport {
    /// Whether this fit was guarded (reports written before `guarded` was
    /// recorded tell it by the labels they held out).
    pub fn guarded(&self) -> bool {
        self.guarded || self.held_out > 0
    }
}

/// One training of the skill discriminator (paper eq. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct DiscoveryRound {
    pub round: usize,
    pub at_step: u64,
    pub samples: usize,
    pub codes_used: usize,
    /// "preferred region" or "all states".
    pub on: String,
}

fn min_max() -> crate::region::RegionRule {
    crate::region::RegionRule::MinMax
}

/// States of the buffer as the learner sees them after a round: the
/// normalised r_hat of each (S_hat is those above `beta`) and the skill the
/// discriminator assigns it (empty before the first discovery).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RegionSnapshot {
    pub at_step: u64,
    /// After which round: "reward" or "discovery".
    pub after: String,
    pub beta: f64,
    /// How beta reads the reward (logs of older versions: min-max).
    #[serde(default = "min_max")]
    pub region: crate::region::RegionRule,
    pub obs_dim: u32,
    /// `n * obs_dim` observations s' (evenly spaced over the buffer).
    pub obs: Vec<f32>,
    /// `n` values of r_hat normalised as the learner's region estimate did (empty before the first fit).
    pub reward: Vec<f32>,
    /// `n` skills argmax_z q(s|z) (empty before the first discovery).
    pub skill: Vec<u32>,
}

/// The run's evaluation, as the learner wrote it to eval.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EvaluationReport {
    /// eval.json's text.
    pub json: String,
}

/// A warning or an error a process logged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LogLine {
    /// The process (`learner`, `actor-1`, ...).
    pub process: String,
    /// `WARN` or `ERROR`.
    pub level: String,
    /// The module that logged it.
    pub target: String,
    /// The message and its fields.
    pub message: String,
    /// Lines lost before this one because the process logged faster than it reported.
    pub dropped_before: u64,
}
