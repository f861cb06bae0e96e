//! The Zenoh key space of a run: every stream's key, the liveliness tokens
//! that say which hosts and actor owners are up, and the names a bridge's
//! sessions go by in them.

use cdp_shared::ipc::Stream;

use super::Side;

/// Which way each stream crosses between hosts.
pub(super) trait Crossing {
    /// Written by the hub's processes (else by the spokes').
    fn from_hub(self) -> bool;
    /// Only its newest message matters to a host that joins late.
    fn newest_matters(self) -> bool;
}

impl Crossing for Stream {
    fn from_hub(self) -> bool {
        matches!(self, Stream::Policy | Stream::Control | Stream::Queries)
    }

    fn newest_matters(self) -> bool {
        matches!(self, Stream::Policy | Stream::Control)
    }
}

/// The Zenoh keys of one run and protocol version: `cdp/RUN/vP/...`. This
/// layout is the one thing every version keeps, so that a hub can name a
/// peer of another version or run.
#[derive(Clone)]
pub(super) struct Keys {
    pub(super) run: String,
    pub(super) version: u32,
}

impl Keys {
    pub(super) fn new(run: &str, version: u32) -> Self {
        Self { run: run.to_string(), version }
    }

    pub(super) fn stream(&self, s: Stream) -> String {
        format!("cdp/{}/v{}/{}", self.run, self.version, s.name())
    }

    /// The transitions of one remote actor id.
    pub(super) fn lane(&self, actor: u32) -> String {
        format!("{}/{actor}", self.stream(Stream::Transitions))
    }

    /// The hub's credit for one remote actor id's lane (`Credit`).
    pub(super) fn credit(&self, actor: u32) -> String {
        format!("cdp/{}/v{}/credit/{actor}", self.run, self.version)
    }

    /// The hub answers queries here with its resolved configuration.
    pub(super) fn config(&self) -> String {
        format!("cdp/{}/v{}/config", self.run, self.version)
    }

    /// A host's liveliness token `kind`: `knock` from the moment it connects
    /// (so that a hub of another run or version can name it), `host` once its
    /// streams are ready (a join: the hub repeats the newest policy and control).
    pub(super) fn token(&self, kind: &str, side: Side, name: &str) -> String {
        format!("cdp/{}/v{}/{kind}/{}/{name}", self.run, self.version, side.name())
    }

    /// The liveliness token of the owner of an actor id: `owner/<id>/<incarnation>/<host>`.
    pub(super) fn owner(&self, actor: u32, incarnation: u32, host: &str) -> String {
        format!("cdp/{}/v{}/owner/{actor}/{incarnation}/{host}", self.run, self.version)
    }

    /// Every owner token of this run and version.
    pub(super) fn owners(&self) -> String {
        format!("cdp/{}/v{}/owner/*/*/*", self.run, self.version)
    }

    /// The hub answers actor claims here (`owners.rs`).
    pub(super) fn claim(&self) -> String {
        format!("cdp/{}/v{}/claim", self.run, self.version)
    }

    /// The hub's beat: an empty message every [`super::liveliness::BEAT`].
    pub(super) fn beat(&self) -> String {
        format!("cdp/{}/v{}/beat", self.run, self.version)
    }

    /// Every token of every run and version.
    pub(super) fn any_token() -> &'static str {
        "cdp/*/*/*/*/*"
    }
}

/// A token's parts: (run, version, kind, side, name).
pub(super) fn parse_token(key: &str) -> Option<(&str, &str, &str, &str, &str)> {
    let mut p = key.split('/');
    match (p.next(), p.next(), p.next(), p.next(), p.next(), p.next(), p.next()) {
        (Some("cdp"), Some(run), Some(v), Some(kind @ ("knock" | "host" | "stopped")), Some(side), Some(name), None) => Some((run, v, kind, side, name)),
        _ => None,
    }
}

/// An owner token's parts: (actor, incarnation, host).
pub(super) fn parse_owner(key: &str) -> Option<(u32, u32, &str)> {
    let mut p = key.rsplitn(4, '/');
    let (host, incarnation, actor) = (p.next()?, p.next()?.parse().ok()?, p.next()?.parse().ok()?);
    p.next()?.ends_with("/owner").then_some((actor, incarnation, host))
}

/// The name a bridge's session goes by in its liveliness tokens: the host,
/// this bridge process (`cdp join` restarts one that failed) and, for a
/// redialled session, its count. Each session has a name of its own, so that
/// an old session's token, which the other hosts may see expire after the
/// new one's appeared, is not taken for the new session leaving.
pub(super) fn session_host_name(host: &str, pid: u32, redials: u32) -> String {
    if redials == 0 { format!("{host}+{pid}") } else { format!("{host}+{pid}+r{redials}") }
}

/// Whether a token's name is one of this bridge process's sessions.
pub(super) fn is_this_bridge(name: &str, host: &str, pid: u32) -> bool {
    name.strip_prefix(&session_host_name(host, pid, 0)).is_some_and(|rest| rest.is_empty() || rest.starts_with("+r"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::PROTOCOL_VERSION;

    #[test]
    fn host_tokens_name_run_version_side_and_host() {
        let k = Keys::new("r1", PROTOCOL_VERSION);
        assert_eq!(parse_token(&k.token("host", Side::Spoke, "box")), Some(("r1", &*format!("v{PROTOCOL_VERSION}"), "host", "spoke", "box")));
        assert_eq!(parse_token(&k.token("knock", Side::Hub, "b")).map(|t| t.2), Some("knock"));
        assert_eq!(parse_token("cdp/r1/v5/transitions"), None);
        assert_eq!(parse_token("cdp/r1/v5/other/spoke/box"), None);
    }

    #[test]
    fn owner_tokens_name_actor_incarnation_and_host() {
        let k = Keys::new("r1", PROTOCOL_VERSION);
        let key = k.owner(3, 2, "box-7+40");
        assert_eq!(parse_owner(&key), Some((3, 2, "box-7+40")));
        assert!(zenoh::key_expr::KeyExpr::try_from(key.clone()).is_ok(), "{key}");
        let pattern = zenoh::key_expr::KeyExpr::try_from(k.owners()).unwrap();
        assert!(pattern.intersects(&zenoh::key_expr::KeyExpr::try_from(key).unwrap()));
        // Host tokens and stream keys are not owners, nor is a malformed id.
        assert_eq!(parse_owner(&k.token("host", Side::Spoke, "box")), None);
        assert_eq!(parse_owner("cdp/r1/v8/owner/x/2/box"), None);
        assert_eq!(parse_owner("cdp/r1/v8/transitions"), None);
    }

    /// The old session's token expiring after a redial names the old session, not the new one.
    #[test]
    fn a_redialled_session_goes_by_a_name_of_its_own() {
        let k = Keys::new("r1", PROTOCOL_VERSION);
        let names: Vec<String> = (0..3).map(|n| session_host_name("box-7", 40, n)).collect();
        let restarted = session_host_name("box-7", 41, 0);
        assert!(names[1] != names[0] && names[2] != names[1] && !names.contains(&restarted), "{names:?} {restarted}");
        for n in &names {
            let token = k.token("host", Side::Spoke, n);
            assert_eq!(parse_token(&token).map(|t| t.4), Some(n.as_str()), "{token}");
            assert!(zenoh::key_expr::KeyExpr::try_from(token.clone()).is_ok(), "{token} is not a Zenoh key");
            assert!(is_this_bridge(n, "box-7", 40), "{n}");
        }
        // Another bridge process of the host (restarted), and another process whose pid starts alike, are not this one.
        assert!(!is_this_bridge(&restarted, "box-7", 40));
        assert!(!is_this_bridge(&session_host_name("box-7", 400, 0), "box-7", 40));
    }

    /// What the processes of a spoke write goes up; what the learner writes comes down.
    #[test]
    fn streams_cross_towards_their_readers() {
        let up: Vec<&str> = Stream::ALL.iter().filter(|s| !s.from_hub()).map(|s| s.name()).collect();
        assert_eq!(up, ["transitions", "labels", "status", "events"]);
        let newest: Vec<&str> = Stream::ALL.iter().filter(|s| s.newest_matters()).map(|s| s.name()).collect();
        assert_eq!(newest, ["policy", "control"], "what a late joiner needs at once");
    }
}
