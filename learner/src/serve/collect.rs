//! The evaluation's episodes as they arrive from the actors: K x
//! `schedule.eval_episodes` whole deterministic episodes, in the layout
//! `eval::score` takes.

use std::collections::HashMap;

use crate::eval::EvalRollouts;
use crate::replay::Transition;

/// The evaluation episodes gathered so far.
pub(super) struct EvalCollector {
    per_skill: usize,
    episode_len: usize,
    /// Open episodes by episode id.
    open: HashMap<u64, (usize, Episode)>,
    /// Finished episodes per skill (at most `per_skill` each).
    done: Vec<Vec<Episode>>,
}

/// One episode's start observation, and its next observations, states and rewards step by step.
#[derive(Debug, Clone, Default)]
struct Episode {
    start: Vec<f32>,
    next_obs: Vec<f32>,
    states: Vec<f32>,
    rewards: Vec<f32>,
}

impl EvalCollector {
    pub(super) fn new(skills: usize, per_skill: usize, episode_len: usize) -> Self {
        Self { per_skill, episode_len, open: HashMap::new(), done: vec![Vec::new(); skills] }
    }

    pub(super) fn add(&mut self, tr: &Transition) {
        let z = tr.z as usize;
        if z >= self.done.len() || (tr.t == 0) == self.open.contains_key(&tr.episode) {
            return; // a skill we do not know, or an episode we did not see start
        }
        let (_, e) = self.open.entry(tr.episode).or_insert_with(|| (z, Episode { start: tr.obs.to_vec(), ..Default::default() }));
        if e.next_obs.len() != tr.t as usize * tr.next_obs.len() {
            self.open.remove(&tr.episode); // a gap: this episode cannot count
            return;
        }
        e.next_obs.extend_from_slice(tr.next_obs);
        e.states.extend_from_slice(tr.state);
        e.rewards.push(tr.reward);
        if tr.t as usize + 1 == self.episode_len {
            let (z, episode) = self.open.remove(&tr.episode).expect("just inserted");
            if self.done[z].len() < self.per_skill {
                self.done[z].push(episode);
            }
        }
    }

    pub(super) fn collected(&self) -> usize {
        self.done.iter().map(Vec::len).sum()
    }

    pub(super) fn complete(&self) -> bool {
        self.done.iter().all(|d| d.len() == self.per_skill)
    }

    /// The episodes in [`EvalRollouts`]' `[t][i]` layout, skill-major.
    pub(super) fn rollouts(&self, obs_dim: usize, state_dim: usize) -> EvalRollouts {
        let l = self.episode_len;
        let (mut next_obs, mut states, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        let start_obs = self.done.iter().flatten().flat_map(|e| e.start.iter().copied()).collect();
        for t in 0..l {
            for e in self.done.iter().flatten() {
                next_obs.extend_from_slice(&e.next_obs[t * obs_dim..(t + 1) * obs_dim]);
                states.extend_from_slice(&e.states[t * state_dim..(t + 1) * state_dim]);
                rewards.push(e.rewards[t]);
            }
        }
        EvalRollouts { episodes_per_skill: self.per_skill, episode_len: l, start_obs, next_obs, states, rewards }
    }
}

