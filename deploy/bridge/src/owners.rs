//! Who runs each remote actor id: one owner at a time, granted by the hub.
//!
//! ```text
//! a spoke's bridge, before its actors start   claim(id, host)   -> granted incarnation i
//!                                                                  | wait (the id's last owner went
//!                                                                  |   silent less than `grace` ago)
//!                                                                  | refused (another host holds it)
//! the owner, while its Zenoh session lives     liveliness token  cdp/<run>/v<p>/owner/<id>/<i>/<host>+<session>
//! its token gone for `grace`                   the hub takes the id over (next incarnation)
//! the hub's bridge restarted (its book lost)    each remote id waits `grace` for its owner's
//!                                                token (adopted), else the hub takes it over
//! ```
//!
//! The book is the hub bridge's: it alone grants, so two hosts never hold
//! one id. A spoke sends an id's transitions only while its session holds
//! the grant (from the claim on, and again only after a re-claim when it
//! redials), so an actor cut off by a partition never sends once its id may
//! have gone elsewhere; and the learner takes nothing of an incarnation
//! older than one it heard (`learner/src/serve/intake.rs`). Every new grant
//! is a new incarnation, above any the hub has seen of the id, so a
//! restarted host's actors start fresh episodes and their own random streams.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use cdp_shared::wire::ActorOwner;
use serde::{Deserialize, Serialize};

/// Seconds added to `network.host_timeout` before an id whose owner is away
/// goes to another host (the hub itself, or a host that claims it).
pub const TAKEOVER_SLACK_S: f64 = 15.0;

/// What a spoke asks the hub for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClaimRequest {
    /// The claiming host's name (`cdp join`'s: the machine and its pid, the
    /// same across its bridge's restarts and redials).
    pub host: String,
    pub actors: Vec<u32>,
}

/// The hub's answer for one actor id.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Claim {
    /// Run it as this incarnation.
    Granted(u32),
    /// Not yet: why (ask again).
    Wait(String),
    /// Never while the run lasts: why.
    Refused(String),
}

struct Entry {
    incarnation: u32,
    /// The owner: the claiming host's name (`cdp join`'s, the same across
    /// its bridge's restarts and redials).
    host: String,
    /// The owner's sessions whose tokens are alive (a new session's token
    /// can appear before an old one's expires).
    sessions: std::collections::BTreeSet<String>,
    /// Since when none is (or, before the first appears, since the grant).
    lost_at: Option<Instant>,
    /// Granted, its first token not seen yet: the owner is starting.
    pending: bool,
}

impl Entry {
    fn alive(&self) -> bool {
        !self.sessions.is_empty()
    }
}

/// The claiming host's name in a session's name (`host+pid[+rN]`).
pub fn owner_of(session: &str) -> &str {
    session.split('+').next().unwrap_or(session)
}

/// The hub's book of owners.
pub struct OwnerBook {
    /// This hub's own name: the owner of the ids it took over.
    hub: String,
    /// How long an id's owner must be silent before the id goes to another host.
    grace: Duration,
    entries: BTreeMap<u32, Entry>,
    /// The newest incarnation seen of each id in any status (restarts by a
    /// host's own `cdp join` included), an actor's own or the learner's
    /// intake (which a restarted bridge hears before any takeover is due).
    seen: BTreeMap<u32, u32>,
    /// A book that started after its bridge's restart: the remote ids whose
    /// owner it has not heard yet, since when. Their owner may have died
    /// while the bridge was down, leaving no token to adopt.
    unheard: BTreeMap<u32, Instant>,
}

impl OwnerBook {
    pub fn new(hub: &str, grace: Duration) -> Self {
        Self { hub: hub.to_string(), grace, entries: BTreeMap::new(), seen: BTreeMap::new(), unheard: BTreeMap::new() }
    }

    /// The book of a bridge restarted at `now` (the earlier one's book is
    /// lost): each of the run's remote `actors` is counted as away from
    /// `now` until its owner's token is heard, so an id whose owner died
    /// while the bridge was down is taken over after `grace` like any other.
    pub fn after_restart(hub: &str, grace: Duration, actors: &[u32], now: Instant) -> Self {
        let mut book = Self::new(hub, grace);
        book.unheard = actors.iter().map(|&a| (a, now)).collect();
        book
    }

    /// The first incarnation of a new grant of `actor`: above every one granted or seen.
    fn next_incarnation(&self, actor: u32) -> u32 {
        let granted = self.entries.get(&actor).map(|e| e.incarnation);
        match granted.max(self.seen.get(&actor).copied()) {
            Some(i) => i + 1,
            None => 0,
        }
    }

    /// `host` asks for `actor` at `now`.
    pub fn claim(&mut self, actor: u32, host: &str, now: Instant) -> Claim {
        if let Some(&since) = self.unheard.get(&actor) {
            let away = now.saturating_duration_since(since);
            if away < self.grace {
                return Claim::Wait(format!(
                    "the hub's bridge restarted {:.0} s ago and has not heard who runs actor {actor}; it goes to another host after {:.0} s",
                    away.as_secs_f64(),
                    self.grace.as_secs_f64()
                ));
            }
            self.unheard.remove(&actor);
        }
        if let Some(e) = self.entries.get(&actor) {
            if e.host == host {
                // Its own grant, asked again after a redial: still its.
                return Claim::Granted(e.incarnation);
            }
            if e.host == self.hub {
                return Claim::Refused(format!("actor {actor} was taken over by the hub (incarnation {}) while its host was away", e.incarnation));
            }
            if e.alive() {
                return Claim::Refused(format!("actor {actor} runs on {} (incarnation {})", e.host, e.incarnation));
            }
            let since_grant = e.lost_at.map_or(Duration::MAX, |t| now.saturating_duration_since(t));
            if e.pending && since_grant < self.grace {
                return Claim::Refused(format!("actor {actor} was granted to {} (incarnation {}), which is starting it", e.host, e.incarnation));
            }
            let away = e.lost_at.map_or(Duration::MAX, |t| now.saturating_duration_since(t));
            if away < self.grace {
                return Claim::Wait(format!(
                    "actor {actor} ran on {} (incarnation {}) until {:.0} s ago; it goes to another host after {:.0} s",
                    e.host,
                    e.incarnation,
                    away.as_secs_f64(),
                    self.grace.as_secs_f64()
                ));
            }
        }
        let incarnation = self.next_incarnation(actor);
        // Counted as away until its token appears: a claimant that dies before declaring it loses the id too.
        self.entries.insert(actor, Entry { incarnation, host: host.to_string(), sessions: Default::default(), lost_at: Some(now), pending: true });
        Claim::Granted(incarnation)
    }

    /// The owner token of `session` (`host+pid[+rN]`) appeared (`alive`) or went away.
    pub fn token(&mut self, actor: u32, incarnation: u32, session: &str, alive: bool, now: Instant) {
        let host = owner_of(session);
        match self.entries.get_mut(&actor) {
            Some(e) if e.host == host && e.incarnation == incarnation => {
                if alive {
                    e.sessions.insert(session.to_string());
                    e.pending = false;
                } else {
                    e.sessions.remove(session);
                }
                e.lost_at = if e.alive() { None } else { Some(now) };
            }
            // A token of a grant this book never made (this hub's bridge restarted): adopt it.
            None if alive => {
                self.unheard.remove(&actor);
                let sessions = [session.to_string()].into_iter().collect();
                self.entries.insert(actor, Entry { incarnation, host: host.to_string(), sessions, lost_at: None, pending: false });
            }
            // An old owner's token, expiring after the id went elsewhere.
            _ => {}
        }
    }

    /// A status of incarnation `incarnation` of `actor` was heard.
    pub fn seen(&mut self, actor: u32, incarnation: u32) {
        let s = self.seen.entry(actor).or_insert(incarnation);
        *s = (*s).max(incarnation);
    }

    /// Take over every id whose owner has been away `grace` or longer: the
    /// ids and the incarnations they run as here.
    pub fn take_over_due(&mut self, now: Instant) -> Vec<(u32, u32)> {
        let overdue = |t: &Instant| now.saturating_duration_since(*t) >= self.grace;
        let mut due: Vec<u32> = self.entries.iter().filter(|(_, e)| e.host != self.hub && !e.alive() && e.lost_at.as_ref().is_some_and(overdue)).map(|(&a, _)| a).collect();
        due.extend(self.unheard.iter().filter(|(_, t)| overdue(t)).map(|(&a, _)| a));
        self.unheard.retain(|_, t| !overdue(t));
        due.into_iter()
            .map(|actor| {
                let incarnation = self.next_incarnation(actor);
                let sessions = [self.hub.clone()].into_iter().collect();
                self.entries.insert(actor, Entry { incarnation, host: self.hub.clone(), sessions, lost_at: None, pending: false });
                (actor, incarnation)
            })
            .collect()
    }

    pub fn owners(&self) -> Vec<ActorOwner> {
        self.entries.iter().map(|(&actor, e)| ActorOwner { actor, incarnation: e.incarnation, host: e.host.clone(), alive: e.alive() }).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRACE: Duration = Duration::from_secs(30);

    #[test]
    fn one_owner_at_a_time_and_a_new_incarnation_for_each_grant() {
        let t0 = Instant::now();
        let mut book = OwnerBook::new("hub", GRACE);
        assert_eq!(book.claim(2, "a", t0), Claim::Granted(0));
        // Granted, its token not up yet: a's, not another's to wait for.
        assert!(matches!(book.claim(2, "b", t0), Claim::Refused(why) if why.contains("starting it")));
        book.token(2, 0, "a+40", true, t0);
        // Another host, while a's token lives: refused; a itself, after a redial: the same grant.
        assert!(matches!(book.claim(2, "b", t0), Claim::Refused(why) if why.contains("runs on a")));
        assert_eq!(book.claim(2, "a", t0 + Duration::from_secs(5)), Claim::Granted(0));
        // A's bridge restarted: its new session's token appears before the old one's expires.
        book.token(2, 0, "a+41", true, t0 + Duration::from_secs(6));
        book.token(2, 0, "a+40", false, t0 + Duration::from_secs(7));
        assert!(matches!(book.claim(2, "b", t0 + Duration::from_secs(60)), Claim::Refused(_)), "a lives on in its new session");
        // a's token goes: b waits out the grace, then gets the next incarnation.
        book.token(2, 0, "a+41", false, t0 + Duration::from_secs(10));
        assert!(matches!(book.claim(2, "b", t0 + Duration::from_secs(20)), Claim::Wait(_)));
        assert_eq!(book.claim(2, "b", t0 + Duration::from_secs(41)), Claim::Granted(1));
        // a's restarts had reached incarnation 3: the next grant goes above.
        book.seen(2, 3);
        book.token(2, 1, "b+7", true, t0 + Duration::from_secs(45));
        book.token(2, 1, "b+7", false, t0 + Duration::from_secs(50));
        assert_eq!(book.claim(2, "c", t0 + Duration::from_secs(90)), Claim::Granted(4));
        // An old owner's token expiring late changes nothing.
        book.token(2, 0, "a+41", false, t0 + Duration::from_secs(91));
        assert_eq!(book.owners()[0], ActorOwner { actor: 2, incarnation: 4, host: "c".into(), alive: false });
    }

    #[test]
    fn the_hub_takes_over_an_id_whose_owner_stays_away_and_keeps_it() {
        let t0 = Instant::now();
        let mut book = OwnerBook::new("hub", GRACE);
        assert_eq!(book.claim(0, "a", t0), Claim::Granted(0));
        assert_eq!(book.claim(1, "a", t0), Claim::Granted(0));
        book.token(0, 0, "a+40+r1", true, t0);
        // Actor 1's token never appeared (its host died after the grant).
        assert_eq!(book.take_over_due(t0 + Duration::from_secs(29)), vec![]);
        assert_eq!(book.take_over_due(t0 + GRACE), vec![(1, 1)]);
        book.token(0, 0, "a+40+r1", false, t0 + Duration::from_secs(40));
        assert_eq!(book.take_over_due(t0 + Duration::from_secs(60)), vec![]);
        assert_eq!(book.take_over_due(t0 + Duration::from_secs(70)), vec![(0, 1)]);
        // Taken over for good: its old host, back, is refused; nothing is taken over twice.
        assert!(matches!(book.claim(0, "a", t0 + Duration::from_secs(80)), Claim::Refused(why) if why.contains("taken over")));
        assert_eq!(book.take_over_due(t0 + Duration::from_secs(500)), vec![]);
        assert!(book.owners().iter().all(|o| o.host == "hub" && o.alive));
    }

    /// A restarted hub bridge's book: an id whose owner's token appears is
    /// adopted; one that stays unheard waits out the grace (a claim meanwhile
    /// is asked to wait), then the hub takes it over above every incarnation
    /// seen in a status.
    #[test]
    fn after_a_restart_an_unheard_id_is_taken_over() {
        let t0 = Instant::now();
        let mut book = OwnerBook::after_restart("hub", GRACE, &[1, 2], t0);
        book.token(1, 3, "a+40", true, t0 + Duration::from_secs(1));
        book.seen(2, 4);
        assert!(matches!(book.claim(2, "b", t0 + Duration::from_secs(5)), Claim::Wait(_)));
        assert_eq!(book.take_over_due(t0 + Duration::from_secs(10)), vec![]);
        assert_eq!(book.take_over_due(t0 + GRACE), vec![(2, 5)]);
        assert_eq!(book.take_over_due(t0 + GRACE * 2), vec![], "taken over once");
        assert_eq!(book.claim(1, "a", t0 + GRACE), Claim::Granted(3), "the adopted owner keeps its id");
        assert!(matches!(book.claim(2, "b", t0 + GRACE), Claim::Refused(_)));
        // An id a host claims after the grace, before the hub took it over, is granted.
        let mut book = OwnerBook::after_restart("hub", GRACE, &[7], t0);
        assert_eq!(book.claim(7, "c", t0 + GRACE), Claim::Granted(0));
        assert_eq!(book.take_over_due(t0 + GRACE * 3), vec![(7, 1)], "its grant, never started, lapses as any other");
    }

    /// A hub bridge that restarted learns the owners from their tokens.
    #[test]
    fn tokens_of_grants_made_before_are_adopted() {
        let t0 = Instant::now();
        let mut book = OwnerBook::new("hub", GRACE);
        book.token(3, 2, "a+40", true, t0);
        assert!(matches!(book.claim(3, "b", t0), Claim::Refused(_)));
        assert_eq!(book.claim(3, "a", t0), Claim::Granted(2));
    }
}
