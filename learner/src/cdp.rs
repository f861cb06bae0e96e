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
use crate::config::{DiscriminatorInput, RunConfig};
use crate::density::Density;
use crate::region::{preferred_region, Normaliser};
use crate::replay::{Replay, ReplayBatch, ReplayShape, SegmentRef, Transition};
use crate::reward_scale::RunningScale;
use crate::reward_model::{FitReport, PreferenceData, RewardModel};
use crate::sac::{Sac, SacBatch, SacStats};
use crate::vqvae::{VqReport, VqVae};

pub use cdp_shared::wire::{Phase, Query, Segment};

/// Something the learner did, for logs, progress and the recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    QueriesAsked { round: usize, count: usize, at_step: u64 },
    RewardFitted { round: usize, report: FitReport, labels_used: usize, region_states: usize, region_fraction: f64 },
    Discovered { report: VqReport, at_step: u64, on: String },
    PhaseChanged { phase: Phase, at_step: u64 },
    /// Queries unanswered for `preference.expire_after` env steps, dropped.
    QueriesExpired { ids: Vec<u64>, at_step: u64 },
}

/// Counters a progress line shows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub explore_steps: u64,
    pub skill_steps: u64,
    pub updates: u64,
    pub labels_used: usize,
    pub pending_queries: usize,
    pub reward_rounds: usize,
    pub discovery_rounds: usize,
    /// Mean true return of the exploration episodes finished so far.
    pub explore_oracle_return: f64,
    pub last_sac: SacStats,
}

/// A query out with a teacher.
#[derive(Serialize, Deserialize)]
struct Pending {
    query: Query,
    sent: bool,
}

/// The small state of a [`Learner`]: serialised whole into a checkpoint.
#[derive(Serialize, Deserialize)]
struct LearnerState {
    rng: ChaCha8Rng,
    phase: Phase,
    labels_used: usize,
    pending: Vec<Pending>,
    answered_unfitted: usize,
    next_query_id: u64,
    reward_fitted: bool,
    disc_fitted: bool,
    normaliser: Option<Normaliser>,
    explore_steps: u64,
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
    /// Counters, flags and the generator: what a checkpoint keeps besides tensors.
    st: LearnerState,
    events: Vec<Event>,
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
        let disc_dim = match config.discovery.input {
            DiscriminatorInput::State => obs,
            DiscriminatorInput::Prior => 1,
            DiscriminatorInput::PreferredLatent => reward_model.feature_dim(),
        };
        Ok(Self {
            st: LearnerState {
                rng: ChaCha8Rng::seed_from_u64(config.seed),
                phase: Phase::Exploration,
                labels_used: 0,
                pending: Vec::new(),
                answered_unfitted: 0,
                next_query_id: 0,
                reward_fitted: false,
                disc_fitted: false,
                normaliser: None,
                explore_steps: 0,
                skill_steps: 0,
                update_debt: 0.0,
                next_reward_round: s.reward_from.max(1),
                next_discovery_round: s.discovery_from.max(1),
                discovery_due: false,
                reward_rounds: 0,
                discovery_rounds: 0,
                open_returns: HashMap::new(),
                explore_returns: Vec::new(),
                fit_history: Vec::new(),
                last_sac: SacStats::default(),
                disc_current_at: None,
                history: Vec::new(),
                term_scales: Default::default(),
            },
            replay: Replay::new(replay_shape(&spec, explore_capacity)),
            skill_replay: Replay::new(replay_shape(&spec, skill_capacity)),
            explore_sac: Sac::new(obs + k, act, config.explore_sac.clone(), device, &mut init),
            skill_sac: Sac::new(obs + k, act, config.skill_sac.clone(), device, &mut init),
            density: Density::new(obs, k, &config.density, device, &mut init),
            disc: VqVae::new(disc_dim, k, config.discriminator.clone(), device, &mut init),
            reward_model,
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
        let l = self.spec.episode_len;
        for tr in transitions {
            match self.st.phase {
                Phase::Exploration => {
                    self.replay.push(tr).with_context(|| format!("exploration transition of episode {}", tr.episode))?;
                    self.st.explore_steps += 1;
                    let ret = self.st.open_returns.entry(tr.episode).or_insert(0.0);
                    *ret += f64::from(tr.reward);
                    if tr.t as usize + 1 == l {
                        let r = self.st.open_returns.remove(&tr.episode).unwrap_or_default();
                        self.st.explore_returns.push((self.st.explore_steps, r));
                    }
                }
                Phase::SkillLearning => {
                    self.skill_replay.push(tr).with_context(|| format!("skill transition of episode {}", tr.episode))?;
                    self.st.skill_steps += 1;
                }
                Phase::Evaluation => {}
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

    /// What the discriminator sees of states `[N, obs_dim]`.
    fn disc_input(&self, states: &Tensor) -> Tensor {
        match self.config.discovery.input {
            DiscriminatorInput::State => states.shallow_clone(),
            DiscriminatorInput::Prior => {
                states.select(1, self.spec.prior_index.expect("checked in new") as i64).unsqueeze(1)
            }
            DiscriminatorInput::PreferredLatent => self.reward_model.features(states),
        }
    }

    /// The exploration reward of eq. 12 for a sampled batch, from the current
    /// models. Steps the density model on the batch first.
    pub fn exploration_reward(&mut self, batch: &ReplayBatch) -> Tensor {
        let c = self.config.reward.clone();
        let method = self.config.method;
        // Terms in the order b, a, c (the order they are summed in).
        let mut terms: [Option<Tensor>; 3] = [None, None, None];
        if c.c_dens != 0.0 {
            self.density.step(&batch.next_obs, &batch.z, &mut self.st.rng);
            // -log rho(s'|z) ~ the negative ELBO                                       (eq. 12, b)
            terms[0] = Some(self.density.neg_log_density(&batch.next_obs, &batch.z, &mut self.st.rng));
        }
        if method.uses_preferences() && self.st.reward_fitted && c.c_pref != 0.0 {
            terms[1] = Some(self.reward_model.reward(&batch.next_obs)); //                  (eq. 12, a)
        }
        if method.uses_diversity() && self.st.disc_fitted && c.c_div != 0.0 {
            let x = self.disc_input(&batch.next_obs);
            terms[2] = Some(self.disc.log_q(&x, &batch.z)); //                              (eq. 12, c)
        }
        let mut r = Tensor::zeros([batch.z.size()[0]], (Kind::Float, self.device));
        for ((term, coefficient), scale) in terms.iter().zip([c.c_dens, c.c_pref, c.c_div]).zip(&mut self.st.term_scales) {
            if let Some(term) = term {
                let term = if c.normalise { scale.normalise(term) } else { term.shallow_clone() };
                r += term * coefficient;
            }
        }
        r
    }

    /// The skill-learning reward `log q(s'|z)` (eq. 3) for a batch.
    pub fn skill_reward(&self, batch: &ReplayBatch) -> Tensor {
        self.disc.log_q(&self.disc_input(&batch.next_obs), &batch.z)
    }

    /// Run the updates and rounds that are due; returns what happened.
    pub fn train(&mut self) -> Result<Vec<Event>> {
        let bs = self.config.schedule.batch_size;
        match self.st.phase {
            Phase::Exploration => {
                let warm = self.st.explore_steps >= self.config.schedule.random_steps && self.replay.len() >= bs;
                self.due_updates(false, warm)?;
                self.rounds()?;
                if self.st.explore_steps >= self.config.schedule.explore_steps && self.st.pending.is_empty() {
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
                let buffer = if skill { &self.skill_replay } else { &self.replay };
                let batch = buffer.sample(&mut self.st.rng, bs, self.device)?;
                let reward = if skill { self.skill_reward(&batch) } else { self.exploration_reward(&batch) };
                self.st.last_sac = self.sac_step(skill, &batch, reward);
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

    /// Exploration rounds: ask queries, fit r_hat when a round's answers are in, discover.
    fn rounds(&mut self) -> Result<()> {
        let s = self.config.schedule.clone();
        let p = self.config.preference.clone();
        self.expire_queries();
        while self.st.explore_steps >= self.st.next_reward_round && self.st.next_reward_round <= s.explore_steps {
            self.st.next_reward_round += s.reward_every;
            if self.config.method.uses_preferences() && self.st.labels_used + self.st.pending.len() < p.budget {
                self.ask_queries()?;
            }
        }
        if self.st.pending.is_empty() && self.st.answered_unfitted > 0 {
            self.fit_reward()?;
        }
        while self.st.explore_steps >= self.st.next_discovery_round && self.st.next_discovery_round <= s.explore_steps {
            self.st.next_discovery_round += s.discovery_every;
            self.st.discovery_due = true;
        }
        if self.st.discovery_due && self.st.pending.is_empty() && self.config.method.uses_diversity() {
            if !self.config.method.uses_region() || self.st.reward_fitted {
                self.discover()?;
            }
            self.st.discovery_due = false;
        }
        Ok(())
    }

    fn ask_queries(&mut self) -> Result<()> {
        let p = self.config.preference.clone();
        let n = p.queries_per_round.min(p.budget - self.st.labels_used - self.st.pending.len());
        let h = p.segment_len;
        let pool = match p.selection {
            crate::reward_model::QuerySelection::Uniform => n,
            _ => n * p.pool_factor,
        };
        let mut pairs = Vec::with_capacity(pool);
        for _ in 0..pool {
            match (self.replay.sample_segment(&mut self.st.rng, h), self.replay.sample_segment(&mut self.st.rng, h)) {
                (Some(a), Some(b)) => pairs.push((a, b)),
                _ => {
                    tracing::warn!(segment_len = h, "no stored episode is long enough for a query yet");
                    return Ok(());
                }
            }
        }
        let chosen = if pool > n {
            let stack = |pick: fn(&(SegmentRef, SegmentRef)) -> SegmentRef| {
                let v: Vec<f32> = pairs.iter().flat_map(|pr| self.replay.segment_obs(pick(pr)).to_vec()).collect();
                Tensor::from_slice(&v).reshape([pool as i64, h as i64, self.spec.obs_dim as i64]).to_device(self.device)
            };
            let (s0, s1) = (stack(|p| p.0), stack(|p| p.1));
            self.reward_model.select(p.selection, &s0, &s1, n)
        } else {
            (0..n).collect()
        };
        let segment = |r: &Replay, s: SegmentRef| Segment {
            obs: r.segment_obs(s).to_vec(),
            states: r.segment_states(s).to_vec(),
            true_rewards: r.segment_true_rewards(s).to_vec(),
        };
        for i in chosen {
            let (a, b) = pairs[i];
            let q = Query { id: self.st.next_query_id, asked_at: self.st.explore_steps, left: segment(&self.replay, a), right: segment(&self.replay, b) };
            self.st.next_query_id += 1;
            self.st.pending.push(Pending { query: q, sent: false });
        }
        self.st.reward_rounds += 1;
        self.events.push(Event::QueriesAsked { round: self.st.reward_rounds, count: n, at_step: self.st.explore_steps });
        Ok(())
    }

    /// Drop the queries unanswered for `preference.expire_after` env steps.
    fn expire_queries(&mut self) {
        let after = self.config.preference.expire_after;
        if after == 0 {
            return;
        }
        let now = self.st.explore_steps;
        let (expired, kept): (Vec<Pending>, Vec<Pending>) = std::mem::take(&mut self.st.pending).into_iter().partition(|p| now >= p.query.asked_at + after);
        self.st.pending = kept;
        if !expired.is_empty() {
            let ids: Vec<u64> = expired.iter().map(|p| p.query.id).collect();
            tracing::info!(count = ids.len(), at_step = now, "queries expired unanswered");
            self.events.push(Event::QueriesExpired { ids, at_step: now });
        }
    }

    /// Take back what a served run's journal holds beyond this learner's state
    /// (a fresh learner, or one restored from an older checkpoint): queries
    /// asked since become pending again (to be handed out once more), then
    /// answers and expiries apply as they did. Returns the labels taken.
    pub fn replay_journal(&mut self, entries: &[crate::journal::Entry]) -> Result<usize> {
        use crate::journal::Entry;
        let mut labels = 0;
        let mut round_at = None; // the step of the last round replayed (one round asks at one step)
        for entry in entries {
            match entry {
                Entry::Asked(q) if q.id >= self.st.next_query_id => {
                    // The round that asked it ran (a round runs when explore_steps reaches it).
                    let s = &self.config.schedule;
                    while self.st.next_reward_round <= q.asked_at && self.st.next_reward_round <= s.explore_steps {
                        self.st.next_reward_round += s.reward_every;
                    }
                    if round_at != Some(q.asked_at) {
                        round_at = Some(q.asked_at);
                        self.st.reward_rounds += 1;
                    }
                    self.st.next_query_id = q.id + 1;
                    self.st.pending.push(Pending { query: q.clone(), sent: false });
                }
                Entry::Asked(_) => {} // in this state already
                Entry::Answered { query, answer } => {
                    if self.st.pending.iter().any(|p| p.query.id == *query) {
                        self.answer(*query, *answer)?;
                        labels += 1;
                    }
                }
                Entry::Expired { query } => self.st.pending.retain(|p| p.query.id != *query),
            }
        }
        Ok(labels)
    }

    /// The queries not yet handed out (each once); they stay pending until answered.
    pub fn take_queries(&mut self) -> Vec<Query> {
        self.st.pending.iter_mut().filter(|p| !p.sent).map(|p| {
            p.sent = true;
            p.query.clone()
        }).collect()
    }

    /// Hand every pending query out again (a labeler restarted and lost them).
    pub fn resend_pending(&mut self) {
        self.st.pending.iter_mut().for_each(|p| p.sent = false);
    }

    /// Queries waiting for an answer.
    pub fn pending_queries(&self) -> usize {
        self.st.pending.len()
    }

    /// Record a teacher's answer. Unknown or already answered ids are an error.
    pub fn answer(&mut self, id: u64, answer: Answer) -> Result<()> {
        let pos = self.st.pending.iter().position(|p| p.query.id == id).with_context(|| format!("no pending query {id} (already answered, or never asked)"))?;
        let q = self.st.pending.remove(pos).query;
        self.st.labels_used += 1; // skipped answers count against the budget too
        if let Some(y0) = answer.target() {
            self.prefs.push(&q.left.obs, &q.right.obs, y0);
            self.st.answered_unfitted += 1;
        }
        Ok(())
    }

    /// (a) + (b): fit r_hat on every label so far, then re-estimate S_hat.
    fn fit_reward(&mut self) -> Result<()> {
        let report = self.reward_model.fit(&self.prefs, self.config.preference.segment_len, &mut self.st.rng)?;
        if !report.loss.is_finite() {
            bail!("the reward model diverged in round {} (loss {}) on {} labels", self.st.reward_rounds, report.loss, report.labels);
        }
        self.st.answered_unfitted = 0;
        self.st.reward_fitted = true;
        self.st.disc_current_at = None;
        // f_psi just changed: a discriminator trained on the old features would
        // score the new ones, so discovery reruns on the recomputed f_psi(S_hat).
        if self.config.discovery.input == DiscriminatorInput::PreferredLatent && self.st.disc_fitted {
            self.st.discovery_due = true;
        }
        self.st.fit_history.push(report);
        let (states, _) = self.replay.all_next_obs(self.device);
        let r = self.reward_model.reward_chunked(&states, 65_536);
        let (region, norm) = preferred_region(&r, self.config.preference.beta);
        if !(norm.min.is_finite() && norm.max.is_finite()) {
            bail!("r_hat is not finite on the buffer's states after round {} (range {} .. {})", self.st.reward_rounds, norm.min, norm.max);
        }
        self.st.normaliser = Some(norm);
        let fraction = region.len() as f64 / states.size()[0].max(1) as f64;
        tracing::info!(round = self.st.reward_rounds, labels = self.st.labels_used, accuracy = report.accuracy, epochs = report.epochs, region_states = region.len(), "reward model fitted");
        self.events.push(Event::RewardFitted {
            round: self.st.reward_rounds,
            report,
            labels_used: self.st.labels_used,
            region_states: region.len(),
            region_fraction: fraction,
        });
        Ok(())
    }

    /// (c): train the discriminator on S_hat (cdp) or on every stored state.
    fn discover(&mut self) -> Result<()> {
        let (states, _) = self.replay.all_next_obs(self.device);
        let (data, on) = if self.config.method.uses_region() && self.st.reward_fitted {
            let r = self.reward_model.reward_chunked(&states, 65_536);
            let (idx, norm) = preferred_region(&r, self.config.preference.beta);
            self.st.normaliser = Some(norm);
            if idx.len() < self.config.skills.max(2) {
                tracing::warn!(states = idx.len(), beta = self.config.preference.beta, "the preferred region holds fewer states than skills; discovery skipped");
                return Ok(());
            }
            let idx = Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(self.device);
            (states.index_select(0, &idx), "preferred region")
        } else {
            (states, "all states")
        };
        let n = data.size()[0];
        let max = self.config.discovery.max_states as i64;
        let data = if n > max {
            let rows: Vec<i64> = (0..max).map(|_| self.st.rng.random_range(0..n)).collect();
            data.index_select(0, &Tensor::from_slice(&rows).to_device(self.device))
        } else {
            data
        };
        let x = self.disc_input(&data);
        let report = self.disc.fit(&x, &mut self.st.rng)?;
        self.st.disc_fitted = true;
        self.st.disc_current_at = Some(self.st.explore_steps);
        self.st.discovery_rounds += 1;
        tracing::info!(round = self.st.discovery_rounds, samples = report.samples, codes_used = report.codes_used, on, "discriminator trained");
        self.events.push(Event::Discovered { report, at_step: self.st.explore_steps, on: on.into() });
        Ok(())
    }

    /// End of exploration: a last reward fit and discovery (on S_hat for cdp,
    /// all states otherwise), then skill learning with q frozen.
    fn finish_exploration(&mut self) -> Result<()> {
        if self.st.answered_unfitted > 0 {
            self.fit_reward()?;
        }
        if self.config.method.uses_preferences() && !self.st.reward_fitted {
            bail!(
                "{:?} explored without a reward model: none of the {} answers was usable (all skipped?); \
                 a `skip` teacher needs non-negative rewards (Nav2D's gaussian reward, HalfCheetah run)",
                self.config.method,
                self.st.labels_used
            );
        }
        // Unless a discovery round just ran on this very buffer and r_hat.
        if self.st.disc_current_at != Some(self.st.explore_steps) {
            self.discover()?;
        }
        if !self.st.disc_fitted {
            bail!("no discriminator could be trained at the end of exploration (preferred region too small at beta {})", self.config.preference.beta);
        }
        self.set_phase(Phase::SkillLearning);
        if self.config.schedule.skill_steps == 0 {
            self.set_phase(Phase::Evaluation);
        }
        Ok(())
    }

    /// Which skill each state `[N, obs_dim]` looks like to the discriminator.
    pub fn classify(&self, states: &Tensor) -> Tensor {
        self.disc.classify(&self.disc_input(states))
    }

    /// r_hat normalised as the last region estimate did, for states `[N, obs_dim]`.
    pub fn normalised_reward(&self, states: &Tensor) -> Option<Tensor> {
        let norm = self.st.normaliser?;
        Some(norm.apply(&self.reward_model.reward(states)))
    }

    /// The discriminator's skill centres in its input space `[K, d]`.
    pub fn skill_centres(&self) -> Tensor {
        self.disc.centres()
    }

    /// Up to `n` buffer states evenly spaced over the buffer, with their
    /// normalised r_hat and their skill, for the record (`after`: which round).
    /// Uses no randomness, so recording does not change a run.
    pub fn region_snapshot(&self, n: usize, after: &str) -> Result<cdp_shared::wire::RegionSnapshot> {
        let (states, _) = self.replay.all_next_obs(self.device);
        let len = states.size()[0];
        let take = (n as i64).min(len);
        let rows: Vec<i64> = (0..take).map(|i| i * len / take.max(1)).collect();
        let picked = states.index_select(0, &Tensor::from_slice(&rows).to_device(self.device));
        let to_f32 = |t: Tensor| -> Result<Vec<f32>> { Ok(Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(tch::Kind::Float).flatten(0, -1))?) };
        let reward = match self.normalised_reward(&picked) {
            Some(r) if self.st.reward_fitted => to_f32(r)?,
            _ => Vec::new(),
        };
        let skill = if self.st.disc_fitted {
            to_f32(self.classify(&picked).to_kind(tch::Kind::Float))?.into_iter().map(|z| z as u32).collect()
        } else {
            Vec::new()
        };
        Ok(cdp_shared::wire::RegionSnapshot {
            at_step: self.st.explore_steps,
            after: after.to_string(),
            beta: self.config.preference.beta,
            obs_dim: self.spec.obs_dim as u32,
            obs: to_f32(picked)?,
            reward,
            skill,
        })
    }

    /// The learner's events as the run log records them (with a region
    /// snapshot after each reward fit and each discovery).
    pub fn record_of(&self, event: &Event) -> Result<Vec<cdp_shared::wire::Event>> {
        use cdp_shared::wire::{DiscoveryRound, Event as W, RewardRound};
        const SNAPSHOT_STATES: usize = 1000;
        Ok(match event {
            Event::RewardFitted { round, report, labels_used, region_states, region_fraction } => vec![
                W::RewardRound(RewardRound {
                    round: *round,
                    at_step: self.st.explore_steps,
                    labels_used: *labels_used,
                    accuracy: report.accuracy,
                    loss: report.loss,
                    epochs: report.epochs,
                    region_states: *region_states,
                    region_fraction: *region_fraction,
                }),
                W::Region(self.region_snapshot(SNAPSHOT_STATES, "reward")?),
            ],
            Event::Discovered { report, at_step, on } => vec![
                W::Discovery(DiscoveryRound { round: self.st.discovery_rounds, at_step: *at_step, samples: report.samples, codes_used: report.codes_used, on: on.clone() }),
                W::Region(self.region_snapshot(SNAPSHOT_STATES, "discovery")?),
            ],
            Event::QueriesExpired { ids, at_step } => vec![W::Expired(cdp_shared::wire::QueriesExpired { ids: ids.clone(), at_step: *at_step })],
            Event::QueriesAsked { .. } | Event::PhaseChanged { .. } => Vec::new(),
        })
    }

    pub fn progress(&self) -> Progress {
        let n = self.st.explore_returns.len();
        Progress {
            explore_steps: self.st.explore_steps,
            skill_steps: self.st.skill_steps,
            updates: self.explore_sac.updates() + self.skill_sac.updates(),
            labels_used: self.st.labels_used,
            pending_queries: self.st.pending.len(),
            reward_rounds: self.st.reward_rounds,
            discovery_rounds: self.st.discovery_rounds,
            explore_oracle_return: if n > 0 { self.st.explore_returns.iter().map(|r| r.1).sum::<f64>() / n as f64 } else { f64::NAN },
            last_sac: self.st.last_sac,
        }
    }

    /// (env step, true return) of every finished exploration episode.
    pub fn explore_returns(&self) -> &[(u64, f64)] {
        &self.st.explore_returns
    }

    /// Every event of the run so far, in order (kept across checkpoints).
    pub fn history(&self) -> &[Event] {
        &self.st.history
    }

    /// The reward model's report of every round.
    pub fn fit_history(&self) -> &[FitReport] {
        &self.st.fit_history
    }
}

impl Learner {
    /// Write every network, optimiser state, both replay buffers, the labels,
    /// the counters and the RNG state to `dir`; `extra` is the caller's own state.
    pub fn save(&self, dir: &Path, extra: serde_json::Value) -> Result<()> {
        let mut t = Vec::new();
        t.extend(self.explore_sac.state("explore_sac"));
        t.extend(self.skill_sac.state("skill_sac"));
        t.extend(self.reward_model.state("reward_model"));
        t.extend(self.density.state("density"));
        t.extend(self.disc.state("disc"));
        t.extend(self.replay.state_tensors("replay"));
        t.extend(self.skill_replay.state_tensors("skill_replay"));
        t.push(("prefs.seg0".into(), Tensor::from_slice(&self.prefs.seg0)));
        t.push(("prefs.seg1".into(), Tensor::from_slice(&self.prefs.seg1)));
        t.push(("prefs.y0".into(), Tensor::from_slice(&self.prefs.y0)));
        let meta = serde_json::json!({ "config": self.config.to_toml(), "state": &self.st, "extra": extra });
        checkpoint::write(dir, &t, &meta)
    }

    /// Load what [`Learner::save`] wrote into this learner (built from the
    /// same configuration); returns the caller's `extra`.
    pub fn restore(&mut self, dir: &Path) -> Result<serde_json::Value> {
        let (t, mut meta) = checkpoint::read(dir, self.device)?;
        let saved = meta["config"].as_str().with_context(|| format!("checkpoint {} has no configuration", dir.display()))?;
        let saved = RunConfig::from_toml(saved, "the checkpoint's configuration")?;
        if saved != self.config {
            bail!(
                "checkpoint {} was written by a run with another configuration:\n{}",
                dir.display(),
                crate::config::diff(&saved, &self.config)
            );
        }
        let ctx = || format!("restoring the checkpoint {}", dir.display());
        self.explore_sac.load_state("explore_sac", &t).with_context(ctx)?;
        self.skill_sac.load_state("skill_sac", &t).with_context(ctx)?;
        self.reward_model.load_state("reward_model", &t).with_context(ctx)?;
        self.density.load_state("density", &t).with_context(ctx)?;
        self.disc.load_state("disc", &t).with_context(ctx)?;
        self.replay.load_state("replay", &t).with_context(ctx)?;
        self.skill_replay.load_state("skill_replay", &t).with_context(ctx)?;
        let floats = |name: &str| -> Result<Vec<f32>> { Ok(Vec::try_from(checkpoint::get(&t, name)?)?) };
        self.prefs = PreferenceData { seg0: floats("prefs.seg0")?, seg1: floats("prefs.seg1")?, y0: floats("prefs.y0")? };
        self.st = serde_json::from_value(meta["state"].take()).with_context(|| format!("reading the learner state in {}", dir.display()))?;
        Ok(meta["extra"].take())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::env::{EnvConfig, Nav2dConfig, VecEnv};

    /// A small learner with 4 Nav2D episodes of random walk stored and both
    /// r_hat and q fitted.
    fn fitted_learner(method: crate::config::Method) -> Learner {
        let mut c = RunConfig::defaults(EnvConfig::Nav2d(Nav2dConfig::default()));
        c.method = method;
        c.reward_model.hidden = vec![16];
        c.reward_model.max_epochs = 5;
        c.discriminator.iterations = 20;
        c.preference.segment_len = 10;
        c.reward = crate::config::RewardCoefficients { c_pref: 2.0, c_dens: 0.0, c_div: 3.0, normalise: false };
        let env = cdp_shared::env::Nav2d::new(Nav2dConfig::default(), 1).unwrap();
        let mut l = Learner::new(c, env.spec().clone(), Device::Cpu).unwrap();
        for e in 0..4u64 {
            let mut s = [0.0f32, 0.0];
            for t in 0..100 {
                let a = [(e as f32 - 1.5) / 2.0, ((t % 7) as f32 - 3.0) / 3.0];
                let n = [(s[0] + 0.05 * a[0]).clamp(-1.0, 1.0), (s[1] + 0.05 * a[1]).clamp(-1.0, 1.0)];
                let tr = Transition { episode: e, t: t as u32, z: e as u32, obs: &s, action: &a, next_obs: &n, state: &n, reward: -n[0] };
                l.observe(&[tr]).unwrap();
                s = n;
            }
        }
        let seg = |x: f32| vec![x; 20];
        l.prefs.push(&seg(0.8), &seg(-0.8), 1.0);
        l.prefs.push(&seg(-0.5), &seg(0.4), 0.0);
        l.st.answered_unfitted = 2;
        l.fit_reward().unwrap();
        l.discover().unwrap();
        l
    }

    /// Every sampled row's reward is eq. 12 of that row's own s' and z, from the
    /// models as they are when the batch is drawn, and follows them when they change.
    #[test]
    fn rewards_are_computed_per_row_from_the_current_models() {
        let mut l = fitted_learner(crate::config::Method::Cdp);
        for round in 0..2 {
            let batch = l.replay.sample(&mut l.st.rng, 64, Device::Cpu).unwrap();
            let r: Vec<f32> = Vec::try_from(l.exploration_reward(&batch)).unwrap();
            let zs: Vec<i64> = Vec::try_from(&batch.z).unwrap();
            for i in 0..64 {
                let s = batch.next_obs.narrow(0, i as i64, 1);
                let z = Tensor::from_slice(&[zs[i]]);
                let alone = 2.0 * l.reward_model.reward(&s).double_value(&[0]) + 3.0 * l.disc.log_q(&s, &z).double_value(&[0]);
                assert!((f64::from(r[i]) - alone).abs() < 1e-4 * alone.abs().max(1.0), "round {round}, row {i}: {} vs {alone}", r[i]);
            }
            // Change both models; the next batch must follow them.
            l.prefs.push(&[0.1; 20], &[0.9; 20], 1.0);
            l.st.answered_unfitted = 1;
            l.fit_reward().unwrap();
            l.discover().unwrap();
        }
    }

    /// With `reward.normalise`, each term is divided by its running std before its coefficient.
    #[test]
    fn normalised_terms_are_divided_by_their_running_std() {
        let mut l = fitted_learner(crate::config::Method::Cdp);
        l.config.reward.normalise = true;
        for _ in 0..3 {
            let batch = l.replay.sample(&mut l.st.rng, 64, Device::Cpu).unwrap();
            let r: Vec<f32> = Vec::try_from(l.exploration_reward(&batch)).unwrap();
            let (std_a, std_c) = (l.st.term_scales[1].std(), l.st.term_scales[2].std());
            assert!(std_a > 0.0 && std_c > 0.0 && l.st.term_scales[0] == RunningScale::default(), "c_dens = 0: no density scale");
            let a: Vec<f32> = Vec::try_from(l.reward_model.reward(&batch.next_obs)).unwrap();
            let c: Vec<f32> = Vec::try_from(l.disc.log_q(&batch.next_obs, &batch.z)).unwrap();
            for i in 0..64 {
                let want = 2.0 * f64::from(a[i]) / std_a + 3.0 * f64::from(c[i]) / std_c;
                assert!((f64::from(r[i]) - want).abs() < 1e-4 * want.abs().max(1.0), "row {i}: {} vs {want}", r[i]);
            }
        }
    }

    #[test]
    fn methods_compose_the_terms_of_eq_12() {
        use crate::config::Method;
        for (method, pref, div) in [(Method::Cdp, true, true), (Method::Edl, false, true), (Method::SmmPrior, true, false), (Method::Smm, false, false)] {
            let mut l = fitted_learner(method);
            let batch = l.replay.sample(&mut l.st.rng, 32, Device::Cpu).unwrap();
            let r = l.exploration_reward(&batch);
            let mut expect = Tensor::zeros([32], (Kind::Float, Device::Cpu));
            if pref {
                expect += l.reward_model.reward(&batch.next_obs) * 2.0;
            }
            if div && l.st.disc_fitted {
                expect += l.disc.log_q(&batch.next_obs, &batch.z) * 3.0;
            }
            assert!(r.allclose(&expect, 1e-5, 1e-5, false), "{method:?}");
        }
        // Skill learning: r = log q(s'|z) alone.
        let l = fitted_learner(Method::Cdp);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = l.replay.sample(&mut rng, 16, Device::Cpu).unwrap();
        assert!(l.skill_reward(&batch).allclose(&l.disc.log_q(&batch.next_obs, &batch.z), 0.0, 0.0, false));
    }

    #[test]
    fn answers_count_against_the_budget_and_unknown_ids_are_refused() {
        let mut l = fitted_learner(crate::config::Method::Cdp);
        l.ask_queries().unwrap();
        let qs = l.take_queries();
        assert_eq!(qs.len(), 128);
        assert!(l.take_queries().is_empty(), "each query is handed out once");
        let before = l.prefs.len();
        l.answer(qs[0].id, Answer::Skip).unwrap();
        l.answer(qs[1].id, Answer::Equal).unwrap();
        assert_eq!((l.st.labels_used, l.prefs.len()), (2, before + 1));
        assert_eq!(l.prefs.y0.last(), Some(&0.5));
        let err = l.answer(qs[0].id, Answer::Left).unwrap_err().to_string();
        assert!(err.contains("already answered"), "{err}");
        // Segments stay inside one episode and carry their true rewards.
        let q = &qs[2];
        assert_eq!((q.left.obs.len(), q.left.true_rewards.len()), (20, 10));
        assert_eq!(q.left.true_rewards[0], -q.left.obs[0]);
    }

    #[test]
    fn unanswered_queries_expire_and_free_their_budget() {
        let mut l = fitted_learner(crate::config::Method::Cdp);
        l.config.preference.expire_after = 100;
        l.ask_queries().unwrap();
        let asked_at = l.st.explore_steps;
        let qs = l.take_queries();
        l.answer(qs[0].id, Answer::Left).unwrap();
        l.st.explore_steps = asked_at + 99;
        l.expire_queries();
        assert_eq!(l.pending_queries(), 127, "expired a step early");
        l.st.explore_steps = asked_at + 100;
        l.expire_queries();
        assert_eq!((l.pending_queries(), l.st.labels_used), (0, 1));
        let Some(Event::QueriesExpired { ids, at_step }) = l.events.last() else { panic!("no expiry event: {:?}", l.events.last()) };
        assert_eq!((ids.len(), ids[0], *at_step), (127, qs[1].id, asked_at + 100));
        assert!(l.answer(qs[1].id, Answer::Right).is_err(), "an expired query took an answer");
    }

    /// A learner that died after a checkpoint comes back with every label
    /// and every waiting query from the journal, and asks no id twice.
    #[test]
    fn the_journal_brings_back_answers_and_waiting_queries() {
        use crate::journal::Entry;
        let mut l = fitted_learner(crate::config::Method::Cdp);
        let dir = std::env::temp_dir().join(format!("cdp-journal-learner-{}", std::process::id()));
        l.st.next_reward_round = 40; // the round at step 40 is the one after the checkpoint
        l.save(&dir, serde_json::Value::Null).unwrap();
        let (labels, prefs, rounds) = (l.st.labels_used, l.prefs.len(), l.st.reward_rounds);
        // After the checkpoint: a round asked at step 40, three answers (one a skip), one expiry.
        l.st.explore_steps = 40;
        l.ask_queries().unwrap();
        let qs = l.take_queries();
        let mut journal: Vec<Entry> = qs.iter().cloned().map(Entry::Asked).collect();
        journal.extend([
            Entry::Answered { query: qs[0].id, answer: Answer::Left },
            Entry::Answered { query: qs[1].id, answer: Answer::Skip },
            Entry::Answered { query: qs[2].id, answer: Answer::Right },
            Entry::Expired { query: qs[3].id },
            Entry::Answered { query: qs[0].id, answer: Answer::Right }, // a duplicate: not taken twice
        ]);
        let mut back = fitted_learner(crate::config::Method::Cdp);
        back.restore(&dir).unwrap();
        assert_eq!(back.replay_journal(&journal).unwrap(), 3);
        assert_eq!((back.st.labels_used, back.prefs.len()), (labels + 3, prefs + 2));
        assert_eq!(back.prefs.y0[prefs..], [1.0, 0.0]);
        assert_eq!(back.pending_queries(), qs.len() - 4);
        assert_eq!(back.st.next_query_id, qs.last().unwrap().id + 1);
        assert_eq!(back.st.reward_rounds, rounds + 1);
        assert_eq!(back.st.next_reward_round, 40 + back.config.schedule.reward_every, "the round of step 40 would run again");
        let again = back.take_queries();
        assert_eq!(again.iter().map(|q| q.id).collect::<Vec<_>>(), qs[4..].iter().map(|q| q.id).collect::<Vec<_>>());
        assert_eq!(again[0].left.obs, qs[4].left.obs, "a waiting query came back changed");
        // The same journal again (a second crash before any news): nothing changes.
        let mut twice = fitted_learner(crate::config::Method::Cdp);
        twice.restore(&dir).unwrap();
        twice.replay_journal(&journal).unwrap();
        twice.replay_journal(&journal).unwrap();
        assert_eq!((twice.st.labels_used, twice.pending_queries()), (labels + 3, qs.len() - 4));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
