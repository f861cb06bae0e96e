//! The episode loop's bookkeeping, written once: an env batch and where each
//! env stands in its episode (its skill z, its episode id, its step t). An
//! actor process, the in-process trainer and the learner's evaluation all
//! step their envs through it; what differs between them is only who picks
//! a new episode's skill and id ([`Starts`]) and where the transitions go.
//!
//! ```text
//! reset_all(starts)      every env reset; each starts an episode (skill, then id, in env order)
//! step(actions)          every env steps; tag(i) is env i's (episode, t, z) of that step
//! advance(starts)        t + 1; an env whose episode was cut (truncated) starts the next one;
//!                        the observations move on to the step's
//! ```

use serde::{Deserialize, Serialize};

use super::{EnvError, StepBatch, VecEnv};
use crate::wire::EpisodeTag;

/// Who picks what a new episode gets. Called once per new episode, the
/// skill first, then the id, in env order: the draws of a seeded run keep
/// their order whichever loop runs it.
pub trait Starts {
    /// The skill of env `env`'s next episode.
    fn skill(&mut self, env: usize) -> usize;
    /// The next episode's id (unique within the run).
    fn episode_id(&mut self) -> u64;
}

/// Where each env stands in its episode; what a checkpoint keeps of the loop.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Slots {
    pub z: Vec<usize>,
    pub episode: Vec<u64>,
    pub t: Vec<u32>,
}

impl Slots {
    fn new(n: usize) -> Self {
        Self { z: vec![0; n], episode: vec![0; n], t: vec![0; n] }
    }

    fn start(&mut self, i: usize, starts: &mut impl Starts) {
        self.z[i] = starts.skill(i);
        self.episode[i] = starts.episode_id();
        self.t[i] = 0;
    }
}

/// An env batch stepped episode by episode.
pub struct Episodes {
    pub env: Box<dyn VecEnv>,
    /// The observation every env acts on next (`n * obs_dim`).
    pub obs: Vec<f32>,
    /// The last step's results.
    pub out: StepBatch,
    pub slots: Slots,
}

impl Episodes {
    pub fn new(env: Box<dyn VecEnv>) -> Self {
        let (n, spec) = (env.num_envs(), env.spec().clone());
        Self { obs: vec![0.0; n * spec.obs_dim], out: StepBatch::new(&spec, n), slots: Slots::new(n), env }
    }

    /// Envs in the batch.
    pub fn len(&self) -> usize {
        self.slots.z.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.z.is_empty()
    }

    /// Reset every env; each starts a fresh episode.
    pub fn reset_all(&mut self, starts: &mut impl Starts) -> Result<(), EnvError> {
        self.reset_envs()?;
        for i in 0..self.len() {
            self.slots.start(i, starts);
        }
        Ok(())
    }

    /// Reset every env and keep the slots (their episodes were drawn already:
    /// a run resumed from a checkpoint at an episode boundary).
    pub fn reset_envs(&mut self) -> Result<(), EnvError> {
        self.env.reset_all(&mut self.obs)
    }

    /// Every env acts `actions` (`n * act_dim`) on [`Episodes::obs`].
    pub fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.env.step(actions, &mut self.out)
    }

    /// Env `i`'s place in its episode at the step just made.
    pub fn tag(&self, i: usize) -> EpisodeTag {
        EpisodeTag { episode: self.slots.episode[i], t: self.slots.t[i], z: self.slots.z[i] as u32 }
    }

    /// Past the step just made: each env's t moves on, an env whose episode
    /// was cut starts the next one, and the observations become the step's.
    /// Returns how many episodes ended.
    pub fn advance(&mut self, starts: &mut impl Starts) -> usize {
        let mut ended = 0;
        for i in 0..self.len() {
            self.slots.t[i] += 1;
            if self.out.truncated[i] {
                ended += 1;
                self.slots.start(i, starts);
            }
        }
        self.obs.copy_from_slice(&self.out.obs);
        ended
    }

    /// Every env has just started an episode.
    pub fn at_boundary(&self) -> bool {
        self.slots.t.iter().all(|&t| t == 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::EnvConfig;

    /// Skills 0, 1, 2, ... and ids 100, 101, ... in the order they are asked for.
    struct Counting {
        skills: usize,
        ids: u64,
        asked: Vec<(char, usize)>,
    }

    impl Starts for Counting {
        fn skill(&mut self, env: usize) -> usize {
            self.asked.push(('z', env));
            self.skills += 1;
            self.skills - 1
        }

        fn episode_id(&mut self) -> u64 {
            self.asked.push(('e', 0));
            self.ids += 1;
            self.ids - 1
        }
    }

    /// Each env's episode runs its length, then the next starts with a new
    /// skill and id; the draws come skill then id, env by env.
    #[test]
    fn episodes_run_their_length_and_the_next_gets_a_new_skill_and_id() {
        let env = EnvConfig::by_name("nav2d").unwrap().build(2, 7).unwrap();
        let len = env.spec().episode_len;
        let act = env.spec().act_dim;
        let mut e = Episodes::new(env);
        let mut starts = Counting { skills: 0, ids: 100, asked: Vec::new() };
        e.reset_all(&mut starts).unwrap();
        assert_eq!(starts.asked, [('z', 0), ('e', 0), ('z', 1), ('e', 0)]);
        assert!(e.at_boundary());
        let mut ended = 0;
        for step in 0..len {
            e.step(&vec![0.5; 2 * act]).unwrap();
            assert_eq!((e.tag(1).t as usize, e.tag(1).episode, e.tag(1).z), (step, 101, 1));
            let before = e.out.obs.clone();
            ended += e.advance(&mut starts);
            assert_eq!(e.obs, before, "the observations move on to the step's");
        }
        assert_eq!(ended, 2, "both episodes were cut at their length");
        assert!(e.at_boundary());
        assert_eq!((e.slots.z.clone(), e.slots.episode.clone()), (vec![2, 3], vec![102, 103]));
    }
}
