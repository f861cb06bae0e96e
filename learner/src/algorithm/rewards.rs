//! The rewards SAC trains on: eq. 12 in exploration, eq. 3 in skill learning.
//!
//! Every reward is a function of the sampled row's own s' and z and of the
//! models as they are when the batch is drawn. The terms of the models that
//! change only at rounds (r_hat, log q) come from per-row caches that the
//! rounds clear (`crate::row_cache`): bit for bit the fresh values, computed
//! once per row and model version instead of once per sample.

use super::*;
#[cfg(test)]
use crate::row_cache::blocked;

/// What the discriminator sees of states `[N, obs_dim]`: the state, the env's
/// prior feature (column `prior_index`), or f_psi(s) (eq. 13) in `discovery.latent`'s form.
fn disc_input_of(discovery: &DiscoveryConfig, prior_index: Option<usize>, reward_model: &RewardModel, states: &Tensor) -> Tensor {
    match discovery.input {
        DiscriminatorInput::State => states.shallow_clone(),
        DiscriminatorInput::Prior => states.select(1, prior_index.expect("checked in Learner::new") as i64).unsqueeze(1),
        DiscriminatorInput::PreferredLatent => reward_model.latent(states, discovery.latent),
    }
}

impl Learner {
    /// What the discriminator sees of states `[N, obs_dim]`.
    pub(super) fn disc_input(&self, states: &Tensor) -> Tensor {
        disc_input_of(&self.config.discovery, self.spec.prior_index, &self.reward_model, states)
    }

    /// r_hat(s') at exploration buffer rows, from the cache (rows not current
    /// are computed now, in blocks).
    pub(super) fn rhat_at(&mut self, rows: &[usize]) -> Result<Vec<f32>> {
        let (replay, model, device) = (&self.replay, &self.reward_model, self.device);
        self.rhat_rows.values(rows, |block| Ok(model.reward(&replay.next_obs_at(block, device))))
    }

    /// log q(s'|z) (as `discriminator.reward` takes it) at rows of the phase's buffer with each row's own z, from
    /// the cache (rows not current are computed now, in blocks).
    fn logq_at(&mut self, rows: &[usize], skill: bool) -> Result<Vec<f32>> {
        let (discovery, prior, model, disc, device) = (&self.config.discovery, self.spec.prior_index, &self.reward_model, &self.disc, self.device);
        let (replay, cache) = if skill { (&self.skill_replay, &mut self.skill_logq_rows) } else { (&self.replay, &mut self.logq_rows) };
        cache.values(rows, |block| {
            let x = disc_input_of(discovery, prior, model, &replay.next_obs_at(block, device));
            Ok(disc.reward(&x, &replay.skills_at(block, device)))
        })
    }

    /// Compute log q of every stored exploration row now (after the discriminator
    /// or f_psi changed), in full blocks, instead of row by row as they are sampled.
    pub(super) fn refill_logq(&mut self) -> Result<()> {
        if self.st.disc_fitted {
            let rows = self.replay.stored_rows();
            self.logq_at(&rows, false)?;
        }
        Ok(())
    }

    /// log q(s'|z) of every row, computed afresh in blocks, bypassing the
    /// caches (what the cached values must equal; for tests).
    #[cfg(test)]
    pub(super) fn fresh_logq(&self, rows: &[usize], skill: bool) -> Result<Vec<f32>> {
        let replay = if skill { &self.skill_replay } else { &self.replay };
        blocked(rows, |block| Ok(self.disc.reward(&self.disc_input(&replay.next_obs_at(block, self.device)), &replay.skills_at(block, self.device))))
    }

    /// r_hat(s') of rows, computed afresh in blocks, bypassing the cache (for tests).
    #[cfg(test)]
    pub(super) fn fresh_rhat(&self, rows: &[usize]) -> Result<Vec<f32>> {
        blocked(rows, |block| Ok(self.reward_model.reward(&self.replay.next_obs_at(block, self.device))))
    }

    fn rows_tensor(&self, values: Vec<f32>) -> Tensor {
        Tensor::from_slice(&values).to_device(self.device)
    }

    /// The exploration reward of eq. 12 for a sampled batch, from the current
    /// models. Steps the density model on the batch first.
    pub fn exploration_reward(&mut self, batch: &ReplayBatch) -> Result<Tensor> {
        let c = self.config.reward.clone();
        let method = self.config.method;
        let phase = self.st.phase;
        // Terms in the order b, a, c (the order they are summed in).
        let mut terms: [Option<Tensor>; 3] = [None, None, None];
        if c.c_dens != 0.0 {
            let (density, rng, profile) = (&mut self.density, &mut self.st.rng, &mut self.profile);
            profile.time(phase, Part::DensityStep, || density.step(&batch.next_obs, &batch.z, rng));
            // -log rho(s'|z) ~ the negative ELBO                                       (eq. 12, b)
            terms[0] = Some(profile.time(phase, Part::DensityTerm, || density.neg_log_density(&batch.next_obs, &batch.z, rng)));
        }
        if method.uses_preferences() && self.st.reward_fitted && c.c_pref != 0.0 {
            let start = std::time::Instant::now();
            let r = self.rhat_at(&batch.rows)?;
            terms[1] = Some(self.rows_tensor(r)); //                                         (eq. 12, a)
            self.profile.add(phase, Part::PreferenceTerm, start.elapsed().as_secs_f64());
        }
        if method.uses_diversity() && self.st.disc_fitted && c.c_div != 0.0 {
            let start = std::time::Instant::now();
            let q = self.logq_at(&batch.rows, false)?;
            terms[2] = Some(self.rows_tensor(q)); //                                         (eq. 12, c)
            self.profile.add(phase, Part::DiversityTerm, start.elapsed().as_secs_f64());
        }
        let mut r = Tensor::zeros([batch.z.size()[0]], (Kind::Float, self.device));
        for ((term, coefficient), scale) in terms.iter().zip([c.c_dens, c.c_pref, c.c_div]).zip(&mut self.st.term_scales) {
            if let Some(term) = term {
                let term = if c.normalise { scale.normalise(term) } else { term.shallow_clone() };
                r += term * coefficient;
            }
        }
        Ok(r)
    }

    /// Plain SAC's reward: the env's own, as stored with each transition of the skill buffer.
    pub fn env_reward(&self, batch: &ReplayBatch) -> Tensor {
        self.skill_replay.true_rewards_at(&batch.rows, self.device)
    }

    /// The skill-learning reward `log q(s'|z)` (eq. 3) for a batch of the skill buffer.
    pub fn skill_reward(&mut self, batch: &ReplayBatch) -> Result<Tensor> {
        let start = std::time::Instant::now();
        let q = self.logq_at(&batch.rows, true)?;
        self.profile.add(self.st.phase, Part::DiversityTerm, start.elapsed().as_secs_f64());
        Ok(self.rows_tensor(q))
    }
}
