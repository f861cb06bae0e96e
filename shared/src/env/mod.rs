//! Environments behind one batched interface, [`VecEnv`].
//!
//! An actor owns one `VecEnv` of E environments and drives it with flat `f32`
//! buffers: `E * obs_dim` observations in, `E * act_dim` actions out. The trait
//! is all an actor knows about an environment; the learner sees only the
//! [`EnvSpec`] shapes. Nothing here knows about IPC or neural networks.
//!
//! Episodes have a fixed length and no terminal states: the last step of an
//! episode is a *truncation* (bootstrap through it). [`VecEnv::step`] resets
//! finished environments itself and reports both the true successor `s'`
//! ([`StepBatch::next_obs`]) and the observation to act on next
//! ([`StepBatch::obs`], the fresh reset observation where an episode ended).
//!
//! Actions: finite values outside `[-1, 1]` are clipped to it, and the clipped
//! action is what the dynamics and any control cost see. A NaN or infinite
//! action is an error ([`EnvError::NonFiniteAction`]) that names the env and
//! the dimension.

pub mod episodes;
pub mod half_cheetah;
pub mod nav2d;
pub mod random;

use serde::{Deserialize, Serialize};

pub use episodes::{Episodes, Slots, Starts};
pub use half_cheetah::{HalfCheetah, HalfCheetahConfig, HalfCheetahTask, SideView};
pub use nav2d::{Nav2d, Nav2dConfig, Nav2dRewardShape, Nav2dTask};
pub use random::{random_rollout, RolloutStats};

/// Shapes and timing of an environment: everything the learner may know of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name (`nav2d`, `half_cheetah`).
    pub name: String,
    /// Length of one observation vector.
    pub obs_dim: usize,
    /// Length of one action vector; every component lies in `[-1, 1]`.
    pub act_dim: usize,
    /// Length of the full physical state reported after each step, for the
    /// oracle teacher and the labeler's drawings (Nav2D: x, y; HalfCheetah:
    /// qpos ++ qvel, 18 numbers, root x first).
    pub state_dim: usize,
    /// Steps per episode; the last one is a truncation.
    pub episode_len: usize,
    /// Simulated seconds per step.
    pub dt: f64,
    /// Index into the observation of the hand-written prior feature f(s) of
    /// the "manual prior" baseline (HalfCheetah: root x velocity), if any.
    pub prior_index: Option<usize>,
    /// The box, one (low, high) per observation component, that the env's
    /// states fill: every point in it is a state the agent can reach (Nav2D's
    /// room). `None` where no such box is known (HalfCheetah). The preferred
    /// region's uniform reference states are drawn from it.
    #[serde(default)]
    pub obs_box: Option<Vec<(f64, f64)>>,
}

/// Output buffers of one [`VecEnv::step`], owned by the caller and reused.
#[derive(Debug, Clone, Default)]
pub struct StepBatch {
    /// `E * obs_dim`: the true successor observation s' of each env.
    pub next_obs: Vec<f32>,
    /// `E * obs_dim`: what to act on next: `next_obs`, or the reset
    /// observation of a new episode where the last one was truncated.
    pub obs: Vec<f32>,
    /// `E`: the true task reward of the transition (what the oracle sees).
    pub reward: Vec<f32>,
    /// `E`: the step ended its episode by the time limit.
    pub truncated: Vec<bool>,
    /// `E * state_dim`: the full physical state after the step (before any reset).
    pub state: Vec<f32>,
}

impl StepBatch {
    /// Buffers sized for `num_envs` environments of `spec`.
    pub fn new(spec: &EnvSpec, num_envs: usize) -> Self {
        Self {
            next_obs: vec![0.0; num_envs * spec.obs_dim],
            obs: vec![0.0; num_envs * spec.obs_dim],
            reward: vec![0.0; num_envs],
            truncated: vec![false; num_envs],
            state: vec![0.0; num_envs * spec.state_dim],
        }
    }
}

/// Why an environment refused a call.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("{env}: action buffer has {got} values, expected {expected} ({num_envs} envs x {act_dim} dims)")]
    ActionShape { env: String, got: usize, expected: usize, num_envs: usize, act_dim: usize },
    #[error("{env}: {what} buffer has {got} values, expected {expected}")]
    BufferShape { env: String, what: &'static str, got: usize, expected: usize },
    #[error("{env}: action of env {index}, dimension {dim} is {value} (actions must be finite)")]
    NonFiniteAction { env: String, index: usize, dim: usize, value: f32 },
    #[error("{env}: invalid configuration: {message}")]
    Config { env: String, message: String },
    #[error("invalid configuration: {0}")]
    Setting(#[from] crate::config::ConfigError),
    #[error("{env}: cannot load the model {path}: {message}")]
    Model { env: String, path: String, message: String },
    #[error("{env}: simulation diverged in env {index} (non-finite state after a step)")]
    Diverged { env: String, index: usize },
}

/// A batch of E environments of one kind, stepped together.
pub trait VecEnv: Send {
    /// Shapes and timing.
    fn spec(&self) -> &EnvSpec;
    /// E, the number of environments in the batch.
    fn num_envs(&self) -> usize;
    /// Start a new episode in every env; writes `E * obs_dim` observations.
    fn reset_all(&mut self, obs: &mut [f32]) -> Result<(), EnvError>;
    /// Apply `E * act_dim` actions (see the module docs for clipping), advance
    /// every env one step, reset those whose episode ended, fill `out`.
    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<(), EnvError>;
    /// Restart every env's random generator from `seed` (env i from `seed + i`).
    /// Deterministic envs have nothing to reseed. A training loop reseeds at
    /// each checkpoint boundary, so a run resumed there continues exactly.
    fn reseed(&mut self, _seed: u64) {}
    /// Whether the episodes from the next reset on are evaluation episodes
    /// (`true`) or training ones. An env whose evaluation episodes start
    /// elsewhere than its training ones (Nav2D's `eval_start_noise`) draws
    /// those starts from its generator; the others ignore it.
    fn set_evaluation(&mut self, _on: bool) {}
}

/// Which environment, with its settings: the `[env]` table of a run's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvConfig {
    /// The 2-D navigation room of the paper's section 5.
    Nav2d(Nav2dConfig),
    /// MuJoCo HalfCheetah as Gymnasium's HalfCheetah-v5.
    HalfCheetah(HalfCheetahConfig),
}

/// The registry names [`EnvConfig`] accepts, for messages and `--help`.
pub const ENV_NAMES: [&str; 2] = ["nav2d", "half_cheetah"];

impl EnvConfig {
    /// The default configuration of the env called `name`, or an error that
    /// lists the valid names.
    pub fn by_name(name: &str) -> Result<Self, EnvError> {
        match name {
            "nav2d" => Ok(Self::Nav2d(Nav2dConfig::default())),
            "half_cheetah" => Ok(Self::HalfCheetah(HalfCheetahConfig::default())),
            other => Err(EnvError::Config {
                env: other.to_string(),
                message: format!("unknown environment '{other}'; valid: {}", ENV_NAMES.join(", ")),
            }),
        }
    }

    /// The registry name of this configuration.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Nav2d(_) => "nav2d",
            Self::HalfCheetah(_) => "half_cheetah",
        }
    }

    /// What of an env state (`EnvSpec::state_dim` values) the skill figures
    /// draw: Nav2D the position (x, y), HalfCheetah the x-velocity. An
    /// evaluation report keeps this of each skill's first episode, so
    /// `cdp plot` draws the same figure from a report as from a run log.
    pub fn drawn(&self, state: &[f32]) -> Vec<f32> {
        match self {
            Self::Nav2d(_) => state[..2].to_vec(),
            Self::HalfCheetah(_) => vec![state[half_cheetah::STATE_VX]],
        }
    }

    /// Refuse settings the env cannot run with, naming the field.
    pub fn validate(&self) -> Result<(), crate::config::ConfigError> {
        match self {
            EnvConfig::Nav2d(c) => c.validate(),
            EnvConfig::HalfCheetah(c) => c.validate(),
        }
    }

    /// The shapes of this env (builds one to read them).
    pub fn spec(&self) -> Result<EnvSpec, EnvError> {
        Ok(self.build(1, 0)?.spec().clone())
    }

    /// Build a batch of `num_envs` environments; env i draws its reset noise
    /// from a generator seeded with `seed + i`.
    pub fn build(&self, num_envs: usize, seed: u64) -> Result<Box<dyn VecEnv>, EnvError> {
        if num_envs == 0 {
            return Err(EnvError::Config { env: self.name().into(), message: "num_envs must be at least 1".into() });
        }
        Ok(match self {
            Self::Nav2d(c) => {
                let mut env = Nav2d::new(c.clone(), num_envs)?;
                env.reseed(seed);
                Box::new(env)
            }
            Self::HalfCheetah(c) => Box::new(HalfCheetah::new(c.clone(), num_envs, seed)?),
        })
    }
}

/// Check a flat action buffer and return it clipped to `[-1, 1]`, or say
/// which value is wrong. Shared by every env so all treat actions alike.
pub(crate) fn clip_actions<'a>(
    spec: &EnvSpec,
    num_envs: usize,
    actions: &[f32],
    clipped: &'a mut Vec<f32>,
) -> Result<&'a [f32], EnvError> {
    let expected = num_envs * spec.act_dim;
    if actions.len() != expected {
        return Err(EnvError::ActionShape {
            env: spec.name.clone(),
            got: actions.len(),
            expected,
            num_envs,
            act_dim: spec.act_dim,
        });
    }
    if let Some(k) = actions.iter().position(|a| !a.is_finite()) {
        return Err(EnvError::NonFiniteAction {
            env: spec.name.clone(),
            index: k / spec.act_dim,
            dim: k % spec.act_dim,
            value: actions[k],
        });
    }
    clipped.clear();
    clipped.extend(actions.iter().map(|a| a.clamp(-1.0, 1.0)));
    Ok(clipped)
}

/// Check that a caller's buffer has the length the spec implies.
pub(crate) fn check_len(spec: &EnvSpec, what: &'static str, got: usize, expected: usize) -> Result<(), EnvError> {
    if got == expected {
        Ok(())
    } else {
        Err(EnvError::BufferShape { env: spec.name.clone(), what, got, expected })
    }
}

/// Check every buffer of a [`StepBatch`] against the spec and batch size.
pub(crate) fn check_step_batch(spec: &EnvSpec, num_envs: usize, out: &StepBatch) -> Result<(), EnvError> {
    check_len(spec, "next_obs", out.next_obs.len(), num_envs * spec.obs_dim)?;
    check_len(spec, "obs", out.obs.len(), num_envs * spec.obs_dim)?;
    check_len(spec, "reward", out.reward.len(), num_envs)?;
    check_len(spec, "truncated", out.truncated.len(), num_envs)?;
    check_len(spec, "state", out.state.len(), num_envs * spec.state_dim)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EnvSpec {
        EnvSpec { name: "t".into(), obs_dim: 2, act_dim: 2, state_dim: 2, episode_len: 3, dt: 1.0, prior_index: None, obs_box: None }
    }

    #[test]
    fn clipping_and_non_finite_actions() {
        let mut buf = Vec::new();
        let clipped = clip_actions(&spec(), 2, &[2.0, -3.0, 0.5, -1.0], &mut buf).unwrap();
        assert_eq!(clipped, &[1.0, -1.0, 0.5, -1.0]);
        let err = clip_actions(&spec(), 2, &[0.0, 0.0, 0.0, f32::NAN], &mut buf).unwrap_err();
        assert!(matches!(err, EnvError::NonFiniteAction { index: 1, dim: 1, .. }), "{err}");
        assert!(err.to_string().contains("env 1, dimension 1 is NaN"), "{err}");
        let err = clip_actions(&spec(), 2, &[0.0; 3], &mut buf).unwrap_err();
        assert!(err.to_string().contains("3 values, expected 4"), "{err}");
    }

    #[test]
    fn unknown_env_name_lists_the_valid_ones() {
        let err = EnvConfig::by_name("ant").unwrap_err().to_string();
        assert!(err.contains("unknown environment 'ant'") && err.contains("nav2d, half_cheetah"), "{err}");
        let err = serde_json::from_str::<EnvConfig>(r#"{"name":"ant"}"#).unwrap_err().to_string();
        assert!(err.contains("nav2d") && err.contains("half_cheetah"), "{err}");
    }

    #[test]
    fn unknown_config_fields_are_rejected() {
        let err = serde_json::from_str::<EnvConfig>(r#"{"name":"nav2d","gaol":[0,0]}"#).unwrap_err().to_string();
        assert!(err.contains("gaol"), "{err}");
        let ok: EnvConfig = serde_json::from_str(r#"{"name":"nav2d","goal":[0.5,-0.5]}"#).unwrap();
        assert!(matches!(ok, EnvConfig::Nav2d(c) if c.goal == [0.5, -0.5]));
    }
}
