//! The exploration rounds of Algorithm 1: reward fits (a, b), discovery (c),
//! and the end of exploration.

use super::*;

/// Pairs of buffer segments the reward model is judged on after each fit.
const AGREEMENT_PAIRS: usize = 500;
/// States per forward pass while judging (bounded memory: 1000 segments of a HalfCheetah run are 50k states).
const AGREEMENT_CHUNK: i64 = 8192;

impl Learner {
    /// Exploration rounds: ask queries, fit r_hat when a round's answers are in, discover.
    pub(super) fn rounds(&mut self) -> Result<()> {
        let s = self.config.schedule.clone();
        let p = self.config.preference.clone();
        self.expire_queries();
        while self.st.explore_steps >= self.st.next_reward_round && self.st.next_reward_round <= s.explore_steps {
            self.st.next_reward_round += s.reward_every;
            if self.config.method.uses_preferences() && self.st.queries.room(p.queries_per_round) > 0 {
                self.ask_queries()?;
            }
        }
        if self.st.queries.pending() == 0 && self.st.answered_unfitted > 0 {
            self.fit_reward()?;
        }
        while self.st.explore_steps >= self.st.next_discovery_round && self.st.next_discovery_round <= s.explore_steps {
            self.st.next_discovery_round += s.discovery_every;
            self.st.discovery_due = true;
        }
        if self.st.discovery_due && self.st.queries.pending() == 0 && self.config.method.uses_diversity() {
            if !self.config.method.uses_region() || self.st.reward_fitted {
                self.discover()?;
            }
            self.st.discovery_due = false;
        }
        Ok(())
    }


    /// S_hat over the exploration buffer (eq. 6) from the cached r_hat of every
    /// stored row, normalised over the reference states (`region.rs`): the
    /// rows in it, the normaliser, and how many rows were judged.
    fn region_rows(&mut self) -> Result<(Vec<usize>, Normaliser, usize)> {
        let start = std::time::Instant::now();
        let rows = self.replay.stored_rows();
        let r = Tensor::from_slice(&self.rhat_at(&rows)?);
        let reference = match &self.reference_states {
            Some(states) => self.reward_model.reward(states).to_device(Device::Cpu),
            None => r.shallow_clone(),
        };
        let p = &self.config.preference;
        let (region, norm) = preferred_region(&r, &reference, p.region, p.beta);
        if !norm.is_finite() {
            let (lo, hi) = norm.range();
            bail!("r_hat is not finite on the reference states after round {} (range {lo} .. {hi})", self.st.reward_rounds);
        }
        self.profile.add(self.st.phase, Part::Region, start.elapsed().as_secs_f64());
        Ok((region.into_iter().map(|i| rows[i]).collect(), norm, rows.len()))
    }

    /// (a) + (b): fit r_hat on every label so far, then re-estimate S_hat.
    pub(super) fn fit_reward(&mut self) -> Result<()> {
        let start = std::time::Instant::now();
        let guarded = self.st.fit_history.iter().any(FitReport::guarded);
        let report = self.reward_model.fit(&self.prefs, self.config.preference.segment_len, guarded, &mut self.st.rng)?;
        self.profile.add(self.st.phase, Part::RewardFit, start.elapsed().as_secs_f64());
        if !report.loss.is_finite() {
            bail!("the reward model diverged in round {} (loss {}) on {} labels", self.st.reward_rounds, report.loss, report.labels);
        }
        // r_hat changed, and with it f_psi: every cached value built on them is stale.
        self.rhat_rows.clear();
        if self.config.discovery.input == DiscriminatorInput::PreferredLatent {
            self.logq_rows.clear();
            self.refill_logq()?;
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
        let (region, norm, judged) = self.region_rows()?;
        self.st.normaliser = Some(norm);
        let fraction = region.len() as f64 / judged.max(1) as f64;
        let true_accuracy = self.true_accuracy()?;
        tracing::info!(round = self.st.reward_rounds, labels = self.st.queries.labels_used(), accuracy = report.accuracy, true_accuracy, epochs = report.epochs, region_states = region.len(), "reward model fitted");
        self.events.push(Event::RewardFitted {
            round: self.st.reward_rounds,
            report,
            labels_used: self.st.queries.labels_used(),
            region_states: region.len(),
            region_fraction: fraction,
            true_accuracy,
        });
        Ok(())
    }

    /// The reward model against the truth rather than against the labels
    /// (which a noisy teacher gets wrong): of [`AGREEMENT_PAIRS`] random pairs
    /// of stored `segment_len`-step segments, the fraction r_hat orders as
    /// the env's true reward does, each segment's sum compared as in eq. 4
    /// (pairs of equal true return left out). None while no episode is long
    /// enough. It draws from a generator of its own (the run's seed and the
    /// round), so judging changes nothing in the run.
    fn true_accuracy(&self) -> Result<Option<f64>> {
        let h = self.config.preference.segment_len;
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.st.reward_rounds as u64);
        let mut pairs = Vec::with_capacity(AGREEMENT_PAIRS);
        for _ in 0..AGREEMENT_PAIRS {
            match (self.replay.sample_segment(&mut rng, h), self.replay.sample_segment(&mut rng, h)) {
                (Some(a), Some(b)) => pairs.push((a, b)),
                _ => return Ok(None),
            }
        }
        let obs: Vec<f32> = pairs.iter().flat_map(|&(a, b)| [self.replay.segment_obs(a), self.replay.segment_obs(b)]).flatten().copied().collect();
        let states = Tensor::from_slice(&obs).reshape([-1, self.spec.obs_dim as i64]).to_device(self.device);
        let sums = self.reward_model.reward_chunked(&states, AGREEMENT_CHUNK).reshape([2 * pairs.len() as i64, h as i64]).sum_dim_intlist(1, false, Kind::Double);
        let sums = Vec::<f64>::try_from(sums.to_device(Device::Cpu)).context("r_hat of the judged segments")?;
        let true_return = |s: SegmentRef| self.replay.segment_true_rewards(s).iter().map(|&r| f64::from(r)).sum::<f64>();
        let (mut agree, mut judged) = (0usize, 0usize);
        for (i, &(a, b)) in pairs.iter().enumerate() {
            let truth = true_return(a) - true_return(b);
            if truth.abs() > 1e-9 {
                judged += 1;
                agree += usize::from((sums[2 * i] - sums[2 * i + 1]) * truth > 0.0);
            }
        }
        Ok((judged > 0).then(|| agree as f64 / judged as f64))
    }

    /// (c): train the discriminator on S_hat (cdp) or on every stored state.
    pub(super) fn discover(&mut self) -> Result<()> {
        let start = std::time::Instant::now();
        let discovered = self.train_discriminator();
        self.profile.add(self.st.phase, Part::Discovery, start.elapsed().as_secs_f64());
        discovered
    }

    fn train_discriminator(&mut self) -> Result<()> {
        let (data, on) = if self.config.method.uses_region() && self.st.reward_fitted {
            let (rows, norm, _) = self.region_rows()?;
            self.st.normaliser = Some(norm);
            if rows.len() < self.config.skills.max(2) {
                tracing::warn!(states = rows.len(), beta = self.config.preference.beta, "the preferred region holds fewer states than skills; discovery skipped");
                return Ok(());
            }
            (self.replay.next_obs_at(&rows, self.device), "preferred region")
        } else {
            (self.replay.all_next_obs(self.device).0, "all states")
        };
        let n = data.size()[0];
        let max = self.config.discovery.max_states as i64;
        let x = if self.config.discovery.balance {
            let x = self.disc_input(&data);
            let rows = crate::balance::balanced_rows(&x, n.min(max) as usize, &mut self.st.rng);
            x.index_select(0, &Tensor::from_slice(&rows).to_device(self.device))
        } else if n > max {
            let rows: Vec<i64> = (0..max).map(|_| self.st.rng.random_range(0..n)).collect();
            self.disc_input(&data.index_select(0, &Tensor::from_slice(&rows).to_device(self.device)))
        } else {
            self.disc_input(&data)
        };
        let report = self.disc.fit(&x, &mut self.st.rng)?;
        // q changed: every cached log q is stale (the skill buffer's too, though
        // it is empty until the discriminator is frozen for skill learning).
        self.logq_rows.clear();
        self.skill_logq_rows.clear();
        self.st.disc_fitted = true;
        self.refill_logq()?;
        self.st.disc_current_at = Some(self.st.explore_steps);
        self.st.discovery_rounds += 1;
        tracing::info!(round = self.st.discovery_rounds, samples = report.samples, codes_used = report.codes_used, on, "discriminator trained");
        self.events.push(Event::Discovered { report, at_step: self.st.explore_steps, on: on.into() });
        Ok(())
    }

    /// End of exploration: a last reward fit and discovery (on S_hat for cdp,
    /// all states otherwise), then skill learning with q frozen.
    pub(super) fn finish_exploration(&mut self) -> Result<()> {
        if self.st.answered_unfitted > 0 {
            self.fit_reward()?;
        }
        if self.config.method.uses_preferences() && !self.st.reward_fitted {
            bail!(
                "{:?} explored without a reward model: none of the {} answers was usable (all skipped?); \
                 a `skip` teacher needs non-negative rewards (Nav2D's gaussian reward, HalfCheetah run)",
                self.config.method,
                self.st.queries.labels_used()
            );
        }
        // Unless a discovery round just ran on this very buffer and r_hat.
        if self.st.disc_current_at != Some(self.st.explore_steps) {
            self.discover()?;
        }
        if !self.st.disc_fitted && !self.config.method.uses_region() {
            bail!("no discriminator could be trained at the end of exploration");
        }
        if !self.st.disc_fitted {
            // S_hat is still too small: the explorer has not reached the
            // preferred states yet. Explore on, a discovery round at a time.
            let s = self.config.schedule.clone();
            let room = (s.max_explore_extension * s.explore_steps as f64) as u64;
            let (region, _, judged) = self.region_rows()?;
            let more = s.discovery_every.min(room.saturating_sub(self.st.explore_extended));
            if more == 0 {
                bail!(
                    "no discriminator could be trained at the end of exploration: the preferred region holds {} of {judged} explored states \
                     (fewer than the {} skills) at beta {} after {} env steps, {} of them beyond explore_steps \
                     (schedule.max_explore_extension {}); a lower beta or a longer exploration may reach it",
                    region.len(),
                    self.config.skills,
                    self.config.preference.beta,
                    self.st.explore_steps,
                    self.st.explore_extended,
                    s.max_explore_extension,
                );
            }
            self.st.explore_extended += more;
            let to_step = self.explore_end();
            tracing::warn!(region_states = region.len(), judged, to_step, "the preferred region is too small for the skills at the end of exploration: exploring on");
            self.events.push(Event::ExplorationExtended { at_step: self.st.explore_steps, to_step, region_states: region.len() });
            return Ok(());
        }
        self.set_phase(Phase::SkillLearning);
        if self.config.schedule.skill_steps == 0 {
            self.set_phase(Phase::Evaluation);
        }
        Ok(())
    }
}
