//! What a run configuration must satisfy before anything is built: every
//! value in range ([`RunConfig::validate`]) and every size within this
//! machine's memory ([`RunConfig::check_memory`]). Each refusal is one
//! [`ConfigError`] naming the field, its value and the rule.

use crate::config::{ensure, ensure_range, ConfigError};
use crate::env::EnvConfig;

use super::{DiscriminatorInput, RunConfig};

impl RunConfig {
    /// Refuse settings that cannot run, naming the field and the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (s, p) = (&self.schedule, &self.preference);
        self.env.validate()?;
        let episode_len = self.env.spec().map_err(|e| ConfigError::new("env.name", self.env.name(), e.to_string()))?.episode_len;
        if self.method.explores() {
            ensure(self.skills >= 2, "skills", self.skills, "must be at least 2 (K distinct skills)")?;
        } else {
            ensure(self.skills == 1, "skills", self.skills, "method = \"sac\" trains one policy without skills: set skills = 1")?;
        }
        ensure(self.threads >= 0, "threads", self.threads, "must be 0 (every core the run leaves) or a positive count")?;
        ensure(s.num_envs >= 1, "schedule.num_envs", s.num_envs, "must be at least 1")?;
        ensure(s.explore_steps > 0 || !self.method.explores(), "schedule.explore_steps", s.explore_steps, "must be positive")?;
        ensure(s.skill_steps > 0 || self.method.explores(), "schedule.skill_steps", s.skill_steps, "method = \"sac\" trains for these env steps: must be positive")?;
        ensure(s.random_steps <= s.explore_steps, "schedule.random_steps", s.random_steps, &format!("exceeds explore_steps {}", s.explore_steps))?;
        ensure_range("schedule.max_explore_extension", s.max_explore_extension, 0.0, 10.0)?;
        ensure(s.reward_every > 0, "schedule.reward_every", s.reward_every, "must be positive")?;
        ensure(s.discovery_every > 0, "schedule.discovery_every", s.discovery_every, "must be positive")?;
        ensure(s.updates_per_step > 0.0 && s.updates_per_step.is_finite(), "schedule.updates_per_step", s.updates_per_step, "must be positive")?;
        ensure(s.batch_size >= 1, "schedule.batch_size", s.batch_size, "must be at least 1")?;
        let two_episodes = episode_len * s.num_envs * 2;
        ensure(s.replay_capacity >= two_episodes, "schedule.replay_capacity", s.replay_capacity, &format!("must hold at least two episodes per env ({two_episodes} steps)"))?;
        ensure(s.eval_episodes >= 1, "schedule.eval_episodes", s.eval_episodes, "must be at least 1")?;
        ensure((0.0..1.0).contains(&p.beta), "preference.beta", p.beta, "must lie in [0, 1)")?;
        ensure_range("preference.segment_len", p.segment_len, 1, episode_len)?;
        ensure(p.queries_per_round >= 1, "preference.queries_per_round", p.queries_per_round, "must be at least 1")?;
        ensure(p.pool_factor >= 1, "preference.pool_factor", p.pool_factor, "must be at least 1")?;
        if self.method.uses_preferences() {
            let method = format!("method {:?} learns r_hat from labels", self.method);
            ensure(p.budget >= 1, "preference.budget", p.budget, &format!("{method} and needs at least 1"))?;
            let rule = format!("comes after the exploration's {} steps: {method} but would never ask a query", s.explore_steps);
            ensure(s.reward_from <= s.explore_steps, "schedule.reward_from", s.reward_from, &rule)?;
        }
        for (name, v) in [("reward.c_pref", self.reward.c_pref), ("reward.c_dens", self.reward.c_dens), ("reward.c_div", self.reward.c_div)] {
            ensure(v.is_finite(), name, v, "must be a finite number")?;
        }
        let input = self.discovery.input;
        let latent_rule = format!("needs a reward model, which method {:?} does not learn", self.method);
        ensure(input != DiscriminatorInput::PreferredLatent || self.method.uses_preferences(), "discovery.input", "preferred_latent", &latent_rule)?;
        let prior_rule = format!("needs an env with a prior feature (half_cheetah); {} has none", self.env.name());
        ensure(input != DiscriminatorInput::Prior || matches!(self.env, EnvConfig::HalfCheetah(_)), "discovery.input", "prior", &prior_rule)?;
        self.device.parse::<super::DeviceChoice>().map_err(|e| ConfigError::new("device", format!("{:?}", self.device), e))?;
        self.reward_model.validate()?;
        self.discriminator.validate()?;
        self.density.validate()?;
        self.explore_sac.validate("explore_sac")?;
        self.skill_sac.validate("skill_sac")?;
        self.teacher.validate()?;
        self.runtime.validate()?;
        self.network.validate(self.runtime.actors)?;
        self.check_memory(machine_memory_bytes())
    }

    /// Refuse sizes this machine (`available` bytes) cannot hold, naming the
    /// field that asks the most, before anything is allocated. An estimate
    /// of the largest allocations (the replay buffers, the networks with
    /// their gradients and Adam moments, the discriminator's states), in
    /// floating point so that no size overflows.
    pub fn check_memory(&self, available: f64) -> Result<(), ConfigError> {
        let spec = self.env.spec().map_err(|e| ConfigError::new("env.name", self.env.name(), e.to_string()))?;
        let (s, k) = (&self.schedule, self.skills as f64);
        let (obs, act, state) = (spec.obs_dim as f64, spec.act_dim as f64, spec.state_dim as f64);
        let per_env_episodes = (spec.episode_len * s.num_envs) as f64;
        let replay = |steps: u64| (s.replay_capacity as f64).min(steps as f64 + per_env_episodes);
        // A row: s, s', a, the state, reward, episode, t, z and a spare word or two.
        let row = 4.0 * (2.0 * obs + act + state + 8.0);
        // Weights, gradients and two Adam moments: 4 copies of 4 bytes per parameter.
        let net = |input: f64, hidden: &[i64], output: f64| {
            let mut dims = vec![input];
            dims.extend(hidden.iter().map(|&h| h as f64));
            dims.push(output);
            16.0 * dims.windows(2).map(|w| (w[0] + 1.0) * w[1]).sum::<f64>()
        };
        let sac = |c: &super::SacConfig, input: f64| net(input, &c.hidden, 2.0 * act) + 4.0 * net(input + act, &c.hidden, 1.0);
        let needs = [
            ("schedule.replay_capacity", format!("{} (the replay buffers, at most the phase's steps)", s.replay_capacity), (replay(s.explore_steps) + replay(s.skill_steps)) * row),
            ("explore_sac.hidden", format!("{:?}", self.explore_sac.hidden), sac(&self.explore_sac, obs)),
            ("skill_sac.hidden", format!("{:?}", self.skill_sac.hidden), sac(&self.skill_sac, obs + k)),
            ("reward_model.hidden", format!("{:?}", self.reward_model.hidden), self.reward_model.ensemble as f64 * net(obs + act, &self.reward_model.hidden, 1.0)),
            ("discriminator.hidden", format!("{:?}", self.discriminator.hidden), 2.0 * net(state.max(obs), &self.discriminator.hidden, self.discriminator.code_dim as f64)),
            ("density.hidden", format!("{:?}", self.density.hidden), 2.0 * net(state.max(obs), &self.density.hidden, 2.0 * self.density.latent as f64)),
            ("discovery.max_states", self.discovery.max_states.to_string(), 4.0 * state.max(obs) * self.discovery.max_states as f64),
        ];
        let total: f64 = needs.iter().map(|n| n.2).sum();
        if total > available {
            let (field, value, most) = needs.into_iter().fold(("", String::new(), 0.0), |a, b| if b.2 > a.2 { b } else { a });
            let rule = format!(
                "needs about {} of memory, and the whole configuration {}; this machine has {}: make it smaller",
                human_bytes(most),
                human_bytes(total),
                human_bytes(available)
            );
            return Err(ConfigError::new(field, value, rule));
        }
        Ok(())
    }
}

/// This machine's memory in bytes (MemTotal; a generous guess if unreadable).
fn machine_memory_bytes() -> f64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| m.lines().find_map(|l| l.strip_prefix("MemTotal:").and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())))
        .map_or(1e15, |kb| kb * 1024.0)
}

fn human_bytes(b: f64) -> String {
    let units = ["B", "KB", "MB", "GB", "TB", "PB", "EB"];
    let i = ((b.max(1.0).log10() / 3.0).floor() as usize).min(units.len() - 1);
    if b >= 1e21 {
        return format!("{b:.1e} bytes");
    }
    format!("{:.1} {}", b / 10f64.powi(3 * i as i32), units[i])
}
