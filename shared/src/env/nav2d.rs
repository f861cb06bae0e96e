//! Nav2D: the 2-D navigation room of the paper's section 5.
//!
//! State s = (x, y) in the room [-1, 1]^2, bounded by walls; every episode
//! starts at (0, 0). Action a in [-1, 1]^2 moves the agent deterministically:
//!
//! ```text
//! s' = clip(s + step_size * a, -1, 1)        step_size = 0.05
//! ```
//!
//! Episodes last `episode_len` (100) steps and end by truncation only.
//! Evaluation episodes (after [`VecEnv::set_evaluation`]) start at a point
//! drawn uniformly from `[-eval_start_noise, eval_start_noise]^2` (0.05, one
//! full step, by default), so that a deterministic skill's episodes differ
//! and its figures have a spread; training episodes always start at (0, 0).
//! The
//! true reward, seen only by the oracle teacher and the metrics, is
//! `-||s' - g||` (`distance`) or `exp(-||s' - g||^2 / (2 sigma^2))`
//! (`gaussian`), with goal g = (0.75, 0.75) by default. The *true preferred
//! region* at beta is the set of states whose true reward, normalised over
//! the whole room by the run's [`RegionRule`] (min-max, or the fraction of
//! the room with a lower reward), exceeds beta ([`Nav2dTask::region`]).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::{ensure, ConfigError};
use crate::region::RegionRule;

use super::{check_len, check_step_batch, clip_actions, EnvError, EnvSpec, StepBatch, VecEnv};

/// Half-width of the square room: states lie in [-ROOM, ROOM]^2.
pub const ROOM: f64 = 1.0;

/// The shape of Nav2D's true reward as a function of the distance to the goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Nav2dRewardShape {
    /// `-||s - g||`.
    #[default]
    Distance,
    /// `exp(-||s - g||^2 / (2 sigma^2))`.
    Gaussian,
}

/// Settings of the Nav2D room (`[env]` with `name = "nav2d"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Nav2dConfig {
    /// Goal g of the true reward, inside the room. Default (0.75, 0.75), the top-right corner region.
    pub goal: [f64; 2],
    /// Shape of the true reward: `distance` (default) or `gaussian`.
    pub reward: Nav2dRewardShape,
    /// Width sigma of the `gaussian` reward (ignored by `distance`). Default 0.3.
    pub sigma: f64,
    /// Steps per episode; the last is a truncation. Default 100.
    pub episode_len: usize,
    /// Distance moved by a full-scale action in one step. Default 0.05.
    pub step_size: f64,
    /// Evaluation episodes start uniformly in [-eval_start_noise, eval_start_noise]^2
    /// around (0, 0), so a skill's episodes differ (training ones start at (0, 0)).
    /// 0 makes the evaluation deterministic: a skill's episodes are copies. Default 0.05.
    pub eval_start_noise: f64,
}

impl Default for Nav2dConfig {
    fn default() -> Self {
        Self { goal: [0.75, 0.75], reward: Nav2dRewardShape::Distance, sigma: 0.3, episode_len: 100, step_size: 0.05, eval_start_noise: 0.05 }
    }
}

impl Nav2dConfig {
    /// Reject settings that cannot describe a room, naming the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.goal.iter().all(|g| g.is_finite() && g.abs() <= ROOM), "env.goal", format!("{:?}", self.goal), "must lie inside the room [-1, 1]^2")?;
        ensure(self.sigma.is_finite() && self.sigma > 0.0, "env.sigma", self.sigma, "must be a positive number")?;
        ensure(self.episode_len >= 1, "env.episode_len", self.episode_len, "must be at least 1")?;
        ensure(self.step_size.is_finite() && self.step_size > 0.0, "env.step_size", self.step_size, "must be a positive number")?;
        ensure(
            self.eval_start_noise.is_finite() && (0.0..=0.5).contains(&self.eval_start_noise),
            "env.eval_start_noise",
            self.eval_start_noise,
            "must lie in [0, 0.5] (a half-width around the start (0, 0))",
        )
    }

    /// The oracle's task: goal and reward shape.
    pub fn task(&self) -> Nav2dTask {
        Nav2dTask { goal: self.goal, shape: self.reward, sigma: self.sigma }
    }
}

/// The true reward of Nav2D and the true preferred region it induces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nav2dTask {
    pub goal: [f64; 2],
    pub shape: Nav2dRewardShape,
    pub sigma: f64,
}

impl Nav2dTask {
    /// The true reward at (x, y).
    pub fn reward(&self, x: f64, y: f64) -> f64 {
        let d = (x - self.goal[0]).hypot(y - self.goal[1]);
        self.reward_at_distance(d)
    }

    fn reward_at_distance(&self, d: f64) -> f64 {
        match self.shape {
            Nav2dRewardShape::Distance => -d,
            Nav2dRewardShape::Gaussian => (-d * d / (2.0 * self.sigma * self.sigma)).exp(),
        }
    }

    /// Minimum and maximum of the true reward over the whole room. Both
    /// shapes decrease with the distance to the goal, so the maximum is at
    /// the goal (inside the room) and the minimum at the farthest corner.
    pub fn reward_range(&self) -> (f64, f64) {
        let far = (ROOM + self.goal[0].abs()).hypot(ROOM + self.goal[1].abs());
        (self.reward_at_distance(far), self.reward_at_distance(0.0))
    }

    /// The true reward at (x, y), min-max normalised over the room into [0, 1].
    pub fn normalised(&self, x: f64, y: f64) -> f64 {
        let (lo, hi) = self.reward_range();
        (self.reward(x, y) - lo) / (hi - lo)
    }

    /// The true preferred region at `beta` read by `rule`, over the room.
    /// Both reward shapes fall with the distance to the goal, so either rule
    /// gives a disc around the goal (clipped by the walls): the states whose
    /// true reward exceeds a threshold.
    pub fn region(&self, beta: f64, rule: RegionRule) -> TrueRegion {
        let threshold = match rule {
            RegionRule::MinMax => {
                let (lo, hi) = self.reward_range();
                lo + beta * (hi - lo)
            }
            RegionRule::Quantile => {
                // |{g in grid : r(g) < r}| / n > beta  <=>  r > the grid's reward at
                // rank floor(beta n), counted from the lowest. (The region rule
                // counts a tie as below, `<=`; here the few grid points exactly at
                // the threshold's distance from the goal stay out, which keeps the
                // true region of every report made so far.)
                let mut r: Vec<f64> = Self::grid(REGION_GRID).map(|(x, y)| self.reward(x, y)).collect();
                r.sort_by(f64::total_cmp);
                r[((beta * r.len() as f64).floor() as usize).min(r.len() - 1)]
            }
        };
        TrueRegion { task: *self, threshold }
    }

    /// The points of an `n x n` grid over the room, row-major from (-1, -1),
    /// the grid on which region precision and recall are measured (n = 101).
    pub fn grid(n: usize) -> impl Iterator<Item = (f64, f64)> {
        let step = if n > 1 { 2.0 * ROOM / (n - 1) as f64 } else { 0.0 };
        (0..n * n).map(move |k| (-ROOM + (k % n) as f64 * step, -ROOM + (k / n) as f64 * step))
    }
}

/// Points per side of the grid that stands for the whole room: the reference
/// of the quantile rule's true region, and where region precision and recall
/// are measured.
pub const REGION_GRID: usize = 101;

/// The true preferred region: the states whose true reward exceeds `threshold`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueRegion {
    pub task: Nav2dTask,
    pub threshold: f64,
}

impl TrueRegion {
    /// Whether (x, y) lies in the region.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        self.task.reward(x, y) > self.threshold
    }

    /// The beta at which `rule` gives this region again (the same threshold
    /// on the true reward): how one target reads under the other rule.
    pub fn beta_under(&self, rule: RegionRule) -> f64 {
        match rule {
            RegionRule::MinMax => {
                let (lo, hi) = self.task.reward_range();
                (self.threshold - lo) / (hi - lo)
            }
            RegionRule::Quantile => {
                // The quantile rule's threshold is the grid's reward at rank
                // floor(beta n): the rank of the first grid reward at or above this one.
                let grid: Vec<f64> = Nav2dTask::grid(REGION_GRID).map(|(x, y)| self.task.reward(x, y)).collect();
                let below = grid.iter().filter(|&&r| r < self.threshold).count();
                (below as f64 + 0.5) / grid.len() as f64
            }
        }
    }

    /// Fraction of the room (on the `n x n` grid) inside the region.
    pub fn area_fraction(&self, n: usize) -> f64 {
        let inside = Nav2dTask::grid(n).filter(|&(x, y)| self.contains(x, y)).count();
        inside as f64 / (n * n) as f64
    }
}

/// A batch of Nav2D rooms.
pub struct Nav2d {
    config: Nav2dConfig,
    task: Nav2dTask,
    spec: EnvSpec,
    /// (x, y) of each env, row-major.
    pos: Vec<f64>,
    /// Whether episodes are evaluation episodes (perturbed starts).
    evaluation: bool,
    /// Each env's generator of evaluation starts.
    rng: Vec<StdRng>,
    /// Steps taken in the current episode of each env.
    t: Vec<usize>,
    clipped: Vec<f32>,
}

impl Nav2d {
    pub fn new(config: Nav2dConfig, num_envs: usize) -> Result<Self, EnvError> {
        config.validate()?;
        let spec = EnvSpec {
            name: "nav2d".into(),
            obs_dim: 2,
            act_dim: 2,
            state_dim: 2,
            episode_len: config.episode_len,
            dt: 1.0,
            prior_index: None,
            obs_box: Some(vec![(-ROOM, ROOM); 2]),
        };
        let rng = (0..num_envs).map(|i| StdRng::seed_from_u64(i as u64)).collect();
        Ok(Self { task: config.task(), config, spec, pos: vec![0.0; 2 * num_envs], evaluation: false, rng, t: vec![0; num_envs], clipped: Vec::new() })
    }

    /// Where env `i`'s next episode starts: (0, 0), or in evaluation a draw around it.
    fn start(&mut self, i: usize) -> [f64; 2] {
        start(self.config.eval_start_noise, self.evaluation, &mut self.rng[i])
    }
}

/// (0, 0), or with `evaluation` a uniform draw from `[-noise, noise]^2`.
fn start(noise: f64, evaluation: bool, rng: &mut StdRng) -> [f64; 2] {
    if evaluation && noise > 0.0 {
        [rng.random_range(-noise..=noise), rng.random_range(-noise..=noise)]
    } else {
        [0.0, 0.0]
    }
}

impl VecEnv for Nav2d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.t.len()
    }

    fn reset_all(&mut self, obs: &mut [f32]) -> Result<(), EnvError> {
        check_len(&self.spec, "obs", obs.len(), self.pos.len())?;
        for i in 0..self.num_envs() {
            let s = self.start(i);
            self.pos[2 * i..2 * i + 2].copy_from_slice(&s);
            obs[2 * i] = s[0] as f32;
            obs[2 * i + 1] = s[1] as f32;
        }
        self.t.fill(0);
        Ok(())
    }

    fn set_evaluation(&mut self, on: bool) {
        self.evaluation = on;
    }

    fn reseed(&mut self, seed: u64) {
        for (i, rng) in self.rng.iter_mut().enumerate() {
            *rng = StdRng::seed_from_u64(seed.wrapping_add(i as u64));
        }
    }

    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<(), EnvError> {
        let n = self.num_envs();
        check_step_batch(&self.spec, n, out)?;
        let actions = clip_actions(&self.spec, n, actions, &mut self.clipped)?;
        let h = self.config.step_size;
        for i in 0..n {
            let p = &mut self.pos[2 * i..2 * i + 2];
            for d in 0..2 {
                p[d] = (p[d] + h * f64::from(actions[2 * i + d])).clamp(-ROOM, ROOM);
            }
            let (x, y) = (p[0], p[1]);
            out.next_obs[2 * i] = x as f32;
            out.next_obs[2 * i + 1] = y as f32;
            out.state[2 * i..2 * i + 2].copy_from_slice(&out.next_obs[2 * i..2 * i + 2]);
            out.reward[i] = self.task.reward(x, y) as f32;
            self.t[i] += 1;
            out.truncated[i] = self.t[i] >= self.config.episode_len;
            if out.truncated[i] {
                let s = start(self.config.eval_start_noise, self.evaluation, &mut self.rng[i]);
                self.pos[2 * i..2 * i + 2].copy_from_slice(&s);
                self.t[i] = 0;
            }
            out.obs[2 * i] = self.pos[2 * i] as f32;
            out.obs[2 * i + 1] = self.pos[2 * i + 1] as f32;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room(config: Nav2dConfig, n: usize) -> (Nav2d, StepBatch, Vec<f32>) {
        let env = Nav2d::new(config, n).unwrap();
        let out = StepBatch::new(env.spec(), n);
        (env, out, vec![0.0; 2 * n])
    }

    #[test]
    fn dynamics_walls_and_truncation() {
        let (mut env, mut out, mut obs) = room(Nav2dConfig { episode_len: 30, ..Default::default() }, 2);
        env.reset_all(&mut obs).unwrap();
        assert_eq!(obs, [0.0; 4]);
        // Env 0 moves right at full speed, env 1 half speed down-left, with an out-of-range action clipped.
        env.step(&[1.0, 0.0, -0.5, -7.0], &mut out).unwrap();
        assert_eq!(out.next_obs, [0.05, 0.0, -0.025, -0.05]);
        assert_eq!(out.obs, out.next_obs);
        let g = (0.75f64).hypot(0.75);
        assert!((f64::from(out.reward[0]) + (0.70f64).hypot(0.75)).abs() < 1e-6);
        assert!((f64::from(out.reward[1]) + (0.775f64).hypot(0.80)).abs() < 1e-6, "{} vs {g}", out.reward[1]);
        for _ in 1..29 {
            env.step(&[1.0, 0.0, -0.5, -7.0], &mut out).unwrap();
            assert!(!out.truncated[0]);
        }
        // The wall at x = 1 stops env 0 after 20 steps; step 30 is a truncation.
        assert_eq!(out.next_obs[0], 1.0);
        env.step(&[1.0, 0.0, -0.5, -7.0], &mut out).unwrap();
        assert_eq!(out.truncated, [true, true]);
        assert_eq!(out.next_obs[0], 1.0);
        assert_eq!(out.next_obs[3], -1.0);
        assert_eq!(out.obs, [0.0; 4], "a truncated episode restarts at the origin");
    }

    #[test]
    fn reward_shapes_and_range() {
        let task = Nav2dConfig::default().task();
        assert_eq!(task.reward(0.75, 0.75), 0.0);
        let (lo, hi) = task.reward_range();
        assert!((lo + (1.75f64).hypot(1.75)).abs() < 1e-12 && hi == 0.0);
        assert!((task.normalised(-1.0, -1.0)).abs() < 1e-12);
        let gauss = Nav2dConfig { reward: Nav2dRewardShape::Gaussian, ..Default::default() }.task();
        let d2: f64 = 0.25 * 0.25 + 0.5 * 0.5;
        assert!((gauss.reward(0.5, 0.25) - (-d2 / (2.0 * 0.09)).exp()).abs() < 1e-12);
        assert_eq!(gauss.reward(0.75, 0.75), 1.0);
    }

    #[test]
    fn min_max_true_region_is_a_disc_around_the_goal() {
        let task = Nav2dConfig::default().task();
        let region = task.region(0.75, RegionRule::MinMax);
        // norm > 0.75 <=> distance < 0.25 * 1.75 * sqrt(2) = 0.6187.
        let radius = 0.25 * (1.75f64).hypot(1.75);
        assert!(region.contains(0.75, 0.75));
        assert!(region.contains(0.75 - radius + 1e-3, 0.75));
        assert!(!region.contains(0.75 - radius - 1e-3, 0.75));
        assert!(!region.contains(0.0, 0.0), "the start lies outside the preferred region");
        // The area: a disc of that radius clipped by the walls at x = 1 and y = 1.
        let frac = region.area_fraction(101);
        assert!(frac > 0.15 && frac < 0.25, "{frac}");
        assert!(task.region(0.0, RegionRule::MinMax).area_fraction(101) > 0.99);
        // The gaussian bump is narrow: at the same beta its min-max region is far smaller.
        let gauss = Nav2dConfig { reward: Nav2dRewardShape::Gaussian, ..Default::default() }.task();
        assert!(gauss.region(0.75, RegionRule::MinMax).area_fraction(101) < 0.05);
    }

    #[test]
    fn quantile_true_region_covers_one_minus_beta_of_the_room_on_either_shape() {
        for goal in [[0.75, 0.75], [-0.5, 0.3], [0.0, 0.0]] {
            for beta in [0.5, 0.75, 0.9] {
                let d = Nav2dConfig { goal, ..Default::default() }.task().region(beta, RegionRule::Quantile);
                let g = Nav2dConfig { goal, reward: Nav2dRewardShape::Gaussian, ..Default::default() }.task().region(beta, RegionRule::Quantile);
                let (fd, fg) = (d.area_fraction(REGION_GRID), g.area_fraction(REGION_GRID));
                assert!((fd - (1.0 - beta)).abs() < 0.005 && (fg - (1.0 - beta)).abs() < 0.005, "goal {goal:?} beta {beta}: {fd} {fg}");
                // The same states: both shapes order the room by the distance to the goal.
                let same = Nav2dTask::grid(REGION_GRID).filter(|&(x, y)| d.contains(x, y) == g.contains(x, y)).count();
                assert!(same as f64 > 0.995 * (REGION_GRID * REGION_GRID) as f64, "goal {goal:?} beta {beta}: {same}");
            }
        }
    }

    #[test]
    fn a_region_reads_back_under_either_rule() {
        for (goal, shape) in [([0.75, 0.75], Nav2dRewardShape::Distance), ([-0.8, -0.4], Nav2dRewardShape::Gaussian)] {
            let task = Nav2dConfig { goal, reward: shape, ..Default::default() }.task();
            for beta in [0.8, 0.9] {
                let q = task.region(beta, RegionRule::Quantile);
                let m = task.region(q.beta_under(RegionRule::MinMax), RegionRule::MinMax);
                let same = Nav2dTask::grid(REGION_GRID).filter(|&(x, y)| q.contains(x, y) == m.contains(x, y)).count();
                assert!(same as f64 >= 0.999 * (REGION_GRID * REGION_GRID) as f64, "{goal:?} {beta}: {same}");
                assert!((q.beta_under(RegionRule::Quantile) - beta).abs() < 1e-3, "{}", q.beta_under(RegionRule::Quantile));
                let back = task.region(m.beta_under(RegionRule::Quantile), RegionRule::Quantile);
                assert!((back.area_fraction(REGION_GRID) - q.area_fraction(REGION_GRID)).abs() < 0.002);
            }
        }
    }

    #[test]
    fn bad_configs_are_named() {
        for (cfg, needle) in [
            (Nav2dConfig { goal: [1.5, 0.0], ..Default::default() }, "goal"),
            (Nav2dConfig { sigma: 0.0, ..Default::default() }, "sigma"),
            (Nav2dConfig { episode_len: 0, ..Default::default() }, "episode_len"),
            (Nav2dConfig { step_size: f64::NAN, ..Default::default() }, "step_size"),
            (Nav2dConfig { eval_start_noise: -0.1, ..Default::default() }, "eval_start_noise"),
        ] {
            let err = Nav2d::new(cfg, 1).err().expect("invalid config accepted").to_string();
            assert!(err.contains(needle), "{err}");
        }
    }

    #[test]
    fn evaluation_starts_are_perturbed_reproducibly_and_training_starts_are_not() {
        let (mut env, mut out, mut obs) = room(Nav2dConfig { episode_len: 2, ..Default::default() }, 3);
        env.reset_all(&mut obs).unwrap();
        assert_eq!(obs, [0.0; 6], "training episodes start at the origin");
        env.set_evaluation(true);
        env.reseed(11);
        env.reset_all(&mut obs).unwrap();
        let first = obs.clone();
        assert!(first.iter().all(|v| v.abs() <= 0.05) && first.iter().any(|&v| v != 0.0), "{first:?}");
        assert_ne!(first[0..2], first[2..4], "each env draws its own start");
        // The episode after a truncation starts at a new draw, also in evaluation.
        env.step(&[0.0; 6], &mut out).unwrap();
        assert_eq!(out.next_obs, first, "a zero action stays at the start");
        env.step(&[0.0; 6], &mut out).unwrap();
        assert!(out.truncated[0] && out.obs != first && out.obs.iter().all(|v| v.abs() <= 0.05));
        // The same seed gives the same starts; training mode gives the origin again.
        env.reseed(11);
        env.reset_all(&mut obs).unwrap();
        assert_eq!(obs, first);
        env.set_evaluation(false);
        env.reset_all(&mut obs).unwrap();
        assert_eq!(obs, [0.0; 6]);
        // No noise: evaluation starts at the origin too.
        let (mut still, _, mut obs) = room(Nav2dConfig { eval_start_noise: 0.0, ..Default::default() }, 2);
        still.set_evaluation(true);
        still.reset_all(&mut obs).unwrap();
        assert_eq!(obs, [0.0; 4]);
    }

    #[test]
    fn nan_action_is_an_error_and_changes_nothing() {
        let (mut env, mut out, mut obs) = room(Nav2dConfig::default(), 1);
        env.reset_all(&mut obs).unwrap();
        assert!(env.step(&[f32::NAN, 0.0], &mut out).is_err());
        env.step(&[1.0, 1.0], &mut out).unwrap();
        assert_eq!(out.next_obs, [0.05, 0.05]);
    }
}
