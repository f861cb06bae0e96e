//! What a run reports (eval.json): the evaluation's figures, per skill and
//! per env, the run's events and progress counters, the machine, and the
//! resolved configuration. `cdp-learner` writes these; `cdp-learner
//! report`, `rescore` and the figures (`cdp plot`, `cdp curves`) read them.
//! A NaN is written as `null` and reads back as NaN (`nan_if_null`);
//! reports of older versions read back with their missing figures absent.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::wire::{FitReport, Phase, RewardRound};

/// What a run reports when it ends (eval.json), in-process or served.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    pub eval: EvalReport,
    pub progress: Progress,
    pub events: Vec<Event>,
    pub wall_seconds: f64,
    /// (env step, true return) of every finished training episode, per phase:
    /// the learning curves. Absent in reports of older versions.
    #[serde(default)]
    pub returns: TrainingReturns,
    /// The resolved configuration the run trained with, every field explicit
    /// (TOML, the text `RunConfig::resolve` writes: save it to rerun). Absent
    /// in reports of older versions.
    #[serde(default)]
    pub config: Option<String>,
    /// The machine that finished the run (a resumed run may have trained its
    /// earlier steps elsewhere). Absent in reports of older versions.
    #[serde(default)]
    pub machine: Option<Machine>,
    /// Set by `cdp-learner rescore`: the report this one was scored from
    /// against another task, and the fields changed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rescored_from: Option<String>,
}

/// The machine a report comes from: what its speed and its float rounding depend on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// The CPU's model name (`/proc/cpuinfo`).
    pub cpu: String,
    /// The cores this process could use.
    pub cores: usize,
    /// The libtorch device the learner trained on (`Cpu`, `Cuda(0)`).
    pub device: String,
    /// Whether float32 matmuls on the CPU took bfloat16 inputs (the `matmul` setting).
    pub bf16_matmul: bool,
}

/// The true return of each training episode, by the phase's env step at its end.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainingReturns {
    pub exploration: Vec<(u64, f64)>,
    pub skill_learning: Vec<(u64, f64)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillEval {
    pub skill: usize,
    /// Mean final observation over the skill's episodes (Nav2D: x, y).
    pub final_centroid: Vec<f64>,
    /// Fraction of the skill's final states the discriminator assigns to it.
    pub discrim_acc: f64,
    /// Nav2D: fraction of the skill's final states in the true region.
    pub in_region: Option<f64>,
    /// HalfCheetah: mean x-velocity over the skill's steps.
    pub mean_x_velocity: Option<f64>,
    /// Mean true return (the env's reward) of the skill's evaluation episodes.
    /// Absent in reports of older versions.
    #[serde(default)]
    pub mean_return: Option<f64>,
    /// Where the discriminator puts the skill (its decoded centre, eq. 3), in
    /// the units of what it sees: the state, or the prior feature (HalfCheetah:
    /// the x-velocity the skill is rewarded for). Absent for the
    /// preferred-latent input, whose units mean nothing outside the model, and
    /// in reports of older versions.
    #[serde(default)]
    pub target: Option<Vec<f64>>,
    /// The skill's first evaluation episode as the skill figures draw it
    /// (`EnvConfig::drawn` of each step's state, to 3 decimals): Nav2D
    /// [x, y], HalfCheetah [x-velocity]. Absent in reports of older versions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<Vec<Vec<f32>>>,
    /// Nav2D: mean and sample sd over the skill's episodes of the distance
    /// from the episode's start to its final state. Absent in older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_moved: Option<(f64, f64)>,
    /// Nav2D: the (x, y) each episode started from and ended at, in episode
    /// order: what `cdp-learner rescore` scores against another region.
    /// Absent in older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub starts: Option<Vec<[f64; 2]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finals: Option<Vec<[f64; 2]>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Nav2dMetrics {
    pub in_region: f64,
    pub skill_spread: f64,
    pub distinct_skills: usize,
    pub true_region_fraction: f64,
    /// Precision, recall and F1 of S_hat on the grid (None without a reward model).
    pub region_precision: Option<f64>,
    pub region_recall: Option<f64>,
    pub region_f1: Option<f64>,
    /// Spearman's rank correlation of r_hat with the true reward over the
    /// grid: how well r_hat orders the room (1: as the true reward does),
    /// whatever its shape. Absent without a reward model and in older reports.
    #[serde(default)]
    pub reward_rank_correlation: Option<f64>,
    /// Mean over skills of the distance of the final-state centroid from the
    /// start (0, 0): how far the skills go (the paper's beta study). Absent in older reports.
    #[serde(default)]
    pub mean_distance_from_start: Option<f64>,
    /// Whether the start (0, 0) lies in the true region: then a policy that
    /// never moves scores in_region 1. The figures below are absent in older reports.
    #[serde(default)]
    pub start_in_region: Option<bool>,
    /// in_region of a policy that does not move (its final states are the evaluation's starts).
    #[serde(default)]
    pub null_still_in_region: Option<f64>,
    /// in_region of uniform-random actions over 1000 episodes from the same starts.
    #[serde(default)]
    pub null_random_in_region: Option<f64>,
    /// Share of the true region's cells (51 x 51 grid over the room) within
    /// 0.2 of some skill's final state.
    #[serde(default)]
    pub coverage: Option<f64>,
    /// The same for K points placed greedily to cover the most of the region:
    /// what K skills spread through it could reach.
    #[serde(default)]
    pub coverage_ideal: Option<f64>,
    /// The coverage of a policy that does not move, and of K random episodes (averaged).
    #[serde(default)]
    pub null_still_coverage: Option<f64>,
    #[serde(default)]
    pub null_random_coverage: Option<f64>,
    /// The most skills with their final centroid in the true region and
    /// pairwise more than 0.1 apart.
    #[serde(default)]
    pub distinct_in_region: Option<usize>,
    /// Mean over skills of the mean distance from an episode's start to its final state.
    #[serde(default)]
    pub mean_distance_moved: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheetahMetrics {
    pub velocity_var: f64,
    pub backwards_fraction: f64,
    /// Skills with mean x-velocity below -0.05 m/s.
    pub skills_backwards: usize,
    /// Skills with mean x-velocity above 0.05 m/s (absent in older reports).
    #[serde(default)]
    pub skills_forwards: Option<usize>,
    /// The task's direction: `skills_forwards` for `run`, `skills_backwards` for `run_back`.
    #[serde(default)]
    pub skills_preferred_direction: Option<usize>,
    /// The most skills whose mean x-velocities are pairwise more than 0.3 m/s apart.
    #[serde(default)]
    pub distinct_speeds: Option<usize>,
    /// Mean over skills of the distance an episode covers along x (|mean
    /// x-velocity| x episode length x dt, in m; the paper's beta study).
    /// Absent in older reports.
    #[serde(default)]
    pub mean_distance_covered: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub method: String,
    pub env: String,
    pub skills: usize,
    pub episodes_per_skill: usize,
    /// Env steps of skill learning behind the evaluated policy (0: an untrained
    /// policy, as in exploration-only runs). Absent in reports of older versions.
    #[serde(default)]
    pub skill_steps: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub discrim_acc: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub discrim_acc_all_steps: f64,
    /// Mean true return of the exploration episodes (NaN for a method that does not explore).
    #[serde(deserialize_with = "nan_if_null")]
    pub explore_oracle_return: f64,
    /// Mean true return of every evaluation episode (the deterministic policy
    /// on the env's own reward). Absent in reports of older versions.
    #[serde(default)]
    pub eval_return: Option<f64>,
    pub per_skill: Vec<SkillEval>,
    pub nav2d: Option<Nav2dMetrics>,
    pub half_cheetah: Option<CheetahMetrics>,
    /// How much of log q(s|z) on the visited states every skill gets alike
    /// (`skill_reward.rs`). Absent in reports of older versions.
    #[serde(default)]
    pub skill_reward: Option<SkillRewardFigures>,
}

impl RunSummary {
    /// Write the report as `dir/eval.json`; returns its text.
    pub fn write(&self, dir: &std::path::Path) -> Result<String> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("eval.json");
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
        Ok(text)
    }
}

/// Something the learner did, for logs, progress and the recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    QueriesAsked { round: usize, count: usize, at_step: u64 },
    RewardFitted {
        round: usize,
        report: FitReport,
        labels_used: usize,
        region_states: usize,
        region_fraction: f64,
        /// r_hat against the env's true reward on random buffer segment pairs (rounds.rs).
        #[serde(default)]
        true_accuracy: Option<f64>,
    },
    Discovered { report: VqReport, at_step: u64, on: String },
    PhaseChanged { phase: Phase, at_step: u64 },
    /// Queries unanswered for `preference.expire_after` env steps, dropped.
    QueriesExpired { ids: Vec<u64>, at_step: u64 },
    /// Exploration ended with S_hat too small for a discriminator; it goes on to `to_step`.
    ExplorationExtended { at_step: u64, to_step: u64, region_states: usize },
}

impl Event {
    /// A reward fit as the run log records it, at exploration step `at_step`
    /// (the recorder's and `cdp plot`'s one reading of it); none for another event.
    pub fn reward_round(&self, at_step: u64) -> Option<RewardRound> {
        let Event::RewardFitted { round, report, labels_used, region_states, region_fraction, true_accuracy } = self else { return None };
        Some(RewardRound {
            round: *round,
            at_step,
            labels_used: *labels_used,
            accuracy: report.accuracy,
            loss: report.loss,
            epochs: report.epochs,
            region_states: *region_states,
            region_fraction: *region_fraction,
            true_accuracy: *true_accuracy,
            guarded: report.guarded(),
            held_out: report.held_out,
            held_out_loss: report.held_out_loss,
        })
    }
}

/// Counters a progress line shows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub explore_steps: u64,
    pub skill_steps: u64,
    pub updates: u64,
    pub labels_used: usize,
    pub pending_queries: usize,
    pub reward_rounds: usize,
    pub discovery_rounds: usize,
    /// Mean true return of the exploration episodes finished so far (NaN before the first).
    #[serde(deserialize_with = "nan_if_null")]
    pub explore_oracle_return: f64,
    /// Mean true return of the last 10 skill-learning episodes (plain SAC's
    /// progress; NaN before the first, and in exploration-only runs).
    #[serde(default, deserialize_with = "nan_if_null")]
    pub skill_return: f64,
    pub last_sac: SacStats,
}

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SacStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    /// Mean of -log pi(a|x) over the batch.
    pub entropy: f64,
}

/// What one discovery round did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct VqReport {
    pub samples: usize,
    pub recon_loss: f64,
    /// Codes that at least one training sample maps to, after the round.
    pub codes_used: usize,
    pub restarts: usize,
}

/// The decomposition of log q(s|z) over states and skills.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SkillRewardFigures {
    /// Units of the space log q is a squared distance in: the
    /// discriminator's input, or its principal axes (`discriminator.project`).
    pub units: usize,
    /// Evaluation states the figures are over, each with its own skill.
    pub states: usize,
    /// -log q(s|z) under the state's own skill, per unit: the decoder's
    /// squared error in standardised units (1: no better than the data's mean).
    pub recon_per_unit: f64,
    /// Mean over the states of the sd of log q(s|z') across the K skills z'.
    pub spread_across_skills: f64,
    /// The sd over the states of m(s) = mean_z' log q(s|z').
    pub spread_across_states: f64,
    /// Var m(s) / (Var m(s) + Var d(s, z)) over the states with their own z:
    /// the share of the reward's variation that every skill gets alike.
    pub z_independent_share: f64,
}

/// serde: a number JSON wrote as `null` reads back as NaN. serde_json writes
/// a NaN as `null`, so a report with a figure that does not exist yet (an
/// exploration-only run's skill return) reads back as it was.
pub fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}
