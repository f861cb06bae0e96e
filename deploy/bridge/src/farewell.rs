//! The hub after the run: which hosts may not have heard the learner's stop.
//!
//! ```text
//! a spoke hears the stop        declares its `stopped` liveliness token, lingers, exits 0
//! the hub, once the run is over repeats the stop until every host below has acknowledged,
//!                               at most network.host_timeout
//! a host the hub waits for      its session is up now, or it went away less than
//!                               network.host_timeout ago (a partition: it redials and
//!                               gets the stop); not once it has acknowledged
//! ```
//!
//! A host away longer than `network.host_timeout` gives up by itself, so the
//! hub never waits longer than that; a spoke cut off across the run's end
//! reconnects within that time, hears the stop and finishes with success.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use super::owners::owner_of;

/// The spokes seen in this session, by host (`cdp join`'s name).
#[derive(Default)]
pub struct Farewell {
    /// The sessions (`host+pid[+rN]`) whose host token is up now.
    present: BTreeSet<String>,
    /// Hosts none of whose sessions is up, since when.
    away: BTreeMap<String, Instant>,
    /// Hosts that heard the stop.
    acknowledged: BTreeSet<String>,
}

impl Farewell {
    /// A spoke session's host token appeared (`up`) or went away, at `now`.
    pub fn host(&mut self, session: &str, up: bool, now: Instant) {
        let host = owner_of(session).to_string();
        if up {
            self.present.insert(session.to_string());
            self.away.remove(&host);
        } else {
            self.present.remove(session);
            if !self.present.iter().any(|s| owner_of(s) == host) {
                self.away.insert(host, now);
            }
        }
    }

    /// A spoke session's `stopped` token appeared: its host heard the stop.
    pub fn acknowledged(&mut self, session: &str) {
        self.acknowledged.insert(owner_of(session).to_string());
    }

    /// The hosts that may still need the stop at `now`: up, or away less
    /// than `patience`, and not acknowledged.
    pub fn waiting_for(&self, now: Instant, patience: Duration) -> Vec<String> {
        let up = self.present.iter().map(|s| owner_of(s).to_string());
        let returning = self.away.iter().filter(|(_, &t)| now.saturating_duration_since(t) < patience).map(|(h, _)| h.clone());
        let all: BTreeSet<String> = up.chain(returning).collect();
        all.into_iter().filter(|h| !self.acknowledged.contains(h)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PATIENCE: Duration = Duration::from_secs(15);

    #[test]
    fn a_host_counts_until_it_acknowledges_or_stays_away_past_the_patience() {
        let t0 = Instant::now();
        let mut f = Farewell::default();
        f.host("a+1", true, t0);
        f.host("b+2", true, t0);
        assert_eq!(f.waiting_for(t0, PATIENCE), ["a", "b"]);
        // a heard the stop and left; b's link is cut.
        f.acknowledged("a+1");
        f.host("a+1", false, t0);
        f.host("b+2", false, t0 + Duration::from_secs(1));
        assert_eq!(f.waiting_for(t0 + Duration::from_secs(10), PATIENCE), ["b"]);
        // b is away longer than it waits for the hub itself: it gave up.
        assert!(f.waiting_for(t0 + Duration::from_secs(16), PATIENCE).is_empty());
        // b back in a redialled session before that, then acknowledging.
        f.host("b+2+r1", true, t0 + Duration::from_secs(12));
        assert_eq!(f.waiting_for(t0 + Duration::from_secs(30), PATIENCE), ["b"]);
        f.acknowledged("b+2+r1");
        assert!(f.waiting_for(t0 + Duration::from_secs(30), PATIENCE).is_empty());
    }

    #[test]
    fn a_host_with_a_second_session_up_is_not_away() {
        let t0 = Instant::now();
        let mut f = Farewell::default();
        f.host("a+1", true, t0);
        f.host("a+1+r1", true, t0);
        // The old session's token expires after the new one's appeared.
        f.host("a+1", false, t0);
        assert_eq!(f.waiting_for(t0 + Duration::from_secs(100), PATIENCE), ["a"]);
    }
}
