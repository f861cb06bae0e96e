//! The learner's side of the environment loop: the actions it chooses
//! (uniform at first, then the phase's policy: the skill policy pi(a|s, z)
//! acts on `s ++ onehot(z)`) and the transitions it stores into the phase's
//! replay buffer, with the true returns the reports read.

use anyhow::{Context, Result};
use rand::Rng;
use tch::{Device, Kind, Tensor};

use super::{Learner, Phase};
use crate::profile::Part;
use crate::replay::Transition;

impl Learner {
    /// A skill drawn uniformly (p(z) uniform), from the learner's generator.
    pub fn sample_skill(&mut self) -> usize {
        self.st.rng.random_range(0..self.config.skills)
    }

    /// `s ++ onehot(z)` for observations `[N, obs_dim]` and skills `[N]`.
    pub fn policy_input(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        Tensor::cat(&[obs, &z.one_hot(self.k).to_kind(Kind::Float)], -1)
    }

    fn input_tensors(&self, obs: &[f32], z: &[usize]) -> Tensor {
        let n = z.len() as i64;
        let o = Tensor::from_slice(obs).reshape([n, self.spec.obs_dim as i64]).to_device(self.device);
        let zt = Tensor::from_slice(&z.iter().map(|&z| z as i64).collect::<Vec<_>>()).to_device(self.device);
        self.policy_input(&o, &zt)
    }

    /// Actions for a batch of envs (`obs` flat `N * obs_dim`, one skill each):
    /// random during the first `random_steps` of exploration, else a sample
    /// of the current phase's policy; deterministic in evaluation.
    pub fn act(&mut self, obs: &[f32], z: &[usize]) -> Vec<f32> {
        let n = z.len();
        let act_dim = self.spec.act_dim;
        if self.st.phase == Phase::Exploration && self.st.explore_steps < self.config.schedule.random_steps {
            return (0..n * act_dim).map(|_| self.st.rng.random_range(-1.0f32..=1.0)).collect();
        }
        let x = self.input_tensors(obs, z);
        let a = match self.st.phase {
            Phase::Exploration => self.explore_sac.act(&x, Some(&mut self.st.rng)),
            Phase::SkillLearning => self.skill_sac.act(&x, Some(&mut self.st.rng)),
            Phase::Evaluation => self.skill_sac.act(&x, None),
        };
        Vec::try_from(a.to_device(Device::Cpu).flatten(0, -1)).expect("actions")
    }

    /// The skill policy's deterministic actions (evaluation).
    pub fn act_deterministic(&self, obs: &[f32], z: &[usize]) -> Vec<f32> {
        let x = self.input_tensors(obs, z);
        Vec::try_from(self.skill_sac.act(&x, None).to_device(Device::Cpu).flatten(0, -1)).expect("actions")
    }

    /// Store transitions of the current phase.
    pub fn observe(&mut self, transitions: &[Transition]) -> Result<()> {
        let start = std::time::Instant::now();
        let stored = self.store(transitions);
        self.profile.add(self.st.phase, Part::Intake, start.elapsed().as_secs_f64());
        stored
    }

    fn store(&mut self, transitions: &[Transition]) -> Result<()> {
        let l = self.spec.episode_len;
        for tr in transitions {
            let step = match self.st.phase {
                Phase::Exploration => {
                    let row = self.replay.push(tr).with_context(|| format!("exploration transition of episode {}", tr.episode))?;
                    if let Some(row) = row {
                        self.rhat_rows.forget(row);
                        self.logq_rows.forget(row);
                    }
                    self.st.explore_steps += 1;
                    self.st.explore_steps
                }
                Phase::SkillLearning => {
                    if let Some(row) = self.skill_replay.push(tr).with_context(|| format!("skill transition of episode {}", tr.episode))? {
                        self.skill_logq_rows.forget(row);
                    }
                    self.st.skill_steps += 1;
                    self.st.skill_steps
                }
                Phase::Evaluation => continue,
            };
            // The episode's true return (the env's reward: only teachers and reports read it).
            let ret = self.st.open_returns.entry(tr.episode).or_insert(0.0);
            *ret += f64::from(tr.reward);
            if tr.t as usize + 1 == l {
                let r = self.st.open_returns.remove(&tr.episode).unwrap_or_default();
                let returns = if self.st.phase == Phase::Exploration { &mut self.st.explore_returns } else { &mut self.st.skill_returns };
                returns.push((step, r));
            }
            self.st.update_debt += self.config.schedule.updates_per_step;
        }
        Ok(())
    }

    /// Store transitions from a stream that can lose batches (or an actor that
    /// restarted mid-episode): a transition that does not follow its episode's
    /// stored steps is dropped, never stored out of order. Returns how many were dropped.
    pub fn observe_lossy(&mut self, transitions: &[Transition]) -> Result<usize> {
        let mut dropped = 0;
        for tr in transitions {
            let follows = match self.st.phase {
                Phase::Exploration => self.replay.follows(tr),
                Phase::SkillLearning => self.skill_replay.follows(tr),
                Phase::Evaluation => return Ok(0),
            };
            if follows {
                self.observe(std::slice::from_ref(tr))?;
            } else {
                dropped += 1;
            }
        }
        Ok(dropped)
    }

    /// Sampled actions come from the uniform distribution, not a policy, until
    /// `schedule.random_steps` exploration steps are stored.
    pub fn acting_randomly(&self) -> bool {
        self.st.phase == Phase::Exploration && self.st.explore_steps < self.config.schedule.random_steps
    }

    /// The actor network of `phase`'s policy (the skill policy in evaluation), flat for actors.
    pub fn policy_weights(&self, phase: Phase) -> (cdp_shared::wire::PolicyShape, Vec<f32>) {
        match phase {
            Phase::Exploration => self.explore_sac.actor_weights(),
            Phase::SkillLearning | Phase::Evaluation => self.skill_sac.actor_weights(),
        }
    }
}
