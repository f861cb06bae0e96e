//! Random-action rollouts: the simplest driver of a [`VecEnv`].
//!
//! Used by `cdp-actor random` (the foundation's main job), the environment
//! benchmark and the tests. Actions are uniform in `[-1, 1]`, drawn from a
//! seeded generator, so two runs with the same seed step identically.

use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::{EnvError, StepBatch, VecEnv};

/// What a random rollout did and how fast.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutStats {
    /// Registry name of the env.
    pub env: String,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Env steps taken in total (over all envs).
    pub steps: u64,
    /// Episodes that reached their time limit.
    pub episodes: u64,
    /// Mean true return of the finished episodes (NaN if none finished).
    pub mean_return: f64,
    /// Wall-clock seconds of the stepping (set-up excluded).
    pub seconds: f64,
    /// `steps / seconds`.
    pub steps_per_second: f64,
}

/// Step `env` with uniform random actions until at least `steps` env steps
/// (rounded up to whole batches) are taken. `progress` is called about once a
/// second with the steps taken so far.
pub fn random_rollout(
    env: &mut dyn VecEnv,
    steps: u64,
    seed: u64,
    mut progress: impl FnMut(u64, Duration),
) -> Result<RolloutStats, EnvError> {
    let spec = env.spec().clone();
    let n = env.num_envs();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut obs = vec![0.0; n * spec.obs_dim];
    let mut actions = vec![0.0f32; n * spec.act_dim];
    let mut out = StepBatch::new(&spec, n);
    let mut returns = vec![0.0f64; n];
    let (mut taken, mut episodes, mut return_sum) = (0u64, 0u64, 0.0f64);
    env.reset_all(&mut obs)?;
    let start = Instant::now();
    let mut last_report = start;
    while taken < steps {
        actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0));
        env.step(&actions, &mut out)?;
        for i in 0..n {
            returns[i] += f64::from(out.reward[i]);
            if out.truncated[i] {
                episodes += 1;
                return_sum += returns[i];
                returns[i] = 0.0;
            }
        }
        taken += n as u64;
        if last_report.elapsed() >= Duration::from_secs(1) {
            last_report = Instant::now();
            progress(taken, start.elapsed());
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(RolloutStats {
        env: spec.name,
        num_envs: n,
        steps: taken,
        episodes,
        mean_return: if episodes > 0 { return_sum / episodes as f64 } else { f64::NAN },
        seconds,
        steps_per_second: taken as f64 / seconds.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Nav2d, Nav2dConfig};

    #[test]
    fn counts_whole_batches_and_episodes_and_is_seeded() {
        let run = |seed| {
            let mut env = Nav2d::new(Nav2dConfig { episode_len: 10, ..Default::default() }, 3).unwrap();
            random_rollout(&mut env, 100, seed, |_, _| {}).unwrap()
        };
        let a = run(7);
        // 100 steps over 3 envs = 34 batches = 102 steps; 3 envs x 3 full episodes of 10.
        assert_eq!((a.steps, a.episodes), (102, 9));
        assert!(a.mean_return < 0.0, "distance reward is negative: {}", a.mean_return);
        assert_eq!(a.mean_return, run(7).mean_return);
        assert_ne!(a.mean_return, run(8).mean_return);
    }
}
