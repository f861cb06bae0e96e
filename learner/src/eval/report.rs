//! What an evaluation and a whole run report (eval.json): the types, their
//! JSON (old reports read back; a NaN written as null reads as NaN), and
//! the writing of the report.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::cdp::{nan_if_null, Event, Learner, Progress};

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

impl Machine {
    /// This machine, training on `device` with bfloat16 matmuls on or off.
    pub fn here(device: tch::Device, bf16_matmul: bool) -> Self {
        Self { cpu: crate::cpu::model_name(), cores: crate::cpu::cores(), device: format!("{device:?}"), bf16_matmul }
    }
}

impl RunSummary {
    /// The report of `learner`'s finished run, evaluated as `eval` on `machine`.
    pub fn of(learner: &Learner, eval: EvalReport, machine: Machine) -> Self {
        Self {
            eval,
            progress: learner.progress(),
            events: learner.history().to_vec(),
            wall_seconds: learner.wall_seconds(),
            returns: TrainingReturns::of(learner),
            config: Some(learner.config().to_toml()),
            machine: Some(machine),
            rescored_from: None,
        }
    }

    /// Write the report as `dir/eval.json`; returns its text.
    pub fn write(&self, dir: &std::path::Path) -> Result<String> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("eval.json");
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
        Ok(text)
    }
}

/// The seed of the evaluation's episodes: the run's seed, moved away from
/// the seeds its training envs use.
pub fn eval_seed(config: &cdp_shared::schema::RunConfig) -> u64 {
    config.seed.wrapping_add(1_000_003)
}

/// The true return of each training episode, by the phase's env step at its end.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainingReturns {
    pub exploration: Vec<(u64, f64)>,
    pub skill_learning: Vec<(u64, f64)>,
}

impl TrainingReturns {
    pub fn of(learner: &Learner) -> Self {
        Self { exploration: learner.explore_returns().to_vec(), skill_learning: learner.skill_returns().to_vec() }
    }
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

impl SkillEval {
    /// This skill's Nav2D figures (in-region fraction, distance moved) from `figures`.
    pub fn take_nav2d(&mut self, figures: &super::nav2d::Nav2dSkill) {
        self.in_region = Some(figures.in_region);
        self.distance_moved = Some(figures.distance_moved);
    }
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
    pub skill_reward: Option<super::skill_reward::SkillRewardFigures>,
}
