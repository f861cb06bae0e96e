//! The learning core of CDP and its baselines: the phases of EDL with the
//! preference-guided exploration of the paper's Algorithm 1.
//!
//! [`Learner`] is driven from outside: the caller feeds it transitions
//! ([`Learner::observe`]), lets it train ([`Learner::train`]), forwards its
//! preference queries to a teacher ([`Learner::take_queries`]) and hands the
//! answers back ([`Learner::answer`]). It never waits for an answer: SAC keeps
//! updating while queries are out, and a reward round is fitted when all of
//! its answers are in. The in-process loop ([`crate::inproc`]) and the
//! learner process both drive it this way.
//!
//! Exploration phase (Algorithm 1), every `reward_every` / `discovery_every` env steps:
//! ```text
//! (a) queries -> labels -> fit r_hat by Bradley-Terry                   (eqs. 4-5)
//! (b) S_hat = { s' in buffer : norm(r_hat(s')) > beta }                 (eq. 6)
//! (c) train q_phi on S_hat, or on f_psi(S_hat)                          (eqs. 2, 13)
//! (d) SAC on r_z(s') = c_pref r_hat(s') - c_dens log rho(s'|z) + c_div log q(s_hat'|z)   (eq. 12)
//! ```
//! Skill-learning phase: a fresh SAC on `r(s', z) = log q(s'|z)` (eq. 3), q frozen.
//! Every reward is computed from the current models when its batch is sampled.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use cdp_shared::env::EnvSpec;
use cdp_shared::teacher::Answer;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::checkpoint;
use cdp_shared::schema::{DiscoveryConfig, DiscriminatorInput, Method, RunConfig};
use crate::density::Density;
use crate::profile::{Part, Profile};
use crate::query_book::QueryBook;
use crate::row_cache::RowCache;
use crate::region::{preferred_region, uniform_states, Normaliser};
use cdp_shared::region::RegionReference;
use crate::replay::{Replay, ReplayBatch, ReplayShape, SegmentRef};
use crate::reward_scale::RunningScale;
use crate::reward_model::{FitReport, PreferenceData, RewardModel};
use crate::sac::{Sac, SacBatch};
use cdp_shared::schema::report::SacStats;
pub use cdp_shared::schema::report::{Event, Progress};
use crate::vqvae::VqVae;

/// Uniform reference states of the preferred region, where the env has an observation box.
const REFERENCE_STATES: usize = 4096;

pub use cdp_shared::wire::{Phase, Query, Segment};

/// The small state of a [`Learner`]: serialised whole into a checkpoint.
#[derive(Serialize, Deserialize)]
struct LearnerState {
    rng: ChaCha8Rng,
    phase: Phase,
    /// The queries out with a teacher, their ids and the labels used.
    #[serde(flatten)]
    queries: QueryBook,
    answered_unfitted: usize,
    reward_fitted: bool,
    disc_fitted: bool,
    normaliser: Option<Normaliser>,
    explore_steps: u64,
    /// Env steps exploration was extended by (`schedule.max_explore_extension`).
    #[serde(default)]
    explore_extended: u64,
    skill_steps: u64,
    update_debt: f64,
    next_reward_round: u64,
    next_discovery_round: u64,
    discovery_due: bool,
    reward_rounds: usize,
    discovery_rounds: usize,
    /// True return so far of each open exploration episode.
    open_returns: HashMap<u64, f64>,
    /// (exploration env step, true return) of each finished exploration episode.
    explore_returns: Vec<(u64, f64)>,
    /// (skill-learning env step, true return) of each finished skill-learning episode.
    #[serde(default)]
    skill_returns: Vec<(u64, f64)>,
    fit_history: Vec<FitReport>,
    last_sac: SacStats,
    /// The discriminator is up to date: trained on the current buffer step and r_hat.
    disc_current_at: Option<u64>,
    /// Every event so far (survives checkpoints).
    history: Vec<Event>,
    /// Running scales of the eq. 12 terms b, a, c (used when `reward.normalise`).
    term_scales: [RunningScale; 3],
}

pub struct Learner {
    config: RunConfig,
    spec: EnvSpec,
    device: Device,
    k: i64,
    replay: Replay,
    skill_replay: Replay,
    explore_sac: Sac,
    skill_sac: Sac,
    reward_model: RewardModel,
    density: Density,
    disc: VqVae,
    prefs: PreferenceData,
    /// r_hat(s') of the exploration buffer's rows, for the current reward model.
    rhat_rows: RowCache,
    /// log q(s'|z) of the exploration buffer's rows, for the current discriminator.
    logq_rows: RowCache,
    /// log q(s'|z) of the skill buffer's rows (q is frozen in skill learning).
    skill_logq_rows: RowCache,
    /// The uniform reference states of the preferred region `[M, obs_dim]`
    /// (`preference.reference`), drawn once from the run's seed; `None`: the buffer's.
    reference_states: Option<Tensor>,
    /// Counters, flags and the generator: what a checkpoint keeps besides tensors.
    st: LearnerState,
    events: Vec<Event>,
    profile: Profile,
    /// Wall-clock seconds of the run before this process took it over (from
    /// its checkpoint), and when this process did.
    wall_before: f64,
    clock: std::time::Instant,
}

/// Slots of a buffer holding `capacity` transitions of `spec`'s episodes.
fn replay_shape(spec: &EnvSpec, capacity: usize) -> ReplayShape {
    ReplayShape {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        state_dim: spec.state_dim,
        episode_len: spec.episode_len,
        slots: (capacity / spec.episode_len).max(2),
    }
}

mod acting;
mod persist;
mod queries;
mod record;
mod rewards;
mod rounds;
#[cfg(test)]
mod tests;

impl Learner {
    /// Fresh models for `spec`'s shapes on `device`, seeded by `config.seed`.
    pub fn new(config: RunConfig, spec: EnvSpec, device: Device) -> Result<Self> {
        config.validate()?;
        if config.discovery.input == DiscriminatorInput::Prior && spec.prior_index.is_none() {
            bail!("discovery.input = prior, but env {} has no prior feature", spec.name);
        }
        let mut init = ChaCha8Rng::seed_from_u64(config.seed ^ 0x1217_0F1E);
        let k = config.skills as i64;
        let (obs, act) = (spec.obs_dim as i64, spec.act_dim as i64);
        let s = &config.schedule;
        let explore_capacity = s.replay_capacity.min((s.explore_steps as usize).max(1) + spec.episode_len * s.num_envs);
        let skill_capacity = s.replay_capacity.min((s.skill_steps as usize).max(1) + spec.episode_len * s.num_envs);
        let reward_model = RewardModel::new(spec.obs_dim, config.reward_model.clone(), device, &mut init);
        let reference_states = match (config.preference.reference, &spec.obs_box) {
            (RegionReference::Buffer, _) | (RegionReference::Auto, None) => None,
            (RegionReference::Auto | RegionReference::Uniform, Some(bounds)) => {
                // A generator of its own, so that the reference leaves every other draw unchanged.
                let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x5EF_E7E7);
                let states = uniform_states(bounds, REFERENCE_STATES, &mut rng);
                Some(Tensor::from_slice(&states).reshape([REFERENCE_STATES as i64, obs]).to_device(device))
            }
            (RegionReference::Uniform, None) => {
                bail!("preference.reference = uniform, but env {} has no observation box to draw uniform states from (use buffer or auto)", spec.name)
            }
        };
        let disc_dim = match config.discovery.input {
            DiscriminatorInput::State => obs,
            DiscriminatorInput::Prior => 1,
            DiscriminatorInput::PreferredLatent => reward_model.latent_dim(config.discovery.latent),
        };
        Ok(Self {
            st: LearnerState {
                rng: ChaCha8Rng::seed_from_u64(config.seed),
                // Plain SAC has no exploration phase: it learns its one policy from the start.
                phase: if config.method.explores() { Phase::Exploration } else { Phase::SkillLearning },
                queries: QueryBook::new(config.preference.budget, config.preference.expire_after),
                answered_unfitted: 0,
                reward_fitted: false,
                disc_fitted: false,
                normaliser: None,
                explore_steps: 0,
                explore_extended: 0,
                skill_steps: 0,
                update_debt: 0.0,
                next_reward_round: s.reward_from.max(1),
                next_discovery_round: s.discovery_from.max(1),
                discovery_due: false,
                reward_rounds: 0,
                discovery_rounds: 0,
                open_returns: HashMap::new(),
                explore_returns: Vec::new(),
                skill_returns: Vec::new(),
                fit_history: Vec::new(),
                last_sac: SacStats::default(),
                disc_current_at: None,
                history: Vec::new(),
                term_scales: Default::default(),
            },
            replay: Replay::new(replay_shape(&spec, explore_capacity)),
            skill_replay: Replay::new(replay_shape(&spec, skill_capacity)),
            rhat_rows: RowCache::new(replay_shape(&spec, explore_capacity).rows()),
            logq_rows: RowCache::new(replay_shape(&spec, explore_capacity).rows()),
            skill_logq_rows: RowCache::new(replay_shape(&spec, skill_capacity).rows()),
            profile: Profile::default(),
            wall_before: 0.0,
            clock: std::time::Instant::now(),
            explore_sac: Sac::new(obs + k, act, config.explore_sac.clone(), device, &mut init),
            skill_sac: Sac::new(obs + k, act, config.skill_sac.clone(), device, &mut init),
            density: Density::new(obs, k, &config.density, device, &mut init),
            disc: VqVae::new(disc_dim, k, config.discriminator.clone(), device, &mut init)?,
            reward_model,
            reference_states,
            prefs: PreferenceData::default(),
            events: Vec::new(),
            k,
            device,
            spec,
            config,
        })
    }

    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    pub fn phase(&self) -> Phase {
        self.st.phase
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// The env step exploration ends at: `explore_steps`, plus any extension
    /// for a region still too small (`schedule.max_explore_extension`).
    fn explore_end(&self) -> u64 {
        self.config.schedule.explore_steps + self.st.explore_extended
    }

    /// Run the updates and rounds that are due; returns what happened.
    pub fn train(&mut self) -> Result<Vec<Event>> {
        let bs = self.config.schedule.batch_size;
        match self.st.phase {
            Phase::Exploration => {
                let warm = self.st.explore_steps >= self.config.schedule.random_steps && self.replay.len() >= bs;
                self.due_updates(false, warm)?;
                self.rounds()?;
                if self.st.explore_steps >= self.explore_end() && self.st.queries.pending() == 0 {
                    self.finish_exploration()?;
                }
            }
            Phase::SkillLearning => {
                let warm = self.skill_replay.len() >= bs;
                self.due_updates(true, warm)?;
                if self.st.skill_steps >= self.config.schedule.skill_steps {
                    self.set_phase(Phase::Evaluation);
                }
            }
            Phase::Evaluation => self.st.update_debt = 0.0,
        }
        let events = std::mem::take(&mut self.events);
        self.st.history.extend(events.iter().cloned());
        Ok(events)
    }

    /// Pay the update debt: one SAC update per unit (once `warm`) on a batch of
    /// the phase's buffer, its reward computed now (eq. 3 for skills, eq. 12 otherwise).
    fn due_updates(&mut self, skill: bool, warm: bool) -> Result<()> {
        let bs = self.config.schedule.batch_size;
        while self.st.update_debt >= 1.0 {
            self.st.update_debt -= 1.0;
            if warm {
                let phase = self.st.phase;
                let start = std::time::Instant::now();
                let buffer = if skill { &self.skill_replay } else { &self.replay };
                let batch = buffer.sample(&mut self.st.rng, bs, self.device)?;
                self.profile.add(phase, Part::Sample, start.elapsed().as_secs_f64());
                let reward = match (skill, self.config.method) {
                    (true, Method::Sac) => self.env_reward(&batch),
                    (true, _) => self.skill_reward(&batch)?,
                    (false, _) => self.exploration_reward(&batch)?,
                };
                let start = std::time::Instant::now();
                self.st.last_sac = self.sac_step(skill, &batch, reward);
                self.profile.add(phase, Part::Sac, start.elapsed().as_secs_f64());
            }
        }
        Ok(())
    }

    fn sac_step(&mut self, skill: bool, batch: &ReplayBatch, reward: Tensor) -> SacStats {
        let sac_batch = SacBatch {
            x: self.policy_input(&batch.obs, &batch.z),
            action: batch.action.shallow_clone(),
            reward,
            next_x: self.policy_input(&batch.next_obs, &batch.z),
        };
        let sac = if skill { &mut self.skill_sac } else { &mut self.explore_sac };
        sac.update(&sac_batch, &mut self.st.rng)
    }

    fn set_phase(&mut self, phase: Phase) {
        self.st.phase = phase;
        self.st.update_debt = 0.0;
        let at_step = self.st.explore_steps + self.st.skill_steps;
        tracing::info!(?phase, at_step, "phase");
        self.events.push(Event::PhaseChanged { phase, at_step });
    }

    /// Which skill each state `[N, obs_dim]` looks like to the discriminator.
    pub fn classify(&self, states: &Tensor) -> Tensor {
        self.disc.classify(&self.disc_input(states))
    }

    /// log q(s|z) of states `[N, obs_dim]` under every skill: `[N, K]`; none
    /// before the discriminator is trained.
    pub fn log_q_all(&self, states: &Tensor) -> Option<Tensor> {
        self.st.disc_fitted.then(|| self.disc.log_q_all(&self.disc_input(states)))
    }

    /// Units of the space log q is a squared distance in.
    pub fn disc_units(&self) -> i64 {
        self.disc.units()
    }

    /// Each skill's decoded discriminator centre `[K, d]` in the units of the
    /// discriminator's input, once it was trained; none for the preferred-latent
    /// input (its units are the reward model's features).
    pub fn skill_targets(&self) -> Option<Tensor> {
        (self.st.disc_fitted && self.config.discovery.input != DiscriminatorInput::PreferredLatent).then(|| self.disc.centres())
    }

    /// r_hat of states `[N, obs_dim]`, once a reward model was fitted.
    pub fn rhat(&self, states: &Tensor) -> Option<Tensor> {
        self.st.reward_fitted.then(|| self.reward_model.reward(states))
    }

    /// r_hat normalised as the last region estimate did, for states `[N, obs_dim]`.
    pub fn normalised_reward(&self, states: &Tensor) -> Option<Tensor> {
        let norm = self.st.normaliser.as_ref()?;
        Some(norm.apply(&self.reward_model.reward(states)))
    }

    pub fn progress(&self) -> Progress {
        let n = self.st.explore_returns.len();
        Progress {
            explore_steps: self.st.explore_steps,
            skill_steps: self.st.skill_steps,
            updates: self.explore_sac.updates() + self.skill_sac.updates(),
            labels_used: self.st.queries.labels_used(),
            pending_queries: self.st.queries.pending(),
            reward_rounds: self.st.reward_rounds,
            discovery_rounds: self.st.discovery_rounds,
            explore_oracle_return: if n > 0 { self.st.explore_returns.iter().map(|r| r.1).sum::<f64>() / n as f64 } else { f64::NAN },
            skill_return: {
                let last = &self.st.skill_returns[self.st.skill_returns.len().saturating_sub(10)..];
                if last.is_empty() { f64::NAN } else { last.iter().map(|r| r.1).sum::<f64>() / last.len() as f64 }
            },
            last_sac: self.st.last_sac,
        }
    }

    /// (env step, true return) of every finished exploration episode.
    pub fn explore_returns(&self) -> &[(u64, f64)] {
        &self.st.explore_returns
    }

    /// (skill-learning env step, true return) of every finished skill-learning episode:
    /// plain SAC's learning curve.
    pub fn skill_returns(&self) -> &[(u64, f64)] {
        &self.st.skill_returns
    }

    /// Where this learner's time went, per phase and part.
    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Add time the driver spent for this learner (taking batches in,
    /// publishing its policy) to the current phase's profile.
    pub fn add_time(&mut self, part: Part, seconds: f64) {
        self.profile.add(self.st.phase, part, seconds);
    }

    /// Every event of the run so far, in order (kept across checkpoints).
    pub fn history(&self) -> &[Event] {
        &self.st.history
    }

    /// Wall-clock seconds of the whole run so far: this process's and, for a
    /// resumed run, every earlier one's up to its checkpoint (kept across
    /// checkpoints; the time between a stop and the resume does not count).
    pub fn wall_seconds(&self) -> f64 {
        self.wall_before + self.clock.elapsed().as_secs_f64()
    }
}
