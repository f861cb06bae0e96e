//! What the run log records of the learner: its events and region snapshots.

use super::*;

impl Learner {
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
            region: self.config.preference.region,
            obs_dim: self.spec.obs_dim as u32,
            obs: to_f32(picked)?,
            reward,
            skill,
        })
    }

    /// The learner's events as the run log records them (with a region
    /// snapshot after each reward fit and each discovery).
    pub fn record_of(&self, event: &Event) -> Result<Vec<cdp_shared::wire::Event>> {
        use cdp_shared::wire::{DiscoveryRound, Event as W};
        const SNAPSHOT_STATES: usize = 1000;
        Ok(match event {
            Event::RewardFitted { .. } => vec![
                W::RewardRound(event.reward_round(self.st.explore_steps).expect("a reward fit")),
                W::Region(self.region_snapshot(SNAPSHOT_STATES, "reward")?),
            ],
            Event::Discovered { report, at_step, on } => vec![
                W::Discovery(DiscoveryRound { round: self.st.discovery_rounds, at_step: *at_step, samples: report.samples, codes_used: report.codes_used, on: on.clone() }),
                W::Region(self.region_snapshot(SNAPSHOT_STATES, "discovery")?),
            ],
            Event::QueriesExpired { ids, at_step } => vec![W::Expired(cdp_shared::wire::QueriesExpired { ids: ids.clone(), at_step: *at_step })],
            Event::QueriesAsked { .. } | Event::PhaseChanged { .. } | Event::ExplorationExtended { .. } => Vec::new(),
        })
    }
}
