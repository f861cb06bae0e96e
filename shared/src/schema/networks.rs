//! The tables of the networks a run trains: SAC (two of them: exploration
//! and skills), the VQ-VAE discriminator, the SMM density model and the
//! preference reward model, with their defaults and checks. The learner's
//! algorithm files (`learner/src/sac.rs`, `vqvae.rs`, `density.rs`,
//! `reward_model.rs`) take them from here; this file knows no tensors.

use serde::{Deserialize, Serialize};

use crate::config::{ensure, ensure_layers, ensure_positive, ConfigError};

/// SAC settings (one `[sac]`-style table; two of them in a run: exploration and skills).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacConfig {
    /// Hidden layer sizes of the actor and of each Q network.
    pub hidden: Vec<i64>,
    /// Adam learning rate of actor, critics and temperature.
    pub lr: f64,
    /// Discount factor.
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    /// Initial temperature alpha.
    pub alpha_init: f64,
    /// Learn alpha towards the target entropy -dim(A) (else keep alpha_init).
    pub learn_alpha: bool,
    /// Bounds of the actor's log standard deviation.
    pub log_std_min: f64,
    pub log_std_max: f64,
}

impl SacConfig {
    /// The skill-learning SAC of the reference settings.
    pub fn skills() -> Self {
        Self {
            hidden: vec![300, 300],
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            alpha_init: 1.0,
            learn_alpha: true,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }

    /// The exploration (SMM) SAC of the reference settings.
    pub fn exploration() -> Self {
        Self { lr: 3e-3, tau: 0.01, alpha_init: 0.2, ..Self::skills() }
    }

    /// Reject settings SAC cannot train with, naming the field under `table`.
    pub fn validate(&self, table: &str) -> Result<(), ConfigError> {
        let field = |name: &str| format!("{table}.{name}");
        ensure_layers(&field("hidden"), &self.hidden)?;
        ensure_positive(&field("lr"), self.lr)?;
        ensure((0.0..1.0).contains(&self.gamma), &field("gamma"), self.gamma, "must lie in [0, 1)")?;
        ensure(self.tau > 0.0 && self.tau <= 1.0, &field("tau"), self.tau, "must lie in (0, 1]")?;
        ensure_positive(&field("alpha_init"), self.alpha_init)?;
        ensure(self.log_std_min < self.log_std_max, &field("log_std_min"), self.log_std_min, &format!("must be below log_std_max {}", self.log_std_max))
    }
}

/// The `[discriminator]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VqVaeConfig {
    /// Length of a code vector.
    pub code_dim: i64,
    /// Hidden layer sizes of the encoder (the decoder mirrors them).
    pub hidden: Vec<i64>,
    /// beta of eq. 2, the commitment weight.
    pub commitment: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Gradient steps per discovery round.
    pub iterations: usize,
    /// Samples per gradient step.
    pub batch_size: usize,
    /// Normalised inputs are clamped to +- this.
    pub clamp: f64,
    /// Restart codes no sample used during the last 100 iterations.
    pub restart_dead_codes: bool,
    /// At each round after the first, re-express the encoder's input and the
    /// decoder's output in the units of the round's normalisation, so each
    /// code decodes to the same state as at the end of the last round
    /// (false: the weights persist in normalised coordinates whose units the
    /// new statistics change, as in the reference code).
    pub keep_units: bool,
    /// 0: the codes model the standardised input itself. n > 0: its top n
    /// principal axes over each round's data, whitened: for a wide input
    /// (f_psi's 256 units) whose variance a few directions hold.
    pub project: i64,
    /// What the rewards take of q: log_q, log_q_per_unit or log_posterior.
    pub reward: QReward,
    /// per_unit or shared: how the input's units are scaled before the codes
    /// model them (`UnitScale`).
    pub scale: UnitScale,
}

/// How the discriminator scales its input's units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnitScale {
    /// Each unit divided by its own standard deviation over the round's data
    /// (the reference code): every unit weighs the same in log q.
    #[default]
    PerUnit,
    /// Each unit clamped at +- clamp of its own standard deviations, then all
    /// of them divided by one scale, the root mean square of those deviations:
    /// the units keep their relative spread, so that in a wide input whose
    /// units matter unequally (f_psi as `contributions`, where a unit's spread
    /// is how much it moves the preference reward) the units that vary most
    /// weigh most in log q, and the average unit still has variance 1.
    Shared,
}

/// What the skill rewards (eq. 3, eq. 12 c) take of the discriminator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QReward {
    /// log q(x|z) = -|| x_n - dec(e_z) ||^2, summed over x_n's units.
    #[default]
    LogQ,
    /// log q(x|z) divided by x_n's units.
    LogQPerUnit,
    /// log q(z|x) - log p(z): log q(x|z) - log sum_z' q(x|z') + log K.
    LogPosterior,
}

impl Default for VqVaeConfig {
    fn default() -> Self {
        Self {
            code_dim: 10,
            hidden: vec![32, 32],
            commitment: 0.3,
            lr: 1e-3,
            iterations: 1000,
            batch_size: 256,
            clamp: 5.0,
            restart_dead_codes: true,
            keep_units: false,
            project: 0,
            reward: QReward::LogQ,
            scale: UnitScale::PerUnit,
        }
    }
}

impl VqVaeConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.code_dim >= 1, "discriminator.code_dim", self.code_dim, "must be at least 1")?;
        ensure_layers("discriminator.hidden", &self.hidden)?;
        ensure_positive("discriminator.lr", self.lr)?;
        ensure(self.commitment >= 0.0 && self.commitment.is_finite(), "discriminator.commitment", self.commitment, "must be a non-negative number")?;
        ensure_positive("discriminator.clamp", self.clamp)?;
        ensure(self.project >= 0, "discriminator.project", self.project, "must be 0 (no projection) or a number of principal axes")?;
        ensure(!(self.keep_units && self.project > 0), "discriminator.keep_units", self.keep_units, "cannot be combined with discriminator.project (a new round's axes are not a change of units)")?;
        ensure(
            !(self.keep_units && self.scale == UnitScale::Shared),
            "discriminator.keep_units",
            self.keep_units,
            "cannot be combined with discriminator.scale = \"shared\" (its clamp in each unit's own deviations is not a change of units)",
        )?;
        ensure(self.batch_size >= 1, "discriminator.batch_size", self.batch_size, "must be at least 1")
    }
}

/// The `[density]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DensityConfig {
    /// Hidden layer sizes of encoder and decoder.
    pub hidden: Vec<i64>,
    /// Size of the latent h.
    pub latent: i64,
    /// Adam learning rate.
    pub lr: f64,
}

impl Default for DensityConfig {
    fn default() -> Self {
        Self { hidden: vec![150, 150], latent: 128, lr: 1e-2 }
    }
}

impl DensityConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure_layers("density.hidden", &self.hidden)?;
        ensure(self.latent >= 1, "density.latent", self.latent, "must be at least 1")?;
        ensure_positive("density.lr", self.lr)
    }
}

/// How queries are picked from a pool of random segment pairs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuerySelection {
    /// The first pairs of the pool (random; the reference code's choice).
    Uniform,
    /// The pairs on which the members disagree most (std over members of P[sigma0 > sigma1]).
    Disagreement,
    /// The pairs whose mean P[sigma0 > sigma1] is closest to 0.5 (highest binary entropy).
    Entropy,
}

/// The `[reward_model]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardModelConfig {
    /// Members of the ensemble.
    pub ensemble: usize,
    /// Hidden layer sizes (LeakyReLU); the output is tanh.
    pub hidden: Vec<i64>,
    /// Adam learning rate.
    pub lr: f64,
    /// Labelled pairs per gradient step.
    pub batch_size: usize,
    /// Most passes over the labels per round.
    pub max_epochs: usize,
    /// Stop a round early once the mean training accuracy reaches this.
    pub stop_accuracy: f64,
    /// Fraction of the labels held out for early stopping once a fit has
    /// failed to reach `stop_accuracy` (contradicting labels). 0 turns the
    /// guard off: every fit runs to `stop_accuracy` or `max_epochs`.
    pub holdout: f64,
    /// Epochs without a lower held-out loss before a guarded fit stops.
    pub patience: usize,
}

impl Default for RewardModelConfig {
    fn default() -> Self {
        Self { ensemble: 3, hidden: vec![256, 256, 256], lr: 3e-4, batch_size: 128, max_epochs: 200, stop_accuracy: 0.97, holdout: 0.1, patience: 10 }
    }
}

impl RewardModelConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.ensemble >= 1, "reward_model.ensemble", self.ensemble, "must be at least 1")?;
        ensure_layers("reward_model.hidden", &self.hidden)?;
        ensure_positive("reward_model.lr", self.lr)?;
        ensure(self.batch_size >= 1, "reward_model.batch_size", self.batch_size, "must be at least 1")?;
        ensure(self.max_epochs >= 1, "reward_model.max_epochs", self.max_epochs, "must be at least 1")?;
        ensure((0.0..=1.0).contains(&self.stop_accuracy), "reward_model.stop_accuracy", self.stop_accuracy, "must lie in [0, 1]")?;
        ensure((0.0..0.5).contains(&self.holdout), "reward_model.holdout", self.holdout, "must lie in [0, 0.5)")?;
        ensure(self.patience >= 1, "reward_model.patience", self.patience, "must be at least 1")
    }
}

/// Which of the reward model's features the preferred latent f_psi is
/// (`discovery.latent`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentForm {
    /// The last hidden layer, averaged over the ensemble's members (eq. 13).
    #[default]
    HiddenMean,
    /// Each member's last hidden units times that member's output weights:
    /// what each unit adds to r_m (before the tanh), the members side by
    /// side. Units that do not bear on the preference weigh nothing.
    Contributions,
}
