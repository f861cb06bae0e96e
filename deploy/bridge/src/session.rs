//! One Zenoh session of a bridge, from its opening to its end: the spoke's
//! check of the hub and claim of its actors, a thread per stream
//! (`pumps.rs`), the hub's answers (its configuration, the claims), and the
//! main loop that watches the hosts' tokens (`Hosts`), repeats the stop,
//! reports this host's status and decides when the session ends or must be
//! redialled.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::ipc::{Inbox, Outbox, RunIpc, Stream};
use cdp_shared::network::NetworkConfig;
use cdp_shared::runtime::stop_requested;
use cdp_shared::wire::{ActorOwner, BridgeStatus, Status};
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

use super::farewell::Farewell;
use super::keys::{is_this_bridge, parse_token, session_host_name, Keys};
use super::liveliness::{claim_actors, owner_tokens, watch_hosts, Beat, Claims, Tokens, BEAT_STALE};
use super::pumps::{carry, Shared};
use super::{run_qos, Bridge, HubSilent, OwnedElsewhere, Side, HUB_GONE};

/// How one Zenoh session of a bridge ended.
pub(super) enum SessionEnd {
    /// Stopped (signal) or the run is over.
    Stopped,
    /// A spoke's link carried nothing from the hub: open a fresh session.
    Redial,
}

/// One Zenoh session of a bridge: open it, check the hub and claim this
/// host's actors (a spoke), start a thread per stream, then watch the hosts
/// until the run ends, a stop signal comes, or (a spoke) the link goes quiet
/// and must be redialled. `redials`: the sessions this bridge opened before this one.
pub(super) fn run(bridge: &Bridge, redials: u32) -> Result<SessionEnd> {
    let mut link = Link::open(bridge, redials)?;
    link.owned = link.spoke_claims()?;
    let owner_tokens = match &link.owned {
        Some(grants) => owner_tokens(&link.session, &link.keys, grants, &link.me)?,
        None => Vec::new(),
    };
    let streams = Streams::start(&link)?;
    let ends = Ends::open(&link)?;
    let net = &bridge.settings.network;
    let endpoint = if link.side() == Side::Hub { net.listen_endpoint() } else { &net.hub };
    tracing::info!(run = %bridge.args.run_id, side = link.side().name(), host = %link.me, %endpoint, redial = redials > 0, "bridge up");
    let mut watch = Watch::new();
    let result = loop {
        if let Some(end) = watch.turn(&link, &ends, &streams.shared)? {
            break Ok(end);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    streams.shared.done.store(true, Ordering::SeqCst);
    // The hold keeps the actors' transitions until the next session carries them.
    streams.shared.carrying.store(false, Ordering::SeqCst);
    if matches!(result, Ok(SessionEnd::Redial)) {
        // Closing the session fails the puts of any thread blocked on the dead link.
        drop((ends, owner_tokens, link.beat.take(), link.knock.take()));
        // A close over a dead link can time out (eclipse-zenoh/zenoh#2675); the new session does not need it.
        if let Err(e) = link.session.close().wait() {
            tracing::warn!(error = %e, "closing the Zenoh session to redial");
        }
    }
    streams.finish(result, watch.hosts.joined.len())
}

/// What one session's parts share: the bridge it serves, its Zenoh session
/// and keys, its name in the tokens, and (a spoke) the actor ids granted to it.
pub(super) struct Link<'a> {
    pub(super) bridge: &'a Bridge,
    pub(super) session: zenoh::Session,
    pub(super) keys: Keys,
    /// This session's name in its tokens (`session_host_name`).
    pub(super) me: String,
    pub(super) redials: u32,
    /// A spoke's actor ids, each granted by the hub (with its incarnation)
    /// before anything of it leaves this host.
    pub(super) owned: Option<Arc<BTreeMap<u32, u32>>>,
    /// Held from the moment it connects: a hub of another run or version names this host in its log.
    knock: Option<zenoh::liveliness::LivelinessToken>,
    beat: Option<Beat>,
}

impl<'a> Link<'a> {
    fn open(bridge: &'a Bridge, redials: u32) -> Result<Self> {
        let args = &bridge.args;
        let me = session_host_name(&args.host, std::process::id(), redials);
        let dictionary = std::env::temp_dir().join(format!("cdp-bridge-{}", std::process::id())).join("users");
        let session = open_session(&bridge.settings.network, args.side, bridge.password.as_deref(), &dictionary);
        let _ = std::fs::remove_dir_all(dictionary.parent().expect("a file in a folder"));
        let session = session?;
        let keys = Keys::new(&args.run_id, args.protocol);
        // This host knocks first: a hub of another run or version names it in its log.
        let knock = session.liveliness().declare_token(keys.token("knock", args.side, &me)).wait().map_err(|e| anyhow!("declaring this host's liveliness token: {e}"))?;
        let beat = Beat::declare(&session, &keys, args.side, &bridge.beats)?;
        Ok(Self { bridge, session, keys, me, redials, owned: None, knock: Some(knock), beat: Some(beat) })
    }

    pub(super) fn side(&self) -> Side {
        self.bridge.args.side
    }

    /// A spoke: check that the hub runs this configuration, then claim this
    /// host's actor ids (the grants written for `cdp join` on the first
    /// session). A redialled session whose hub stays silent ends the process
    /// ([`HUB_GONE`]).
    fn spoke_claims(&self) -> Result<Option<Arc<BTreeMap<u32, u32>>>> {
        let (args, net) = (&self.bridge.args, &self.bridge.settings.network);
        if args.side != Side::Spoke {
            return Ok(None);
        }
        let redial = self.redials > 0;
        let gone = |e: anyhow::Error| -> anyhow::Error {
            if redial && e.is::<HubSilent>() {
                tracing::error!(hub = %net.hub, "{e:#}");
                std::process::exit(HUB_GONE);
            }
            e
        };
        // A redial waits for the hub as long as the first dial would from the last beat.
        let since = || if redial { self.bridge.beats.newest().unwrap_or_else(Instant::now) } else { Instant::now() };
        check_hub_config(&self.session, &self.keys, &self.bridge.text, net, since()).map_err(gone)?;
        if args.actors.is_empty() {
            return Ok(None);
        }
        let patience = Duration::from_secs_f64(net.host_timeout);
        let grants = claim_actors(&self.session, &self.keys, &args.host, &args.actors, &net.hub, patience, since()).map_err(gone)?;
        if let (Some(path), false) = (&args.grants, redial) {
            let text = serde_json::to_string(&grants)?;
            std::fs::write(path, text).with_context(|| format!("writing the granted incarnations to {}", path.display()))?;
        }
        Ok(Some(Arc::new(grants)))
    }
}

/// The session's stream threads and what they share with its main loop.
struct Streams {
    shared: Arc<Shared>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Streams {
    /// One thread per stream, so that a publisher blocked by backpressure
    /// (transitions) never holds up another stream (control, queries). Each
    /// opens its own local end first, with the run's sizes and protocol
    /// attribute; this returns once every one is open.
    fn start(link: &Link) -> Result<Self> {
        let (args, net) = (&link.bridge.args, &link.bridge.settings.network);
        let shared = Arc::new(Shared { carrying: link.bridge.carrying.clone(), ..Default::default() });
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let qos = run_qos(&link.bridge.settings)?;
        let mut threads = Vec::new();
        // The hub takes each remote actor id's transitions on a lane of its own.
        let lanes: Vec<(Stream, Option<u32>)> = Stream::ALL
            .into_iter()
            .flat_map(|stream| match (stream, args.side) {
                (Stream::Transitions, Side::Hub) => net.remote_actors.iter().map(|&a| (stream, Some(a as u32))).collect(),
                _ => vec![(stream, None)],
            })
            .collect();
        for &(stream, lane) in &lanes {
            let (session, shared, ready, keys, side, owned) = (link.session.clone(), shared.clone(), ready_tx.clone(), link.keys.clone(), args.side, link.owned.clone());
            let name = lane.map_or_else(|| format!("bridge-{}", stream.name()), |a| format!("bridge-{}-{a}", stream.name()));
            let thread = std::thread::Builder::new().name(name).spawn(move || {
                let result = carry(stream, lane, side, &keys, qos, &session, &shared, owned, &ready);
                if let Err(e) = result {
                    let e = e.context(match lane {
                        Some(actor) => format!("carrying actor {actor}'s {}", stream.name()),
                        None => format!("carrying {}", stream.name()),
                    });
                    // Before it was ready the error goes to the start-up; later, to the main loop.
                    if let Err(std::sync::mpsc::SendError(Err(e))) = ready.send(Err(e)) {
                        shared.fail(e);
                    }
                }
            });
            threads.push(thread.context("starting a bridge thread")?);
        }
        drop(ready_tx);
        for _ in &lanes {
            ready_rx.recv().context("a bridge thread ended while starting")??;
        }
        // From here on a thread's error fails its send on the closed channel and
        // goes to the main loop (`Shared::fail`), which ends the session.
        drop(ready_rx);
        Ok(Self { shared, threads })
    }

    /// The session's end, once the main loop has told the threads to leave:
    /// a thread blocked on a peer that is gone would hold the exit, so they
    /// get a moment, and then the bridge leaves without them.
    fn finish(self, result: Result<SessionEnd>, hosts: usize) -> Result<SessionEnd> {
        let deadline = Instant::now() + Duration::from_secs(1);
        while Instant::now() < deadline && !self.threads.iter().all(|t| t.is_finished()) {
            std::thread::sleep(Duration::from_millis(20));
        }
        // Once its threads are gone (none can say "carrying" again).
        self.shared.carrying.store(false, Ordering::SeqCst);
        tracing::info!(traffic = %self.shared.traffic(), hosts, "bridge stopped");
        if self.threads.iter().all(|t| t.is_finished()) {
            result
        } else if matches!(result, Ok(SessionEnd::Redial)) {
            // `cdp join` restarts a bridge that failed.
            bail!("a stream thread stayed blocked after its Zenoh session closed; redialling in a new bridge process")
        } else {
            result?;
            // A thread still blocked on a peer that is gone: end the process without it.
            std::process::exit(0);
        }
    }
}

/// The session's ends besides the streams, opened once every stream is:
/// the node that tells `cdp join` the bridge is up, this host's token, the
/// hub's answers, this host's status stream and the watch on the hosts.
struct Ends {
    hosts: Tokens,
    /// The hub: the claims it answers and the owners' tokens it watches.
    claims: Option<Claims>,
    /// The hub answers with its configuration; a spoke compares it with its own.
    _config: Option<zenoh::query::Queryable<()>>,
    _token: zenoh::liveliness::LivelinessToken,
    /// This host's view of the owners goes out here (the launcher takes over
    /// what the hub was granted; the recorder logs it).
    status_out: Outbox<Status>,
    /// The hub reads the actors' statuses here, for the incarnations their restarts reached.
    status_in: Option<Inbox<Status>>,
    _node: cdp_shared::ipc::Node<cdp_shared::ipc::Service>,
}

impl Ends {
    fn open(link: &Link) -> Result<Self> {
        let (bridge, side) = (link.bridge, link.side());
        let ipc = RunIpc::new(&bridge.args.run_id)?;
        let node = ipc.node(&format!("bridge-{}", side.name()))?;
        let token = link.session.liveliness().declare_token(link.keys.token("host", side, &link.me)).wait().map_err(|e| anyhow!("declaring this host's liveliness token: {e}"))?;
        let config = match side {
            Side::Hub => {
                let (text, key) = (bridge.text.clone(), link.keys.config());
                let queryable = link.session.declare_queryable(key.clone()).callback(move |q| {
                    let _ = q.reply(q.key_expr().clone(), text.clone()).wait();
                });
                Some(queryable.wait().map_err(|e| anyhow!("declaring the Zenoh queryable {key}: {e}"))?)
            }
            Side::Spoke => None,
        };
        let claims = if side == Side::Hub { Some(Claims::declare(&link.session, &link.keys, &bridge.book)?) } else { None };
        let qos_small = bridge.settings.runtime.qos(0, 0);
        let status_out = ipc.publisher::<Status>(&node, &qos_small)?;
        let status_in = if side == Side::Hub { Some(ipc.subscribe::<Status>(&node, &qos_small)?) } else { None };
        let hosts = watch_hosts(&link.session)?;
        Ok(Self { hosts, claims, _config: config, _token: token, status_out, status_in, _node: node })
    }
}

/// The other hosts of the run, as this session sees their tokens.
#[derive(Default)]
struct Hosts {
    /// Each host's token up, since when.
    joined: BTreeMap<String, Instant>,
    /// The hub: the spokes that may not have heard the stop yet (`farewell.rs`).
    farewell: Farewell,
    /// A spoke: since when the hub's token is gone.
    hub_away: Option<Instant>,
    /// A spoke: whether this session sees the hub's token.
    hub_here: bool,
}

impl Hosts {
    /// Take in what changed; `Ok(true)`: the session must be redialled (the
    /// hub came back on a link that carries nothing down).
    fn hear(&mut self, link: &Link, tokens: &Tokens, shared: &Shared) -> Result<bool> {
        while let Some(s) = tokens.try_recv().map_err(|e| anyhow!("host liveliness: {e}"))? {
            if self.hear_one(link, &s, shared)? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    fn hear_one(&mut self, link: &Link, s: &Sample, shared: &Shared) -> Result<bool> {
        let args = &link.bridge.args;
        let key = s.key_expr().as_str().to_string();
        let Some((run, version, kind, side, name)) = parse_token(&key) else { return Ok(false) };
        if run != args.run_id || version != format!("v{}", args.protocol) {
            if s.kind() == SampleKind::Put && kind == "knock" {
                tracing::error!(
                    host = name,
                    "refused a {side} of run {run:?} protocol {version}: this bridge serves run {:?} protocol v{}; nothing of it crosses",
                    args.run_id,
                    args.protocol
                );
            }
            return Ok(false);
        }
        // This process's own sessions, the old ones included, are not other hosts.
        if kind == "knock" || (side == args.side.name() && is_this_bridge(name, &args.host, std::process::id())) {
            return Ok(false);
        }
        if side == Side::Spoke.name() {
            match (kind, s.kind()) {
                ("stopped", SampleKind::Put) => self.farewell.acknowledged(name),
                ("host", up) => self.farewell.host(name, up == SampleKind::Put, Instant::now()),
                _ => {}
            }
        }
        if kind != "host" {
            return Ok(false);
        }
        if side == Side::Hub.name() {
            if let (SampleKind::Put, Some(_), Some(grants)) = (s.kind(), self.hub_away, &link.owned) {
                // Back after its link was down: this host may have been taken
                // over meanwhile. Nothing leaves (hub_away still holds the
                // threads) until the hub grants every id again, as it was.
                // A link that came back carrying nothing down (no answer
                // within BEAT_STALE) is redialled, and the fresh session claims.
                let ids: Vec<u32> = grants.keys().copied().collect();
                match claim_actors(&link.session, &link.keys, &args.host, &ids, &link.bridge.settings.network.hub, BEAT_STALE, Instant::now()) {
                    Ok(again) if again == **grants => {}
                    Ok(again) => bail!(OwnedElsewhere(format!("the hub granted this host's actors as {again:?} after its link came back, not as {grants:?}"))),
                    Err(e) if e.is::<HubSilent>() => {
                        tracing::warn!("{e:#} after its link came back: redialling with a fresh session");
                        return Ok(true);
                    }
                    Err(e) => return Err(e),
                }
            }
            if s.kind() == SampleKind::Put && self.hub_away.is_some() {
                // What was on the way while the link was down arrived or is lost.
                shared.forgive.store(true, Ordering::SeqCst);
            }
            self.hub_away = (s.kind() == SampleKind::Delete).then(Instant::now);
            self.hub_here = s.kind() == SampleKind::Put;
            shared.hub_away.store(self.hub_away.is_some(), Ordering::SeqCst);
        }
        match s.kind() {
            SampleKind::Put => {
                tracing::info!(host = name, side, "a host joined the run");
                self.joined.insert(key, Instant::now());
                // History does not cross hosts: the newcomer gets the newest policy and control now.
                shared.joins.fetch_add(1, Ordering::SeqCst);
            }
            SampleKind::Delete => {
                tracing::warn!(host = name, side, "a host left the run (or its link is down)");
                self.joined.remove(&key);
            }
        }
        Ok(false)
    }
}

/// The session's main loop: what it has seen and when it last did each thing.
struct Watch {
    opened: Instant,
    hosts: Hosts,
    /// When the learner's stop passed.
    stop_seen: Option<Instant>,
    /// A spoke: its token saying it heard the stop.
    stopped_token: Option<zenoh::liveliness::LivelinessToken>,
    last_waiting: Vec<String>,
    last_repeat: Instant,
    last_beat: Instant,
    last_report: Instant,
    last_status: Instant,
    /// The hub: its last policy repeat for a remote actor left behind.
    last_policy_ask: Option<Instant>,
}

impl Watch {
    fn new() -> Self {
        let now = Instant::now();
        Self {
            opened: now,
            hosts: Hosts::default(),
            stop_seen: None,
            stopped_token: None,
            last_waiting: Vec::new(),
            last_repeat: now,
            last_beat: now,
            last_report: now,
            last_status: now - Duration::from_secs(10),
            last_policy_ask: None,
        }
    }

    /// One turn of the main loop; `Some` when the session ends.
    fn turn(&mut self, link: &Link, ends: &Ends, shared: &Shared) -> Result<Option<SessionEnd>> {
        if self.last_report.elapsed() > Duration::from_secs(10) {
            tracing::info!(hosts = self.hosts.joined.len(), traffic = %shared.traffic(), "bridge traffic (messages carried)");
            self.last_report = Instant::now();
        }
        if stop_requested() {
            return Ok(Some(SessionEnd::Stopped));
        }
        if let Some(e) = shared.failure.lock().expect("not poisoned").take() {
            // A stream thread gave up (a local service failed, a send over a
            // dead link): the session ends and a fresh one takes over.
            tracing::warn!("a stream thread failed: {e:#}; redialling with a fresh session");
            return Ok(Some(SessionEnd::Redial));
        }
        if self.lingered(link) {
            return Ok(Some(SessionEnd::Stopped));
        }
        self.note_stop(link, shared)?;
        if let Some(beat) = &link.beat {
            beat.send_due(&mut self.last_beat);
        }
        let redial_now = self.hosts.hear(link, &ends.hosts, shared)?;
        if let Some(claims) = &ends.claims {
            claims.hear_owners(&link.bridge.book)?;
        }
        if let Some(inbox) = &ends.status_in {
            self.hear_statuses(link, inbox, shared)?;
        }
        if self.last_status.elapsed() > Duration::from_secs(1) {
            self.send_status(link, &ends.status_out, shared)?;
            self.last_status = Instant::now();
        }
        let net = &link.bridge.settings.network;
        if let Some(t) = self.hosts.hub_away.filter(|t| t.elapsed().as_secs_f64() > net.host_timeout) {
            tracing::error!(hub = %net.hub, seconds = t.elapsed().as_secs_f64(), "the hub has been unreachable longer than network.host_timeout: giving up");
            std::process::exit(HUB_GONE);
        }
        if redial_now {
            return Ok(Some(SessionEnd::Redial));
        }
        let quiet = link.bridge.beats.newest().map(|t| t.elapsed());
        if self.stop_seen.is_none() && self.hosts.hub_here && self.opened.elapsed() > BEAT_STALE && quiet.is_some_and(|q| q > BEAT_STALE) {
            tracing::warn!(hub = %net.hub, quiet_s = quiet.unwrap_or_default().as_secs_f64(), "the hub is seen but nothing of it arrives (a half-open link): redialling with a fresh session");
            return Ok(Some(SessionEnd::Redial));
        }
        Ok(None)
    }

    /// The run is over: carry the last statuses for a moment, then end; the
    /// hub not before every spoke that may come back heard the stop (at
    /// most `network.host_timeout`).
    fn lingered(&mut self, link: &Link) -> bool {
        let Some(t) = self.stop_seen.filter(|t| t.elapsed() > LINGER) else { return false };
        let patience = Duration::from_secs_f64(link.bridge.settings.network.host_timeout);
        let waiting = if link.side() == Side::Hub { self.hosts.farewell.waiting_for(Instant::now(), patience) } else { Vec::new() };
        if waiting.is_empty() {
            return true;
        }
        if t.elapsed() > patience {
            tracing::warn!(?waiting, "the run is over, but these hosts did not hear the stop within network.host_timeout; ending anyway (they give up by themselves)");
            return true;
        }
        if waiting != self.last_waiting {
            tracing::info!(?waiting, "the run is over; repeating the stop until these hosts hear it (at most network.host_timeout)");
            self.last_waiting = waiting;
        }
        false
    }

    /// The learner's stop passed: a spoke says it heard it; the hub repeats it every [`STOP_REPEAT`].
    fn note_stop(&mut self, link: &Link, shared: &Shared) -> Result<()> {
        if self.stop_seen.is_none() && shared.stop.load(Ordering::SeqCst) {
            self.stop_seen = Some(Instant::now());
            if link.side() == Side::Spoke {
                // The hub waits for this before it ends (`farewell.rs`).
                let token = link.session.liveliness().declare_token(link.keys.token("stopped", link.side(), &link.me)).wait();
                self.stopped_token = Some(token.map_err(|e| anyhow!("declaring this host's stopped token: {e}"))?);
            }
        }
        if self.stop_seen.is_some() && link.side() == Side::Hub && self.last_repeat.elapsed() > STOP_REPEAT {
            // The control thread repeats its newest message: the stop.
            shared.stop_repeats.fetch_add(1, Ordering::SeqCst);
            self.last_repeat = Instant::now();
        }
        Ok(())
    }

    /// The hub: the incarnations the actors' restarts reached, and a policy
    /// repeat for a remote actor still on an older policy.
    fn hear_statuses(&mut self, link: &Link, inbox: &Inbox<Status>, shared: &Shared) -> Result<()> {
        let remote_ids = &link.bridge.settings.network.remote_actors;
        let mut book = link.bridge.book.lock().expect("not poisoned");
        while let Some(m) = inbox.next()? {
            match m {
                Ok(Status::Actor(a)) => {
                    book.seen(a.actor, a.incarnation);
                    if remote_ids.contains(&(a.actor as usize)) && shared.ask_policy_repeat(a.policy_version, Instant::now(), &mut self.last_policy_ask) {
                        tracing::info!(actor = a.actor, version = a.policy_version, "a remote actor still runs an older policy than the newest: sending the newest again");
                    }
                }
                // Every incarnation whose batches the learner took: a restarted
                // bridge, whose book is new, learns them here before any takeover.
                Ok(Status::Learner(l)) => {
                    for i in &l.actor_intake {
                        book.seen(i.actor, i.incarnation);
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// This host's status: its view of the owners (the hub takes over an id
    /// whose owner has been away too long) and what its streams counted.
    fn send_status(&self, link: &Link, out: &Outbox<Status>, shared: &Shared) -> Result<()> {
        let args = &link.bridge.args;
        let owners = match (args.side, &link.owned) {
            (Side::Hub, _) => {
                let mut book = link.bridge.book.lock().expect("not poisoned");
                for (actor, incarnation) in book.take_over_due(Instant::now()) {
                    tracing::warn!(actor, incarnation, "a remote actor's owner has been away longer than network.host_timeout + 15 s: the hub runs it from now on");
                }
                book.owners()
            }
            (Side::Spoke, Some(grants)) => grants.iter().map(|(&actor, &incarnation)| ActorOwner { actor, incarnation, host: link.me.clone(), alive: true }).collect(),
            (Side::Spoke, None) => Vec::new(),
        };
        let status = BridgeStatus {
            side: args.side.name().into(),
            host: args.host.clone(),
            pid: std::process::id(),
            owners,
            redials: link.redials,
            batches_unowned: shared.unowned.load(Ordering::Relaxed),
            malformed: shared.malformed.load(Ordering::Relaxed),
            policy_repeats: shared.policy_repeats.load(Ordering::Relaxed),
            labeler: args.labeler,
        };
        out.send(&Status::Bridge(status))
    }
}

/// How long a bridge keeps carrying after the learner's stop.
const LINGER: Duration = Duration::from_secs(2);

/// How often the hub repeats the newest control (the stop) while it lingers:
/// a link redialled after a partition has been seen to lose the one put of
/// the stop, and a spoke that misses it waits `network.host_timeout` and
/// fails; a repeated stop is harmless.
const STOP_REPEAT: Duration = Duration::from_millis(200);

/// The Zenoh session of one host: peer mode, no scouting (only the
/// configured endpoints), mutual TLS with `network.tls_dir`, user/password
/// authentication when a password is set.
fn open_session(net: &NetworkConfig, side: Side, password: Option<&str>, dictionary: &Path) -> Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| c.insert_json5(key, &value).map_err(|e| anyhow!("zenoh setting {key} = {value}: {e}"));
    let list = |v: &[&str]| serde_json::to_string(v).expect("strings serialise");
    set(&mut c, "mode", "\"peer\"".into())?;
    match side {
        Side::Hub => {
            set(&mut c, "listen/endpoints", list(&[net.listen_endpoint()]))?;
            set(&mut c, "connect/endpoints", list(&[]))?;
        }
        Side::Spoke => {
            set(&mut c, "listen/endpoints", list(&[]))?;
            set(&mut c, "connect/endpoints", list(&[&net.hub]))?;
            // Keep redialling the hub, from the start and after every loss of the link.
            set(&mut c, "connect/timeout_ms", "-1".into())?;
            set(&mut c, "connect/exit_on_failure", "false".into())?;
            set(&mut c, "connect/retry", r#"{ period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2 }"#.into())?;
        }
    }
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    // A blocked publisher waits for its peer up to network.block_timeout (a
    // learner in a long round), then the link closes and the spoke redials: a
    // sender blocked on a link that broke under it would otherwise wait for
    // ever. (In microseconds; zenoh's "forever", -1, overflows its clock.)
    set(&mut c, "transport/link/tx/queue/congestion_control/block/wait_before_close", format!("{}", (net.block_timeout * 1e6) as u64))?;
    if net.tls() {
        // Mutual TLS: each side proves itself with a certificate of the run's
        // authority; a spoke also checks that the hub's names the address it dialled.
        let [ca, cert, key] = crate::certs::host_files(Path::new(&net.tls_dir))?;
        let path = |p: &Path| serde_json::to_string(&p.display().to_string()).expect("strings serialise");
        set(&mut c, "transport/link/tls/root_ca_certificate", path(&ca))?;
        set(&mut c, "transport/link/tls/enable_mtls", "true".into())?;
        set(&mut c, "transport/link/tls/verify_name_on_connect", "true".into())?;
        let (cert_key, key_key) = match side {
            Side::Hub => ("transport/link/tls/listen_certificate", "transport/link/tls/listen_private_key"),
            Side::Spoke => ("transport/link/tls/connect_certificate", "transport/link/tls/connect_private_key"),
        };
        set(&mut c, cert_key, path(&cert))?;
        set(&mut c, key_key, path(&key))?;
    }
    if let Some(password) = password {
        write_private(dictionary, &format!("{}:{password}\n", net.user))?;
        set(&mut c, "transport/auth/usrpwd/user", serde_json::to_string(&net.user)?)?;
        set(&mut c, "transport/auth/usrpwd/password", serde_json::to_string(password)?)?;
        set(&mut c, "transport/auth/usrpwd/dictionary_file", serde_json::to_string(&dictionary.display().to_string())?)?;
    }
    let endpoint = if side == Side::Hub { net.listen_endpoint() } else { net.hub.as_str() };
    zenoh::open(c).wait().map_err(|e| anyhow!("opening the Zenoh session ({} at {endpoint}): {e}", side.name()))
}

/// Write `text` to a new file only its owner can read (its folder made).
fn write_private(path: &Path, text: &str) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    crate::certs::write_new(path, text, 0o600)
}

/// A spoke joins only a hub that runs the same configuration (same protocol
/// version: the key carries it). Waits for the hub until `network.host_timeout`
/// after `since`; a hub that stays silent is a [`HubSilent`] error.
fn check_hub_config(session: &zenoh::Session, keys: &Keys, ours: &str, net: &NetworkConfig, since: Instant) -> Result<()> {
    loop {
        let replies = session.get(keys.config()).timeout(Duration::from_secs(2)).wait().map_err(|e| anyhow!("asking the hub for its configuration: {e}"))?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                let theirs = sample.payload().try_to_string().map_err(|e| anyhow!("the hub's configuration is not text: {e}"))?;
                if let Some(difference) = first_difference(&theirs, ours) {
                    bail!("the hub runs another configuration than this host: {difference}");
                }
                return Ok(());
            }
        }
        if stop_requested() {
            bail!("stopped while waiting for the hub");
        }
        if since.elapsed().as_secs_f64() > net.host_timeout {
            return Err(HubSilent(format!(
                "no hub of this run (protocol v{}) answered at {} within {} s (network.host_timeout): is `cdp run` up there, \
                 with the same --run-id, password and cdp version?",
                keys.version, net.hub, net.host_timeout
            ))
            .into());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// A resolved configuration's settings: its lines without comments and
/// blank lines (the header names the file it was resolved from, which may
/// lie in another folder on every host), and without `network.tls_dir`
/// (each host's own certificates).
fn settings_lines(text: &str) -> Vec<&str> {
    text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with("tls_dir =")).collect()
}

/// The first setting where two configurations differ, `None` if they agree.
fn first_difference(hub: &str, here: &str) -> Option<String> {
    let (h, o) = (settings_lines(hub), settings_lines(here));
    (0..h.len().max(o.len())).find_map(|i| {
        let (a, b) = (h.get(i).copied().unwrap_or("<end>"), o.get(i).copied().unwrap_or("<end>"));
        (a != b).then(|| format!("hub {a:?}, here {b:?} (setting line {})", i + 1))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differences_are_named_by_setting_and_comments_do_not_count() {
        assert_eq!(first_difference("a = 1\nb = 2\n", "a = 1\nb = 3\n").as_deref(), Some("hub \"b = 2\", here \"b = 3\" (setting line 2)"));
        assert_eq!(first_difference("a = 1", "a = 1\nx = 0").as_deref(), Some("hub \"<end>\", here \"x = 0\" (setting line 2)"));
        // Resolved from files in other folders on each host: the same settings.
        assert_eq!(first_difference("# resolved from /a/c.toml\na = 1\n", "# resolved from /home/b/c.toml\n\na = 1\n"), None);
        assert_eq!(first_difference("[network]\ntls_dir = \"/a/hub\"\n", "[network]\ntls_dir = \"/a/act\"\n"), None, "each host has its own certificates");
    }
}
