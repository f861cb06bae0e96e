//! The in-process loop: one env batch, the learner and a simulated teacher in
//! one thread. The multi-process runtime splits exactly these roles into
//! actor, learner and labeler processes; here they are function calls.
//!
//! ```text
//! loop:  a = learner.act(s, z)  ->  env.step(a)  ->  learner.observe(transitions)
//!        learner.train()        ->  queries -> teacher.answer -> learner.answer
//! until the learner reaches the evaluation phase; then eval::evaluate.
//! ```

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use cdp_shared::env::{StepBatch, VecEnv};
use cdp_shared::teacher::Teacher;
use serde::{Deserialize, Serialize};

use crate::cdp::{Event, Learner, Phase, Progress};
use crate::config::RunConfig;
use crate::eval::{evaluate, EvalReport};
use crate::replay::Transition;

/// What the in-process run reports when it ends.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    pub eval: EvalReport,
    pub progress: Progress,
    pub events: Vec<Event>,
    pub wall_seconds: f64,
}

/// The env batch and the per-env episode bookkeeping of the loop.
pub struct Rollout {
    env: Box<dyn VecEnv>,
    obs: Vec<f32>,
    out: StepBatch,
    z: Vec<usize>,
    episode: Vec<u64>,
    t: Vec<usize>,
    next_episode: u64,
}

impl Rollout {
    pub fn new(config: &RunConfig) -> Result<Self> {
        let n = config.schedule.num_envs;
        let env = config.env.build(n, config.seed).context("building the training envs")?;
        let spec = env.spec().clone();
        Ok(Self {
            out: StepBatch::new(&spec, n),
            obs: vec![0.0; n * spec.obs_dim],
            z: vec![0; n],
            episode: vec![0; n],
            t: vec![0; n],
            next_episode: 0,
            env,
        })
    }

    /// Start a fresh episode in every env with a new skill each.
    pub fn restart(&mut self, learner: &mut Learner) -> Result<()> {
        self.env.reset_all(&mut self.obs)?;
        for i in 0..self.z.len() {
            self.z[i] = learner.sample_skill();
            self.episode[i] = self.next_episode;
            self.next_episode += 1;
            self.t[i] = 0;
        }
        Ok(())
    }

    /// One env step of every env, fed to the learner.
    pub fn step(&mut self, learner: &mut Learner) -> Result<()> {
        let spec = self.env.spec().clone();
        let actions = learner.act(&self.obs, &self.z);
        self.env.step(&actions, &mut self.out)?;
        let (d, a, sd) = (spec.obs_dim, spec.act_dim, spec.state_dim);
        let transitions: Vec<Transition> = (0..self.z.len())
            .map(|i| Transition {
                episode: self.episode[i],
                t: self.t[i],
                z: self.z[i],
                obs: &self.obs[i * d..(i + 1) * d],
                action: &actions[i * a..(i + 1) * a],
                next_obs: &self.out.next_obs[i * d..(i + 1) * d],
                state: &self.out.state[i * sd..(i + 1) * sd],
                true_reward: self.out.reward[i],
            })
            .collect();
        learner.observe(&transitions)?;
        for i in 0..self.z.len() {
            self.t[i] += 1;
            if self.out.truncated[i] {
                self.z[i] = learner.sample_skill();
                self.episode[i] = self.next_episode;
                self.next_episode += 1;
                self.t[i] = 0;
            }
        }
        self.obs.copy_from_slice(&self.out.obs);
        Ok(())
    }
}

/// Run `config` to the end in this thread. `progress` is called about every
/// `every_s` seconds; `out_dir`, if given, receives `eval.json`.
pub fn run(config: RunConfig, out_dir: Option<&Path>, every_s: f64, mut progress: impl FnMut(&Progress, Phase)) -> Result<RunSummary> {
    let start = Instant::now();
    let device = config.device.parse::<crate::device::DeviceChoice>().map_err(anyhow::Error::msg)?.resolve()?;
    if config.threads > 0 {
        tch::set_num_threads(config.threads);
    }
    let mut rollout = Rollout::new(&config)?;
    let spec = rollout.env.spec().clone();
    let mut teacher = Teacher::new(config.teacher.clone());
    let mut learner = Learner::new(config.clone(), spec, device)?;
    rollout.restart(&mut learner)?;
    let mut phase = learner.phase();
    let mut events = Vec::new();
    let mut last = Instant::now();
    while learner.phase() != Phase::Evaluation {
        rollout.step(&mut learner)?;
        events.extend(learner.train()?);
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
        if last.elapsed().as_secs_f64() >= every_s {
            last = Instant::now();
            progress(&learner.progress(), phase);
        }
    }
    let eval = evaluate(&learner, config.seed.wrapping_add(1_000_003))?;
    let summary = RunSummary { eval, progress: learner.progress(), events, wall_seconds: start.elapsed().as_secs_f64() };
    if let Some(dir) = out_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("eval.json");
        std::fs::write(&path, serde_json::to_vec_pretty(&summary)?).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(summary)
}
