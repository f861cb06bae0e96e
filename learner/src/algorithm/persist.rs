//! The checkpoint: every tensor and the small state of a [`Learner`].

use super::*;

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
        let meta = serde_json::json!({ "config": self.config.to_toml(), "state": &self.st, "wall_seconds": self.wall_seconds(), "extra": extra });
        checkpoint::write(dir, &t, &meta)
    }

    /// Load what [`Learner::save`] wrote into this learner (built from the
    /// same configuration); returns the caller's `extra`.
    pub fn restore(&mut self, dir: &Path) -> Result<serde_json::Value> {
        let (t, mut meta) = checkpoint::read(dir, self.device)?;
        let saved = meta["config"].as_str().with_context(|| format!("checkpoint {} has no configuration", dir.display()))?;
        let saved = RunConfig::from_toml(saved, "the checkpoint's configuration")?;
        // The thread count is how the run is executed, not what it learns: a
        // run may go on on another number of threads (a freed core, another
        // machine); its products then sum in another order, so it is no longer
        // bit for bit the run that would have gone on as it was.
        let same_threads = RunConfig { threads: self.config.threads, ..saved.clone() };
        if same_threads != self.config {
            bail!(
                "checkpoint {} was written by a run with another configuration (the number of threads may differ; these may not):\n{}",
                dir.display(),
                cdp_shared::schema::diff(&same_threads, &self.config)
            );
        }
        if saved.threads != self.config.threads {
            tracing::info!(checkpoint = %dir.display(), before = saved.threads, now = self.config.threads, "resuming on another number of libtorch threads");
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
        self.st.queries.set_terms(self.config.preference.budget, self.config.preference.expire_after);
        // Checkpoints of older versions carry no wall clock: their runs count from the resume.
        self.wall_before = meta["wall_seconds"].as_f64().unwrap_or(0.0);
        self.clock = std::time::Instant::now();
        // New models and buffers: nothing cached for the old ones holds.
        self.rhat_rows.clear();
        self.logq_rows.clear();
        self.skill_logq_rows.clear();
        Ok(meta["extra"].take())
    }
}
