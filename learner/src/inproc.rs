//! The in-process loop: one env batch, the learner and a simulated teacher in
//! one thread. The multi-process runtime splits exactly these roles into
//! actor, learner and labeler processes; here they are function calls.
//!
//! ```text
//! loop:  a = learner.act(s, z)  ->  env.step(a)  ->  learner.observe(transitions)
//!        learner.train()        ->  queries -> teacher.answer -> learner.answer
//! until the learner reaches the evaluation phase; then eval::evaluate.
//! ```
//!
//! Checkpoints are taken where every env starts a new episode: there the envs
//! are reseeded from (seed, boundary number) and reset, so a run resumed from
//! a checkpoint continues exactly as the uninterrupted run does.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use cdp_shared::env::{Episodes, Slots, Starts};
use cdp_shared::teacher::Teacher;
use serde::{Deserialize, Serialize};

use crate::algorithm::{Learner, Phase, Progress};
use cdp_shared::schema::RunConfig;
use crate::eval::{eval_seed, evaluate};
use cdp_shared::schema::report::RunSummary;
use crate::replay::Transition;

/// How to run, besides the configuration.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Where eval.json and the checkpoint folder go.
    pub out_dir: Option<PathBuf>,
    /// Seconds between progress callbacks.
    pub progress_every: f64,
    /// Resume from this checkpoint folder.
    pub resume: Option<PathBuf>,
    /// Stop (returning None) right after the first checkpoint at or past this env step.
    pub stop_after_checkpoint_at: Option<u64>,
}

/// The env batch of the loop (its episodes: `cdp_shared::env::Episodes`)
/// and what a checkpoint keeps of the loop besides.
pub struct Rollout {
    episodes: Episodes,
    seed: u64,
    counters: LoopCounters,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct LoopCounters {
    next_episode: u64,
    boundaries: u64,
    last_checkpoint_step: u64,
}

/// What a checkpoint keeps of the loop: each env's place in its episode and the counters.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RolloutState {
    #[serde(flatten)]
    slots: Slots,
    #[serde(flatten)]
    counters: LoopCounters,
}

/// A new episode's skill from the learner's generator (eq. 1's p(z)), its id the next number.
struct LearnerStarts<'a> {
    learner: &'a mut Learner,
    next_episode: &'a mut u64,
}

impl Starts for LearnerStarts<'_> {
    fn skill(&mut self, _env: usize) -> usize {
        self.learner.sample_skill()
    }

    fn episode_id(&mut self) -> u64 {
        *self.next_episode += 1;
        *self.next_episode - 1
    }
}

impl Rollout {
    pub fn new(config: &RunConfig) -> Result<Self> {
        let env = config.env.build(config.schedule.num_envs, config.seed).context("building the training envs")?;
        Ok(Self { episodes: Episodes::new(env), seed: config.seed, counters: LoopCounters::default() })
    }

    /// Start a fresh episode in every env with a new skill each.
    pub fn restart(&mut self, learner: &mut Learner) -> Result<()> {
        self.episodes.reset_all(&mut LearnerStarts { learner, next_episode: &mut self.counters.next_episode })?;
        Ok(())
    }

    fn state(&self) -> RolloutState {
        RolloutState { slots: self.episodes.slots.clone(), counters: self.counters.clone() }
    }

    /// Reseed from (seed, boundary number) and reset every env; the skills and
    /// episode ids already drawn for the new episodes stay.
    fn reseed_and_reset(&mut self) -> Result<()> {
        let seed = self.seed ^ self.counters.boundaries.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.episodes.env.reseed(seed);
        self.episodes.reset_envs()?;
        Ok(())
    }

    /// One env step of every env, fed to the learner.
    pub fn step(&mut self, learner: &mut Learner) -> Result<()> {
        let e = &mut self.episodes;
        let spec = e.env.spec().clone();
        let actions = learner.act(&e.obs, &e.slots.z);
        e.step(&actions)?;
        let transitions: Vec<Transition> = (0..e.len()).map(|i| Transition::of_step(&spec, i, e.tag(i), &e.obs, &actions, &e.out)).collect();
        learner.observe(&transitions)?;
        e.advance(&mut LearnerStarts { learner, next_episode: &mut self.counters.next_episode });
        Ok(())
    }
}

/// Run `config` to the end in this thread (None if stopped by
/// `stop_after_checkpoint_at`). `progress` is called about every
/// `progress_every` seconds.
pub fn run(config: RunConfig, options: &RunOptions, mut progress: impl FnMut(&Progress, Phase)) -> Result<Option<RunSummary>> {
    let (device, bf16) = crate::device::prepare(&config)?;
    if config.threads > 0 {
        tch::set_num_threads(config.threads);
    }
    let mut rollout = Rollout::new(&config)?;
    let spec = rollout.episodes.env.spec().clone();
    let mut teacher = Teacher::new(config.teacher.clone());
    let mut learner = Learner::new(config.clone(), spec, device)?;
    let checkpoint_dir = options.out_dir.as_ref().map(|d| d.join("checkpoint"));
    if let Some(dir) = &options.resume {
        let extra = learner.restore(dir)?;
        let (state, saved_teacher): (RolloutState, Teacher) =
            serde_json::from_value(extra).with_context(|| format!("reading the loop state in {}", dir.display()))?;
        (rollout.episodes.slots, rollout.counters) = (state.slots, state.counters);
        rollout.reseed_and_reset()?;
        teacher = saved_teacher;
        tracing::info!(checkpoint = %dir.display(), step = learner.progress().explore_steps + learner.progress().skill_steps, "resumed");
    } else {
        rollout.restart(&mut learner)?;
    }
    let mut phase = learner.phase();
    let mut last = Instant::now();
    let every = config.schedule.checkpoint_every;
    while learner.phase() != Phase::Evaluation {
        rollout.step(&mut learner)?;
        learner.train()?;
        for q in learner.take_queries() {
            let answer = teacher.answer(&q.left.true_rewards, &q.right.true_rewards);
            learner.answer(q.id, answer)?;
        }
        if learner.phase() != phase {
            phase = learner.phase();
            if phase == Phase::SkillLearning {
                rollout.restart(&mut learner)?;
            }
        }
        let p = learner.progress();
        let step = p.explore_steps + p.skill_steps;
        if every > 0 && phase != Phase::Evaluation && rollout.episodes.at_boundary() && step >= rollout.counters.last_checkpoint_step + every {
            rollout.counters.boundaries += 1;
            rollout.counters.last_checkpoint_step = step;
            rollout.reseed_and_reset()?;
            if let Some(dir) = &checkpoint_dir {
                learner.save(dir, serde_json::to_value((&rollout.state(), &teacher))?)?;
                tracing::info!(step, dir = %dir.display(), "checkpoint written");
            }
            if options.stop_after_checkpoint_at.is_some_and(|s| step >= s) {
                return Ok(None);
            }
        }
        if last.elapsed().as_secs_f64() >= options.progress_every {
            last = Instant::now();
            progress(&p, phase);
        }
    }
    let eval = evaluate(&learner, eval_seed(&config))?;
    let summary = crate::eval::summary(&learner, eval, crate::eval::machine_here(device, bf16));
    if let Some(dir) = &options.out_dir {
        summary.write(dir)?;
    }
    Ok(Some(summary))
}
