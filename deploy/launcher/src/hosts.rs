//! The run's accounting per host, for `hosts` in runtime.json: what each
//! host's actors sent, what the learner took, lost and saw twice of them,
//! their mean policy lag, how often the host's bridge redialled, and the
//! labels the labeler's host sent and the learner took.
//!
//! ```text
//! the hub bridge's status    every grant: (actor, incarnation) -> host; an actor restarted
//!                            by its host's `cdp join` runs above its grant, still that host's
//! a spoke bridge's status    its redials, the batches it did not carry (not its ids),
//!                            whether its host runs the labeler
//! an actor's status          batches sent, per (actor, incarnation)
//! the labeler's status       answers sent, and sent again (their query came again)
//! the learner's last status  taken, lost, duplicated and lag per (actor, incarnation);
//!                            labels used (each answer taken once, by query id)
//! ```
//!
//! An (actor, incarnation) no grant covers ran on the learner's host; so did
//! the labeler, unless a spoke says its host runs it.

use std::collections::BTreeMap;

use cdp_shared::wire::{ActorIntake, ActorStatus, BridgeStatus, LabelerStatus};
use serde::Serialize;

/// The learner's host in the table when the run has no bridge.
pub const THIS_HOST: &str = "this host";

#[derive(Default)]
pub struct HostBook {
    /// Per actor id: (first incarnation, host) of each grant.
    grants: BTreeMap<u32, BTreeMap<u32, String>>,
    /// The hub's own name (its bridge's), once heard.
    hub: Option<String>,
    /// The newest status of each spoke's bridge, by host.
    spokes: BTreeMap<String, BridgeStatus>,
    /// Batches sent per (actor, incarnation): each one's newest status.
    sent: BTreeMap<(u32, u32), u64>,
    /// The labeler's newest status.
    labeler: Option<LabelerStatus>,
}

/// One host's line of runtime.json's `hosts`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HostSummary {
    pub host: String,
    /// Its actor ids (any incarnation).
    pub actors: Vec<u32>,
    pub batches_sent: u64,
    pub batches_taken: u64,
    pub batches_lost: u64,
    pub batches_duplicated: u64,
    /// Mean over its batches taken.
    pub policy_lag_mean: f64,
    /// Its bridge's Zenoh sessions after the first (0 on the learner's host).
    pub redials: u32,
    /// Batches its bridge did not carry: their id was not its to send.
    pub batches_unowned: u64,
    /// The labeler's host: answers its labeler sent (skips included), once each.
    pub labels_sent: u64,
    /// ... sent again because their query came again (the first may have been lost).
    pub labels_resent: u64,
    /// ... answers the learner took (its labels used): the acknowledged ones.
    pub labels_taken: u64,
}

impl HostBook {
    pub fn bridge(&mut self, b: &BridgeStatus) {
        if b.side == "hub" {
            self.hub = Some(b.host.clone());
            for o in &b.owners {
                self.grants.entry(o.actor).or_default().insert(o.incarnation, o.host.clone());
            }
        } else {
            self.spokes.insert(b.host.clone(), b.clone());
        }
    }

    pub fn labeler(&mut self, l: &LabelerStatus) {
        self.labeler = Some(l.clone());
    }

    pub fn actor(&mut self, a: &ActorStatus) {
        self.sent.insert((a.actor, a.incarnation), a.batches_sent);
    }

    fn host_of(&self, actor: u32, incarnation: u32) -> String {
        let granted = self.grants.get(&actor).and_then(|g| g.range(..=incarnation).next_back()).map(|(_, h)| h.clone());
        granted.or_else(|| self.hub.clone()).unwrap_or_else(|| THIS_HOST.to_string())
    }

    /// Every host's line, from the learner's last intake counts (its status's
    /// `actor_intake`) and labels used; the learner's host first.
    pub fn summary(&self, intake: &[ActorIntake], labels_used: u64) -> Vec<HostSummary> {
        let home = self.hub.clone().unwrap_or_else(|| THIS_HOST.to_string());
        let mut by: BTreeMap<String, (HostSummary, f64)> = BTreeMap::new();
        for host in std::iter::once(&home).chain(self.spokes.keys()) {
            self.line(&mut by, host);
        }
        for (&(actor, incarnation), &sent) in &self.sent {
            let (s, _) = self.line(&mut by, &self.host_of(actor, incarnation));
            s.batches_sent += sent;
            s.actors.push(actor);
        }
        for a in intake {
            let (s, lag_sum) = self.line(&mut by, &self.host_of(a.actor, a.incarnation));
            s.batches_taken += a.taken;
            s.batches_lost += a.lost;
            s.batches_duplicated += a.duplicated;
            s.actors.push(a.actor);
            *lag_sum += a.policy_lag_mean * a.taken as f64;
        }
        if let Some(l) = &self.labeler {
            let host = self.spokes.values().find(|b| b.labeler).map_or(home.clone(), |b| b.host.clone());
            let (s, _) = self.line(&mut by, &host);
            (s.labels_sent, s.labels_resent, s.labels_taken) = (l.answered, l.answers_resent, labels_used);
        }
        let mut out: Vec<HostSummary> = by
            .into_values()
            .map(|(mut s, lag_sum)| {
                s.actors.sort_unstable();
                s.actors.dedup();
                if s.batches_taken > 0 {
                    s.policy_lag_mean = lag_sum / s.batches_taken as f64;
                }
                s
            })
            .collect();
        out.sort_by_key(|s| (s.host != home, s.host.clone()));
        out
    }

    /// `host`'s line in `by` (made at first, with its bridge's counters) and its lag sum.
    fn line<'a>(&self, by: &'a mut BTreeMap<String, (HostSummary, f64)>, host: &str) -> &'a mut (HostSummary, f64) {
        by.entry(host.to_string()).or_insert_with(|| {
            let spoke = self.spokes.get(host);
            let summary = HostSummary {
                host: host.to_string(),
                actors: Vec::new(),
                batches_sent: 0,
                batches_taken: 0,
                batches_lost: 0,
                batches_duplicated: 0,
                policy_lag_mean: 0.0,
                redials: spoke.map_or(0, |s| s.redials),
                batches_unowned: spoke.map_or(0, |s| s.batches_unowned),
                labels_sent: 0,
                labels_resent: 0,
                labels_taken: 0,
            };
            (summary, 0.0)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::{ActorIntake, ActorOwner};

    fn owner(actor: u32, incarnation: u32, host: &str) -> ActorOwner {
        ActorOwner { actor, incarnation, host: host.into(), alive: true }
    }

    fn intake(actor: u32, incarnation: u32, taken: u64, lost: u64, lag: f64) -> ActorIntake {
        ActorIntake { actor, incarnation, taken, lost, duplicated: 0, policy_lag_mean: lag }
    }

    /// Actor 0 is the hub's own; actor 1 ran on spoke a (restarted there
    /// once), then was taken over by the hub.
    #[test]
    fn each_incarnation_counts_for_the_host_it_ran_on() {
        let mut book = HostBook::default();
        let hub = BridgeStatus { side: "hub".into(), host: "hub-1".into(), owners: vec![owner(1, 0, "a-7")], ..Default::default() };
        book.bridge(&hub);
        book.bridge(&BridgeStatus { side: "spoke".into(), host: "a-7".into(), redials: 2, ..Default::default() });
        book.bridge(&BridgeStatus { owners: vec![owner(1, 2, "hub-1")], ..hub });
        for (actor, incarnation, sent) in [(0, 0, 50), (1, 0, 10), (1, 1, 20), (1, 2, 5)] {
            book.actor(&ActorStatus { actor, incarnation, batches_sent: sent, ..Default::default() });
        }
        let lines = book.summary(&[intake(0, 0, 50, 0, 1.0), intake(1, 0, 8, 2, 3.0), intake(1, 1, 20, 0, 4.0), intake(1, 2, 5, 0, 1.0)], 0);
        assert_eq!(lines.len(), 2);
        let (home, a) = (&lines[0], &lines[1]);
        assert_eq!((home.host.as_str(), home.actors.clone(), home.batches_sent, home.batches_taken), ("hub-1", vec![0, 1], 55, 55));
        assert_eq!((a.host.as_str(), a.actors.clone(), a.batches_sent, a.batches_taken, a.batches_lost, a.redials), ("a-7", vec![1], 30, 28, 2, 2));
        assert!((a.policy_lag_mean - (8.0 * 3.0 + 20.0 * 4.0) / 28.0).abs() < 1e-12);
    }

    #[test]
    fn a_run_without_a_bridge_is_one_host() {
        let mut book = HostBook::default();
        book.actor(&ActorStatus { actor: 0, batches_sent: 4, ..Default::default() });
        book.labeler(&LabelerStatus { answered: 6, ..Default::default() });
        let lines = book.summary(&[intake(0, 0, 4, 0, 0.5)], 6);
        assert_eq!(lines.len(), 1);
        assert_eq!((lines[0].host.as_str(), lines[0].batches_taken, lines[0].labels_sent, lines[0].labels_taken), (THIS_HOST, 4, 6, 6));
    }

    /// The labels count for the host whose spoke says it runs the labeler,
    /// not for the learner's.
    #[test]
    fn labels_count_for_the_labelers_host() {
        let mut book = HostBook::default();
        book.bridge(&BridgeStatus { side: "hub".into(), host: "hub-1".into(), ..Default::default() });
        book.bridge(&BridgeStatus { side: "spoke".into(), host: "b-3".into(), ..Default::default() });
        book.bridge(&BridgeStatus { side: "spoke".into(), host: "c-4".into(), labeler: true, ..Default::default() });
        book.labeler(&LabelerStatus { answered: 64, answers_resent: 3, ..Default::default() });
        let lines = book.summary(&[], 64);
        let labels = |h: &str| lines.iter().find(|l| l.host == h).map(|l| (l.labels_sent, l.labels_resent, l.labels_taken)).unwrap();
        assert_eq!((labels("hub-1"), labels("b-3"), labels("c-4")), ((0, 0, 0), (0, 0, 0), (64, 3, 64)));
    }
}
