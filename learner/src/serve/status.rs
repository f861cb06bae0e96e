//! The learner's status, sent every `runtime.status_every` seconds (and the
//! last one written to runtime.json): progress, rates, labels, policy lag,
//! intake counters, the evaluation's episodes, SAC's last losses, threads.

use std::time::Instant;

use cdp_shared::wire::{LearnerStatus, Phase};

use super::collect::EvalCollector;
use super::intake::Intake;
use crate::algorithm::Progress;
use crate::threads::ThreadPlan;

/// The previous status: when, at which env step and update count.
#[derive(Clone, Copy)]
pub(super) struct Since {
    pub(super) at: Instant,
    pub(super) steps: u64,
    pub(super) updates: u64,
}

impl Intake {
    /// The status now, in `phase` at progress `p` and policy `version`;
    /// the lag measured since `since` starts over.
    pub(super) fn status_now(&mut self, phase: Phase, p: &Progress, since: Since, version: u64, collector: &EvalCollector, threads: &ThreadPlan) -> &LearnerStatus {
        let now = Instant::now();
        let dt = now.duration_since(since.at).as_secs_f64().max(1e-9);
        let step = p.explore_steps + p.skill_steps;
        let seen: Vec<(u32, u32, u64)> = self.per_actor.iter().filter(|(_, p)| p.taken > 0).map(|(&(a, i), p)| (a, i, p.taken)).collect();
        let actor_intake = self.actor_intake();
        let lag_mean = if self.lag_n > 0 { self.lag_sum / self.lag_n as f64 } else { 0.0 };
        (self.lag_sum, self.lag_n) = (0.0, 0);
        let s = &mut self.status;
        s.phase = Some(phase);
        s.explore_steps = p.explore_steps;
        s.skill_steps = p.skill_steps;
        s.updates = p.updates;
        s.updates_per_s = (p.updates - since.updates) as f64 / dt;
        s.env_steps_per_s = (step - since.steps) as f64 / dt;
        s.labels_used = p.labels_used;
        s.pending_queries = p.pending_queries;
        s.policy_version = version;
        s.policy_lag_mean = lag_mean;
        s.actors_seen = seen;
        s.actor_intake = actor_intake;
        s.eval_episodes = collector.collected();
        s.explore_oracle_return = p.explore_oracle_return;
        let sac = p.last_sac;
        (s.critic_loss, s.actor_loss, s.alpha, s.q_mean, s.entropy) = (sac.critic_loss, sac.actor_loss, sac.alpha, sac.q_mean, sac.entropy);
        (s.threads, s.actor_cores) = (threads.threads(), threads.actor_cores(now));
        s.done = false;
        s
    }
}
