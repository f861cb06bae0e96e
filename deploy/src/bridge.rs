//! `cdp bridge`: a run's streams between hosts, over Zenoh.
//!
//! Every host of a run keeps its own iceoryx2 services (shared memory); one
//! bridge process per host carries each stream across, in one direction:
//!
//! ```text
//! stream        direction       zenoh key (under cdp/<run>/v<protocol>/)
//! transitions   spoke -> hub    transitions/<actor id>   a BatchHeader log record + payload
//! labels        spoke -> hub    labels        bytes as in iceoryx2
//! status        spoke -> hub    status
//! events        spoke -> hub    events
//! policy        hub -> spoke    policy        a PolicyHeader log record + payload
//! control       hub -> spoke    control
//! queries       hub -> spoke    queries
//! ```
//!
//! The hub is the learner's host (learner, recorder, launcher); a spoke runs
//! some actors or the labeler (`cdp join`). Because each stream crosses in
//! one direction only, a bridge never reads back what it wrote.
//!
//! - A lane per remote actor: each remote actor id's transitions have a key,
//!   a thread and an iceoryx2 publisher of their own at the hub, so each
//!   has a queue at the learner as deep as a local actor's, and one whose
//!   queue is full holds up no other.
//! - Lossless: every Zenoh publisher but the policy's blocks under congestion
//!   and never gives up on a slow peer, so with `runtime.backpressure =
//!   "block"` a slow learner stalls the remote actors exactly as it stalls
//!   local ones. With `drop_oldest` the transitions publisher drops instead;
//!   the learner counts every lost batch from the sequence numbers, as it
//!   does locally.
//! - The policy fans out to every spoke from one publisher, so a blocking
//!   put would let one stuck spoke hold the others' policy back. It drops
//!   under congestion instead: only the newest policy matters, and the hub
//!   sends it again when a remote actor's status still shows an older one
//!   [`POLICY_STALE`] after the newest went out (counted, `policy_repeats`).
//! - Late joiners: iceoryx2 history does not cross hosts, so the hub repeats
//!   the newest policy and control whenever a host (re)joins, and the
//!   learner's stop (control alone) every 200 ms while it lingers after the
//!   run: until every spoke that may come back has heard it (`farewell.rs`).
//! - Isolation: keys carry the run id and the protocol version; a host of
//!   another run or version is named in the log and nothing of it crosses.
//!   A spoke checks that the hub runs the same resolved configuration.
//! - Authentication: Zenoh user/password (`[network] user`, `password_file`),
//!   and/or mutual TLS (`network.tls_dir`, certificates by `cdp certs`); a
//!   hub reachable from other machines refuses to start with neither.
//! - Partitions: the spoke redials the hub until it answers; what was sent
//!   while the link was down is lost and counted by the learner. The hub
//!   beats (`beat`, every 250 ms); a spoke that hears no beat for 3 s while
//!   it still sees the hub opens a fresh Zenoh session (a half-open link).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::ipc::{iox, MsgPublisher, MsgSubscriber, Qos, RunIpc, Stream, UpdateConnections};
use cdp_shared::network::NetworkConfig;
use cdp_shared::runtime::{stop_requested, ProcessSettings};
use cdp_shared::wire::{BatchLayout, LogRecord};
#[cfg(test)]
use cdp_shared::wire::PROTOCOL_VERSION;
use zenoh::handlers::FifoChannel;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// Which host this bridge serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Side {
    /// The learner's host: listens.
    Hub,
    /// Another host (actors, the labeler): connects to the hub.
    Spoke,
}

impl Side {
    fn name(self) -> &'static str {
        match self {
            Side::Hub => "hub",
            Side::Spoke => "spoke",
        }
    }
}

/// Which way each stream crosses between hosts.
trait Crossing {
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
pub(crate) struct Keys {
    run: String,
    version: u32,
}

impl Keys {
    pub(crate) fn new(run: &str, version: u32) -> Self {
        Self { run: run.to_string(), version }
    }

    fn stream(&self, s: Stream) -> String {
        format!("cdp/{}/v{}/{}", self.run, self.version, s.name())
    }

    /// The transitions of one remote actor id.
    fn lane(&self, actor: u32) -> String {
        format!("{}/{actor}", self.stream(Stream::Transitions))
    }

    /// The hub's credit for one remote actor id's lane (`Credit`).
    fn credit(&self, actor: u32) -> String {
        format!("cdp/{}/v{}/credit/{actor}", self.run, self.version)
    }

    /// The hub answers queries here with its resolved configuration.
    fn config(&self) -> String {
        format!("cdp/{}/v{}/config", self.run, self.version)
    }

    /// A host's liveliness token `kind`: `knock` from the moment it connects
    /// (so that a hub of another run or version can name it), `host` once its
    /// streams are ready (a join: the hub repeats the newest policy and control).
    fn token(&self, kind: &str, side: Side, name: &str) -> String {
        format!("cdp/{}/v{}/{kind}/{}/{name}", self.run, self.version, side.name())
    }

    /// The liveliness token of the owner of an actor id: `owner/<id>/<incarnation>/<host>`.
    fn owner(&self, actor: u32, incarnation: u32, host: &str) -> String {
        format!("cdp/{}/v{}/owner/{actor}/{incarnation}/{host}", self.run, self.version)
    }

    /// Every owner token of this run and version.
    fn owners(&self) -> String {
        format!("cdp/{}/v{}/owner/*/*/*", self.run, self.version)
    }

    /// The hub answers actor claims here (`owners.rs`).
    fn claim(&self) -> String {
        format!("cdp/{}/v{}/claim", self.run, self.version)
    }

    /// The hub's beat: an empty message every [`BEAT`].
    fn beat(&self) -> String {
        format!("cdp/{}/v{}/beat", self.run, self.version)
    }

    /// Every token of every run and version.
    fn any_token() -> &'static str {
        "cdp/*/*/*/*/*"
    }
}

/// A token's parts: (run, version, kind, side, name).
fn parse_token(key: &str) -> Option<(&str, &str, &str, &str, &str)> {
    let mut p = key.split('/');
    match (p.next(), p.next(), p.next(), p.next(), p.next(), p.next(), p.next()) {
        (Some("cdp"), Some(run), Some(v), Some(kind @ ("knock" | "host" | "stopped")), Some(side), Some(name), None) => Some((run, v, kind, side, name)),
        _ => None,
    }
}

/// An owner token's parts: (actor, incarnation, host).
fn parse_owner(key: &str) -> Option<(u32, u32, &str)> {
    let mut p = key.rsplitn(4, '/');
    let (host, incarnation, actor) = (p.next()?, p.next()?.parse().ok()?, p.next()?.parse().ok()?);
    p.next()?.ends_with("/owner").then_some((actor, incarnation, host))
}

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

/// Local end of a stream that leaves this host.
enum Outgoing {
    Batches(cdp_shared::ipc::BatchIn),
    Policy(cdp_shared::ipc::PolicyIn),
    Messages(MsgSubscriber),
}

/// Local end of a stream that arrives on this host.
enum Incoming {
    Batches(cdp_shared::ipc::BatchOut),
    Policy(cdp_shared::ipc::PolicyOut),
    Messages(MsgPublisher),
}

/// Is `bytes` a control message that ends the run?
fn says_stop(stream: Stream, bytes: &[u8]) -> bool {
    stream == Stream::Control && cdp_shared::wire::decode::<cdp_shared::wire::Control>(bytes).is_ok_and(|c| c.stop)
}

struct Out {
    stream: Stream,
    local: Outgoing,
    /// A spoke's transitions: the actor ids this session may send, with the
    /// incarnation each was granted (an actor restarted here runs above it).
    owned: Option<Arc<BTreeMap<u32, u32>>>,
    remote: zenoh::pubsub::Publisher<'static>,
    /// A spoke's transitions: each owned id's lane (`Keys::lane`).
    lanes: BTreeMap<u32, zenoh::pubsub::Publisher<'static>>,
    /// A spoke's transitions under block backpressure: what the hub has
    /// taken of each lane, which bounds what may be on the way.
    credit: Option<Credit>,
    /// The newest message, for hosts that join later (policy, control).
    newest: Option<Vec<u8>>,
    /// The repeat count (`Shared::repeats_for`) when the newest was last repeated.
    repeats_seen: u64,
}

struct In {
    stream: Stream,
    remote: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    local: Incoming,
    /// The hub's lane under block backpressure: where it says what it has
    /// published of the lane (`HubCredit`).
    credit: Option<HubCredit>,
}

/// The hub's side of a lane's credit: it says what it published once a
/// quarter of the window has gone since it last did (a spoke with a full
/// window has a window on the way, so it always hears in time).
struct HubCredit {
    publisher: zenoh::pubsub::Publisher<'static>,
    /// The newest (incarnation, seq) published and not yet said, and how many since.
    newest: Option<(u32, u64)>,
    since: usize,
    every: usize,
}

/// Flow control of the transition lanes across hosts, under block
/// backpressure. A lane holds at most [`Credit::window`] batches between a
/// spoke's actor and the learner's queue: the hub says after each turn the
/// newest (incarnation, seq) of the lane it published into the learner's
/// queue (which it cannot do while that queue is full), and the spoke sends a
/// batch only while fewer than the window are beyond it. Without it the
/// link's buffers (Zenoh's queues, the hub's subscriber, TCP) filled
/// behind a busy learner: a remote actor then ran on a policy a hundred
/// versions older than a local one, and the hub, whose reading of the link
/// stalled on the full lane, heard the host's statuses seconds late.
struct Credit {
    /// One subscriber per owned id, so that a lane's credit goes to its
    /// owner alone (a put to every spoke would wait on a stuck one).
    acks: BTreeMap<u32, zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>>,
    window: usize,
    /// Per actor id: the (incarnation, seq) of each batch sent that the hub
    /// has not said it took, oldest first.
    on_way: BTreeMap<u32, std::collections::VecDeque<(u32, u64)>>,
    /// A batch waiting for credit (its lane's window is full): nothing more
    /// is read from this host's actors until it goes.
    held: Option<(u32, (u32, u64), Vec<u8>)>,
}

impl Credit {
    /// Whether another batch of `actor` may go now.
    fn allows(&self, actor: u32) -> bool {
        self.on_way.get(&actor).map_or(0, |q| q.len()) < self.window
    }

    fn sent(&mut self, actor: u32, batch: (u32, u64)) {
        self.on_way.entry(actor).or_default().push_back(batch);
    }

    /// The hub took `actor`'s batch `taken`: it and every one sent before it
    /// are no longer on the way (an earlier one it never took was lost, and
    /// the learner counts it from the gap in the seqs).
    fn took(&mut self, actor: u32, taken: (u32, u64)) {
        if let Some(q) = self.on_way.get_mut(&actor) {
            while q.front().is_some_and(|&b| b <= taken) {
                q.pop_front();
            }
        }
    }

    /// Read the hub's credits; with `wait_for`, wait up to [`WAKE`] for that
    /// lane's next one first (its window is full).
    fn hear(&mut self, wait_for: Option<u32>) -> Result<()> {
        let mut heard = Vec::new();
        for (&actor, acks) in &self.acks {
            let mut wait = wait_for == Some(actor);
            loop {
                let next = if std::mem::take(&mut wait) { acks.recv_timeout(WAKE) } else { acks.try_recv() };
                let Some(s) = next.map_err(|e| anyhow!("receiving lane credit: {e}"))? else { break };
                if let Ok(taken) = decode_credit(&s.payload().to_bytes()) {
                    heard.push((actor, taken));
                }
            }
        }
        for (actor, taken) in heard {
            self.took(actor, taken);
        }
        Ok(())
    }

    /// A fresh link (the hub back): what was on the way has arrived or is lost.
    fn forgive(&mut self) {
        self.on_way.clear();
    }
}

fn encode_credit((incarnation, seq): (u32, u64)) -> Vec<u8> {
    [&incarnation.to_le_bytes()[..], &seq.to_le_bytes()[..]].concat()
}

fn decode_credit(bytes: &[u8]) -> Result<(u32, u64)> {
    anyhow::ensure!(bytes.len() == 12, "a lane credit of {} bytes, not 12", bytes.len());
    Ok((u32::from_le_bytes(bytes[..4].try_into()?), u64::from_le_bytes(bytes[4..].try_into()?)))
}

impl Out {
    /// Connect the local subscriber to the publishers that started since
    /// (an actor), whether or not this turn reads it. iceoryx2 counts a
    /// subscriber that has not connected a publisher's queue as absent, and
    /// a blocking send into that full queue gives up and drops the sample:
    /// with the reads held up (a lane's credit, the hub away) while the
    /// spoke's hold kept draining its own copies, a newly started actor ran
    /// on, and lost a hundred batches past the first queue's eight.
    fn connect_local(&self) -> Result<()> {
        match &self.local {
            Outgoing::Batches(s) => s.update_connections(),
            Outgoing::Policy(s) => s.update_connections(),
            Outgoing::Messages(s) => s.update_connections().map_err(iox),
        }
        .with_context(|| format!("connecting {} to new local publishers", self.stream.name()))
    }

    /// Forward what waits locally, at most [`TURN`] messages; repeat the
    /// newest first if a host joined since (control: or the stop is due again).
    fn pump(&mut self, shared: &Shared) -> Result<usize> {
        if let Some(credit) = &mut self.credit {
            credit.hear(None)?;
            if shared.forgive.swap(false, Ordering::SeqCst) {
                credit.forgive();
            }
            if let Some(&(actor, _, _)) = credit.held.as_ref() {
                if !credit.allows(actor) {
                    credit.hear(Some(actor))?;
                }
                if !credit.allows(actor) {
                    return Ok(0);
                }
                let (actor, batch, bytes) = credit.held.take().expect("held");
                self.lanes[&actor].put(bytes).wait().map_err(|e| anyhow!("sending transitions over Zenoh: {e}"))?;
                credit.sent(actor, batch);
            }
        }
        let repeats = shared.repeats_for(self.stream);
        if repeats != self.repeats_seen {
            self.repeats_seen = repeats;
            if let Some(bytes) = &self.newest {
                self.remote.put(bytes.clone()).wait().map_err(|e| anyhow!("repeating {} over Zenoh: {e}", self.stream.name()))?;
            }
        }
        let mut n = 0;
        while n < TURN {
            let mut policy_version = None;
            let (bytes, lane) = match &self.local {
                Outgoing::Batches(s) => match s.receive()? {
                    Some(m) => {
                        let h = *m.header();
                        let held = self.owned.as_ref().is_some_and(|o| o.get(&h.actor).is_some_and(|&i| h.incarnation >= i));
                        match self.lanes.get(&h.actor).filter(|_| held) {
                            Some(lane) => {
                                let bytes = h.record(m.payload());
                                if let Some(credit) = &mut self.credit {
                                    let batch = (h.incarnation, h.seq);
                                    if !credit.allows(h.actor) {
                                        credit.held = Some((h.actor, batch, bytes));
                                        return Ok(n);
                                    }
                                    credit.sent(h.actor, batch);
                                }
                                (Some(bytes), Some(lane))
                            }
                            None => {
                                if shared.unowned.fetch_add(1, Ordering::Relaxed) == 0 {
                                    tracing::error!(actor = h.actor, incarnation = h.incarnation, "a transition batch of an actor id this host does not hold: not carried (this and every further one counted in the bridge status)");
                                }
                                n += 1;
                                continue;
                            }
                        }
                    }
                    None => (None, None),
                },
                Outgoing::Policy(s) => (
                    s.receive()?.map(|m| {
                        policy_version = Some(m.header().version);
                        m.header().record(m.payload())
                    }),
                    None,
                ),
                Outgoing::Messages(s) => (s.receive().map_err(iox)?.map(|m| m.payload().to_vec()), None),
            };
            let Some(bytes) = bytes else { return Ok(n) };
            if self.stream.newest_matters() {
                self.newest = Some(bytes.clone());
            }
            if says_stop(self.stream, &bytes) {
                shared.stop.store(true, Ordering::SeqCst);
            }
            lane.unwrap_or(&self.remote).put(bytes).wait().map_err(|e| anyhow!("sending {} over Zenoh: {e}", self.stream.name()))?;
            if let Some(v) = policy_version {
                *shared.newest_policy.lock().expect("not poisoned") = Some((v, Instant::now()));
            }
            n += 1;
        }
        Ok(n)
    }
}

impl In {
    /// Publish locally what arrived, at most [`TURN`] messages.
    fn pump(&mut self, shared: &Shared) -> Result<usize> {
        // A process that subscribed since gets the service's history (the
        // newest policy and control) only when its publisher connects to it.
        let connected = match &self.local {
            Incoming::Batches(p) => p.update_connections(),
            Incoming::Policy(p) => p.update_connections(),
            Incoming::Messages(p) => p.update_connections().map_err(iox),
        };
        connected.with_context(|| format!("connecting {} to new local subscribers", self.stream.name()))?;
        let mut n = 0;
        while n < TURN {
            // The first waits a moment (this thread's only wait, so that a
            // message is passed on as it arrives); the rest are taken as they are.
            let next = if n == 0 { self.remote.recv_timeout(WAKE) } else { self.remote.try_recv() };
            let Some(sample) = next.map_err(|e| anyhow!("receiving {} from Zenoh: {e}", self.stream.name()))? else { break };
            let bytes = sample.payload().to_bytes();
            let what = || format!("a {} message from another host", self.stream.name());
            if says_stop(self.stream, &bytes) {
                shared.stop.store(true, Ordering::SeqCst);
            }
            let sent = match &self.local {
                Incoming::Batches(p) => send_record(p, &bytes).inspect(|h: &cdp_shared::wire::BatchHeader| {
                    if let Some(c) = &mut self.credit {
                        c.newest = Some((h.incarnation, h.seq));
                        c.since += 1;
                    }
                }).map(|_| ()),
                Incoming::Policy(p) => send_record(p, &bytes).map(|_| ()),
                Incoming::Messages(p) => cdp_shared::ipc::send_bytes(p, &bytes).map_err(Into::into).map_err(Carry::Local),
            };
            match sent {
                Ok(()) => {}
                // One bad record from another host stops nothing else: counted, skipped.
                Err(Carry::Malformed(e)) => {
                    if shared.malformed.fetch_add(1, Ordering::Relaxed) == 0 {
                        tracing::error!("{}: {e:#} (skipped; this and every further one counted in the bridge status)", what());
                    }
                }
                Err(Carry::Local(e)) => return Err(e.context(what())),
            }
            n += 1;
        }
        if let Some(c) = self.credit.as_mut().filter(|c| c.since >= c.every) {
            if let Some(taken) = c.newest.take() {
                c.publisher.put(encode_credit(taken)).wait().map_err(|e| anyhow!("sending lane credit over Zenoh: {e}"))?;
                c.since = 0;
            }
        }
        Ok(n)
    }
}

/// Batches a remote actor's lane may hold beyond the learner's queue: half
/// that queue (`runtime.queue_batches`, at least 2). An actor held up by a
/// busy learner runs as far ahead of it as its queue lets it, so a remote
/// one runs at most 1.5 times as far as a local one (its queue and the
/// window), and a link of a few milliseconds' round trip still carries a
/// thousand batches a second per lane.
fn lane_window(qos: &Qos) -> usize {
    (qos.queue_batches / 2).max(2)
}

/// The exit status of a spoke's bridge whose hub stayed away longer than
/// `network.host_timeout`: `cdp join` then stops this host's processes.
pub const HUB_GONE: i32 = 3;

/// Publish a header record and its `[f32]` payload (`wire::LogRecord`) locally.
fn send_record<H: LogRecord + cdp_shared::ipc::BulkHeader>(publisher: &cdp_shared::ipc::BulkOut<H>, bytes: &[u8]) -> std::result::Result<H, Carry> {
    let (h, words) = H::split_record(bytes).map_err(|e| Carry::Malformed(e.into()))?;
    publisher.send(h, &words).map(|_| h).map_err(Carry::Local)
}

/// Why a message that arrived was not published here.
enum Carry {
    /// It does not decode (another host sent something broken).
    Malformed(anyhow::Error),
    /// This host's service failed.
    Local(anyhow::Error),
}

/// The longest a stream thread sleeps with nothing to do: its wait for a
/// message from Zenoh, or its poll of a local end at most this far apart.
const WAKE: Duration = Duration::from_millis(2);

/// Messages one stream moves per loop turn at most, so that a stream in
/// flood (transitions) never starves the others (queries, control).
const TURN: usize = 64;

/// How long a bridge keeps carrying after the learner's stop.
const LINGER: Duration = Duration::from_secs(2);

/// How often the hub repeats the newest control (the stop) while it lingers:
/// a link redialled after a partition has been seen to lose the one put of
/// the stop, and a spoke that misses it waits `network.host_timeout` and
/// fails; a repeated stop is harmless.
const STOP_REPEAT: Duration = Duration::from_millis(200);

/// A remote actor whose status shows an older policy than one the hub put
/// this long ago (two status periods and then some) missed it: the hub sends
/// the newest again, at most once per this long.
pub(crate) const POLICY_STALE: Duration = Duration::from_secs(3);

/// What the stream threads and the main loop share.
#[derive(Default)]
struct Shared {
    /// Hosts joined so far: a change makes policy and control repeat their newest.
    joins: AtomicU64,
    /// Policy repeats asked for by the hub's main loop (a remote actor on an
    /// older policy than the newest, long after it went out).
    policy_repeats: AtomicU64,
    /// The hub: the newest policy's version and when it was put.
    newest_policy: Mutex<Option<(u64, Instant)>>,
    /// Stop repeats due so far (the hub, lingering): a change makes control alone repeat.
    stop_repeats: AtomicU64,
    /// The learner's stop passed (on control).
    stop: AtomicBool,
    /// A spoke: a session carries this host's transitions now (its hold,
    /// `hold_transitions`, may let them go); shared across its sessions.
    carrying: Arc<AtomicBool>,
    /// A spoke: the hub came back on this session, so the lanes' credit
    /// starts afresh (`Credit::forgive`).
    forgive: AtomicBool,
    /// The main loop is ending: threads leave.
    done: AtomicBool,
    /// A spoke: the hub's link is down. What leaves this host waits in the
    /// local queues meanwhile (actors block) instead of being sent into the void.
    hub_away: AtomicBool,
    /// Messages carried, per stream (in `Stream::ALL` order).
    moved: [AtomicU64; 7],
    /// Transition batches not carried: their actor id is not this host's.
    unowned: AtomicU64,
    /// Messages from other hosts that did not decode, skipped.
    malformed: AtomicU64,
    /// The first error of a thread after start-up.
    failure: Mutex<Option<anyhow::Error>>,
}

impl Shared {
    /// What makes `stream` repeat its newest: joins, and for control the stop repeats too
    /// (both only grow, so their sum changes whenever either does).
    fn repeats_for(&self, stream: Stream) -> u64 {
        let joins = self.joins.load(Ordering::SeqCst);
        match stream {
            Stream::Control => joins + self.stop_repeats.load(Ordering::SeqCst),
            Stream::Policy => joins + self.policy_repeats.load(Ordering::SeqCst),
            _ => joins,
        }
    }

    /// Whether a remote actor that reports running policy `version` at `now`
    /// lacks a newest policy that went out [`POLICY_STALE`] ago or more, and
    /// no repeat went out in that time either: then one is asked for.
    fn ask_policy_repeat(&self, version: u64, now: Instant, last_ask: &mut Option<Instant>) -> bool {
        let newest = *self.newest_policy.lock().expect("not poisoned");
        let stale = newest.is_some_and(|(v, at)| version < v && now.saturating_duration_since(at) >= POLICY_STALE);
        let quiet = last_ask.is_none_or(|t| now.saturating_duration_since(t) >= POLICY_STALE);
        if stale && quiet {
            *last_ask = Some(now);
            self.policy_repeats.fetch_add(1, Ordering::SeqCst);
        }
        stale && quiet
    }

    fn fail(&self, e: anyhow::Error) {
        self.failure.lock().expect("not poisoned").get_or_insert(e);
    }

    fn traffic(&self) -> String {
        Stream::ALL.iter().zip(&self.moved).map(|(s, n)| format!("{} {}", s.name(), n.load(Ordering::Relaxed))).collect::<Vec<_>>().join(", ")
    }
}

impl Out {
    /// A stream that leaves this host: its local subscriber and its Zenoh
    /// publisher under `key` (a spoke's transitions: a lane per owned actor
    /// id, with its credit under block backpressure).
    #[allow(clippy::too_many_arguments)]
    fn open(
        stream: Stream,
        key: &str,
        keys: &Keys,
        qos: Qos,
        session: &zenoh::Session,
        owned: Option<Arc<BTreeMap<u32, u32>>>,
        ipc: &RunIpc,
        node: &cdp_shared::ipc::Node<cdp_shared::ipc::Service>,
    ) -> Result<Self> {
    let local = match stream {
        Stream::Transitions => Outgoing::Batches(ipc.batch_subscriber(node, &qos, None)?),
        Stream::Policy => Outgoing::Policy(ipc.policy_subscriber(node, &qos)?),
        s => Outgoing::Messages(ipc.messages(node, s, &qos)?.subscriber_builder().create().map_err(iox)?),
    };
    let congestion = match stream {
        Stream::Transitions if qos.backpressure == cdp_shared::ipc::Backpressure::DropOldest => CongestionControl::Drop,
        // One stuck spoke must not hold every spoke's policy back; a dropped one is sent again.
        Stream::Policy => CongestionControl::Drop,
        _ => CongestionControl::Block,
    };
    // The small streams go ahead of the bulk ones on a shared link: a
    // status, a label or a stop never waits behind a queue full of
    // transitions held up by backpressure (seconds, measured).
    let priority = match stream {
        Stream::Transitions => Priority::DataLow,
        Stream::Policy => Priority::Data,
        _ => Priority::DataHigh,
    };
    let publisher = |key: String| {
        session.declare_publisher(key.clone()).congestion_control(congestion).priority(priority).wait().map_err(|e| anyhow!("declaring the Zenoh publisher {key}: {e}"))
    };
    let remote = publisher(key.to_string())?;
    let (owned, lanes) = match (stream, owned) {
        (Stream::Transitions, Some(owned)) => {
            let lanes = owned.keys().map(|&a| Ok((a, publisher(keys.lane(a))?))).collect::<Result<BTreeMap<_, _>>>()?;
            (Some(owned), lanes)
        }
        _ => (None, BTreeMap::new()),
    };
    let credit = match (&owned, qos.backpressure) {
        (Some(owned), cdp_shared::ipc::Backpressure::Block) => Some(Credit {
            acks: owned
                .keys()
                .map(|&a| Ok((a, session.declare_subscriber(keys.credit(a)).with(FifoChannel::new(256)).wait().map_err(|e| anyhow!("declaring the Zenoh subscriber {}: {e}", keys.credit(a)))?)))
                .collect::<Result<_>>()?,
            window: lane_window(&qos),
            on_way: BTreeMap::new(),
            held: None,
        }),
        _ => None,
    };
        Ok(Self { stream, local, owned, remote, lanes, credit, newest: None, repeats_seen: 0 })
    }
}

impl In {
    /// A stream that arrives on this host: its Zenoh subscriber under `key`
    /// and its local publisher (the hub's lane of actor `lane`: with its
    /// credit under block backpressure).
    #[allow(clippy::too_many_arguments)]
    fn open(
        stream: Stream,
        lane: Option<u32>,
        key: &str,
        keys: &Keys,
        qos: Qos,
        session: &zenoh::Session,
        ipc: &RunIpc,
        node: &cdp_shared::ipc::Node<cdp_shared::ipc::Service>,
    ) -> Result<Self> {
    let local = match stream {
        Stream::Transitions => Incoming::Batches(ipc.batch_publisher(&ipc.transitions(node, &qos)?, &qos)?),
        Stream::Policy => Incoming::Policy(ipc.policy_publisher(&ipc.policy(node, &qos)?, &qos)?),
        s => Incoming::Messages(ipc.message_publisher(&ipc.messages(node, s, &qos)?)?),
    };
    let remote = session.declare_subscriber(key.to_string()).with(FifoChannel::new(256)).wait().map_err(|e| anyhow!("declaring the Zenoh subscriber {key}: {e}"))?;
    // The hub's lane under block backpressure says what it took (`Credit`).
    let credit = match (lane, qos.backpressure) {
        (Some(actor), cdp_shared::ipc::Backpressure::Block) => {
            let key = keys.credit(actor);
            let publisher = session.declare_publisher(key.clone()).congestion_control(CongestionControl::Block).priority(Priority::DataHigh).wait().map_err(|e| anyhow!("declaring the Zenoh publisher {key}: {e}"))?;
            Some(HubCredit { publisher, newest: None, since: 0, every: (lane_window(&qos) / 4).max(1) })
        }
        _ => None,
    };
        Ok(Self { stream, remote, local, credit })
    }
}

/// One stream's thread (the hub's transitions: one remote actor id's lane):
/// open its local end and its Zenoh end, say ready, then carry messages
/// until the main loop ends.
#[allow(clippy::too_many_arguments)]
fn carry(
    stream: Stream,
    lane: Option<u32>,
    side: Side,
    keys: &Keys,
    qos: Qos,
    session: &zenoh::Session,
    shared: &Shared,
    owned: Option<Arc<BTreeMap<u32, u32>>>,
    ready: &std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    let ipc = RunIpc::new(&keys.run)?;
    let node = match lane {
        Some(actor) => ipc.node(&format!("bridge-{}-{}-{actor}", side.name(), stream.name()))?,
        None => ipc.node(&format!("bridge-{}-{}", side.name(), stream.name()))?,
    };
    let key = lane.map_or_else(|| keys.stream(stream), |actor| keys.lane(actor));
    let index = Stream::ALL.iter().position(|s| *s == stream).expect("a stream of ALL");
    let leaves = stream.from_hub() == (side == Side::Hub);
    let mut pump: Box<dyn FnMut() -> Result<usize>> = if leaves {
        let mut out = Out::open(stream, &key, keys, qos, session, owned, &ipc, &node)?;
        let holds = stream == Stream::Transitions && side == Side::Spoke;
        Box::new(move || {
            out.connect_local()?;
            let away = shared.hub_away.load(Ordering::SeqCst);
            if holds {
                shared.carrying.store(!away && !shared.done.load(Ordering::SeqCst), Ordering::SeqCst);
            }
            if away {
                Ok(0)
            } else {
                out.pump(shared)
            }
        })
    } else {
        let mut into = In::open(stream, lane, &key, keys, qos, session, &ipc, &node)?;
        Box::new(move || into.pump(shared))
    };
    let _ = ready.send(Ok(()));
    let mut idle = cdp_shared::runtime::IdleBackoff::new(WAKE);
    while !shared.done.load(Ordering::SeqCst) {
        let n = pump()?;
        shared.moved[index].fetch_add(n as u64, Ordering::Relaxed);
        // What arrives from Zenoh wakes its thread (`In::pump`); local ends are polled.
        if leaves {
            idle.turn(n > 0);
        }
    }
    Ok(())
}

/// What `cdp bridge` was asked.
#[derive(Debug, Clone)]
pub struct BridgeArgs {
    pub config: PathBuf,
    pub run_id: String,
    pub side: Side,
    /// This host's name in the other hosts' logs.
    pub host: String,
    /// The protocol version it speaks: PROTOCOL_VERSION, except where a test
    /// plays a peer of another version.
    pub protocol: u32,
    /// A spoke: the actor ids its host runs, claimed from the hub before any starts.
    pub actors: Vec<u32>,
    /// A spoke: where to write the incarnation granted to each (JSON, for `cdp join`).
    pub grants: Option<PathBuf>,
    /// The hub, started again after its bridge failed: the earlier bridge's
    /// book of owners is lost, so each remote actor id is taken over unless
    /// its owner's token is heard within host_timeout + 15 s.
    pub restarted: bool,
    /// A spoke: its host runs the run's labeler.
    pub labeler: bool,
}

/// This machine's host name and the launcher's pid (for the logs of the
/// other hosts; two joins on one machine stay apart).
pub fn host_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).ok().filter(|h| !h.is_empty()).unwrap_or_else(|| "host".into());
    format!("{host}-{}", std::process::id())
}

/// Bridge the run's streams until stopped (SIGTERM / Ctrl-C).
pub fn serve(args: BridgeArgs) -> Result<()> {
    cdp_shared::runtime::install_stop_signals();
    // A peer that dies mid-write must cost this process a link, not its life:
    // cdp's binaries restore SIGPIPE's default (for `| head`), and a TLS link
    // to a killed spoke was seen to raise it and end the hub's bridge (with
    // its book of owners). Ignored, the write fails with EPIPE and Zenoh
    // closes that link.
    // SAFETY: setting one signal's disposition; no handler runs.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_IGN);
    }
    let text = std::fs::read_to_string(&args.config).with_context(|| format!("reading the run configuration {}", args.config.display()))?;
    let settings = ProcessSettings::from_toml(&text, &args.config.display().to_string())?;
    let net = &settings.network;
    if !net.enabled() {
        bail!("{} has no [network] hub: this run stays on one host and needs no bridge", args.config.display());
    }
    // `+` marks the session in a token's name (`session_host_name`).
    if args.host.is_empty() || args.host.contains(['/', '*', '$', '#', '?', '+']) {
        bail!("host name {:?} must be non-empty, without / * $ # ? +", args.host);
    }
    let password = net.password()?;
    // Started alone, the bridge may be the run's last process on this machine: then nothing else removes the run's files.
    let _files = crate::procs::run_files_guard_if_alone(&args.run_id);
    let beats = Arc::new(Beats::new());
    // The hub's book of actor owners outlives its sessions.
    let grace = Duration::from_secs_f64(net.host_timeout + crate::owners::TAKEOVER_SLACK_S);
    let book = if args.restarted {
        crate::owners::OwnerBook::after_restart(&args.host, grace, &net.remote_actors.iter().map(|&a| a as u32).collect::<Vec<_>>(), Instant::now())
    } else {
        crate::owners::OwnerBook::new(&args.host, grace)
    };
    let book = Arc::new(Mutex::new(book));
    let carrying = Arc::new(AtomicBool::new(false));
    if args.side == Side::Spoke && !args.actors.is_empty() && settings.runtime.backpressure == cdp_shared::ipc::Backpressure::Block {
        hold_transitions(&args.run_id, run_qos(&settings)?, carrying.clone())?;
    }
    let mut redials = 0;
    loop {
        match bridge_session(&args, &settings, &text, password.as_deref(), &beats, &book, &carrying, redials) {
            Ok(SessionEnd::Stopped) => return Ok(()),
            Ok(SessionEnd::Redial) => redials += 1,
            Err(e) if e.is::<OwnedElsewhere>() => {
                tracing::error!("{e:#}");
                std::process::exit(OWNED_ELSEWHERE);
            }
            Err(e) => return Err(e),
        }
    }
}

/// The sizes of the run's local services.
fn run_qos(settings: &ProcessSettings) -> Result<Qos> {
    let spec = settings.env.spec().context("the run's env shapes")?;
    let words = BatchLayout::for_run(&settings.runtime, &spec).words();
    Ok(settings.runtime.qos(words, 1 << 16))
}

/// A spoke's hold on its actors' transitions across its sessions: a
/// subscriber of its own, emptied (the copies dropped) while a session
/// carries them (`Shared::carrying`) and left to fill while none does (a
/// redial), so that the actors block, as they do under a busy learner,
/// instead of running into a service nobody reads and losing what they make.
fn hold_transitions(run_id: &str, qos: Qos, carrying: Arc<AtomicBool>) -> Result<()> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
    let run_id = run_id.to_string();
    std::thread::Builder::new()
        .name("bridge-hold".into())
        .spawn(move || {
            let open = || -> Result<_> {
                let ipc = RunIpc::new(&run_id)?;
                let node = ipc.node("bridge-spoke-hold")?;
                let subscriber = ipc.batch_subscriber(&node, &qos, None)?;
                Ok((node, subscriber))
            };
            let (_node, subscriber) = match open() {
                Ok(ends) => ends,
                Err(e) => {
                    let _ = ready_tx.send(Err(e.context("opening the hold on this host's transitions")));
                    return;
                }
            };
            let _ = ready_tx.send(Ok(()));
            let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(2));
            loop {
                // Connected to every actor's queue also while it is not read,
                // so that a full queue holds its actor up (`Out::connect_local`).
                if let Err(e) = subscriber.update_connections() {
                    tracing::warn!("the hold on this host's transitions: {e:#}");
                }
                let mut n = 0;
                while carrying.load(Ordering::SeqCst) {
                    match subscriber.receive() {
                        Ok(Some(_)) => n += 1,
                        _ => break,
                    }
                }
                idle.turn(n > 0);
            }
        })
        .context("starting the bridge's hold on this host's transitions")?;
    ready_rx.recv().context("the bridge's hold on this host's transitions ended while starting")?
}

/// How often the hub says it is there (on `beat`, outside the streams).
const BEAT: Duration = Duration::from_millis(250);

/// A spoke that still sees the hub's liveliness token but has had no beat for
/// this long redials with a fresh Zenoh session. A link redialled right after
/// a partition can come back carrying the spoke's traffic up but nothing down
/// (Zenoh's session close is not atomic: eclipse-zenoh/zenoh#1886); the
/// spoke's actors would then run on a stale policy and never hear the stop.
/// A fresh session is a new Zenoh peer, which that race cannot touch.
const BEAT_STALE: Duration = Duration::from_secs(3);

/// The hub's beats as a spoke hears them, kept across its sessions.
struct Beats {
    start: Instant,
    /// Milliseconds from `start` to the newest beat; 0 before the first
    /// (a hub that does not beat is never redialled for it).
    newest_ms: AtomicU64,
}

impl Beats {
    fn new() -> Self {
        Self { start: Instant::now(), newest_ms: AtomicU64::new(0) }
    }

    fn heard(&self) {
        self.newest_ms.store((self.start.elapsed().as_millis() as u64).max(1), Ordering::SeqCst);
    }

    /// When the newest beat came, `None` before the first.
    fn newest(&self) -> Option<Instant> {
        let ms = self.newest_ms.load(Ordering::SeqCst);
        (ms > 0).then(|| self.start + Duration::from_millis(ms))
    }
}

/// The name a bridge's session goes by in its liveliness tokens: the host,
/// this bridge process (`cdp join` restarts one that failed) and, for a
/// redialled session, its count. Each session has a name of its own, so that
/// an old session's token, which the other hosts may see expire after the
/// new one's appeared, is not taken for the new session leaving.
fn session_host_name(host: &str, pid: u32, redials: u32) -> String {
    if redials == 0 { format!("{host}+{pid}") } else { format!("{host}+{pid}+r{redials}") }
}

/// Whether a token's name is one of this bridge process's sessions.
fn is_this_bridge(name: &str, host: &str, pid: u32) -> bool {
    name.strip_prefix(&session_host_name(host, pid, 0)).is_some_and(|rest| rest.is_empty() || rest.starts_with("+r"))
}

/// How one Zenoh session of a bridge ended.
enum SessionEnd {
    /// Stopped (signal) or the run is over.
    Stopped,
    /// A spoke's link carried nothing from the hub: open a fresh session.
    Redial,
}

/// One Zenoh session of a bridge: open it, check the hub (a spoke), start a
/// thread per stream, then watch the hosts until the run ends, a stop signal
/// comes, or (a spoke) the link goes quiet and must be redialled.
/// `redials`: the sessions this bridge opened before this one.
fn bridge_session(
    args: &BridgeArgs,
    settings: &ProcessSettings,
    text: &str,
    password: Option<&str>,
    beats: &Arc<Beats>,
    book: &Arc<Mutex<crate::owners::OwnerBook>>,
    carrying: &Arc<AtomicBool>,
    redials: u32,
) -> Result<SessionEnd> {
    let net = &settings.network;
    let redial = redials > 0;
    let me = session_host_name(&args.host, std::process::id(), redials);
    let dictionary = std::env::temp_dir().join(format!("cdp-bridge-{}", std::process::id())).join("users");
    let session = open_session(net, args.side, password, &dictionary);
    let _ = std::fs::remove_dir_all(dictionary.parent().expect("a file in a folder"));
    let session = session?;
    let keys = Keys::new(&args.run_id, args.protocol);
    // This host knocks first: a hub of another run or version names it in its log.
    let _knock = session
        .liveliness()
        .declare_token(keys.token("knock", args.side, &me))
        .wait()
        .map_err(|e| anyhow!("declaring this host's liveliness token: {e}"))?;
    let beat = match args.side {
        // Its own priority queue, ahead of the streams: a link busy with policies still carries it.
        Side::Hub => Beat::Send(
            session
                .declare_publisher(keys.beat())
                .congestion_control(CongestionControl::Drop)
                .priority(Priority::InteractiveHigh)
                .express(true)
                .wait()
                .map_err(|e| anyhow!("declaring the Zenoh publisher {}: {e}", keys.beat()))?,
        ),
        Side::Spoke => {
            let beats = beats.clone();
            let subscriber = session.declare_subscriber(keys.beat()).callback(move |_| beats.heard()).wait();
            Beat::Hear { _subscriber: subscriber.map_err(|e| anyhow!("declaring the Zenoh subscriber {}: {e}", keys.beat()))? }
        }
    };
    if args.side == Side::Spoke {
        // A redial waits for the hub as long as the first dial would from the last beat.
        let since = if redial { beats.newest().unwrap_or_else(Instant::now) } else { Instant::now() };
        if let Err(e) = check_hub_config(&session, &keys, text, net, since) {
            if redial && e.is::<HubSilent>() {
                tracing::error!(hub = %net.hub, "{e:#}");
                std::process::exit(HUB_GONE);
            }
            return Err(e);
        }
    }
    // A spoke's actor ids, each granted by the hub before anything of it leaves this host.
    let owned = match args.side {
        Side::Spoke if !args.actors.is_empty() => {
            let since = if redial { beats.newest().unwrap_or_else(Instant::now) } else { Instant::now() };
            let patience = Duration::from_secs_f64(net.host_timeout);
            let grants = match claim_actors(&session, &keys, &args.host, &args.actors, &net.hub, patience, since) {
                Err(e) if redial && e.is::<HubSilent>() => {
                    tracing::error!(hub = %net.hub, "{e:#}");
                    std::process::exit(HUB_GONE);
                }
                grants => grants?,
            };
            if let (Some(path), false) = (&args.grants, redial) {
                let text = serde_json::to_string(&grants)?;
                std::fs::write(path, text).with_context(|| format!("writing the granted incarnations to {}", path.display()))?;
            }
            Some(Arc::new(grants))
        }
        _ => None,
    };
    let _owner_tokens = match &owned {
        Some(grants) => grants
            .iter()
            .map(|(&a, &i)| {
                let key = keys.owner(a, i, &me);
                session.liveliness().declare_token(key.clone()).wait().map_err(|e| anyhow!("declaring the owner token {key}: {e}"))
            })
            .collect::<Result<Vec<_>>>()?,
        None => Vec::new(),
    };

    // One thread per stream, so that a publisher blocked by backpressure
    // (transitions) never holds up another stream (control, queries). Each
    // opens its own local end first, with the run's sizes and protocol attribute.
    let shared = Arc::new(Shared { carrying: carrying.clone(), ..Default::default() });
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
    let qos = run_qos(settings)?;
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
        let (session, shared, ready, keys, side, owned) = (session.clone(), shared.clone(), ready_tx.clone(), keys.clone(), args.side, owned.clone());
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
    // Every local end is open: the node that tells `cdp join` the bridge is up.
    let ipc = RunIpc::new(&args.run_id)?;
    let _node = ipc.node(&format!("bridge-{}", args.side.name()))?;
    let _token = session
        .liveliness()
        .declare_token(keys.token("host", args.side, &me))
        .wait()
        .map_err(|e| anyhow!("declaring this host's liveliness token: {e}"))?;

    // The hub answers with its configuration; a spoke compares it with its own.
    let _config_queryable = match args.side {
        Side::Hub => {
            let text = text.to_string();
            let key = keys.config();
            Some(
                session
                    .declare_queryable(key.clone())
                    .callback(move |q| {
                        let _ = q.reply(q.key_expr().clone(), text.clone()).wait();
                    })
                    .wait()
                    .map_err(|e| anyhow!("declaring the Zenoh queryable {key}: {e}"))?,
            )
        }
        Side::Spoke => None,
    };
    // The hub grants actor ids (`owners.rs`) and watches their owners' tokens.
    let (_claim_queryable, owner_tokens) = match args.side {
        Side::Hub => {
            let key = keys.claim();
            let claims = book.clone();
            let queryable = session
                .declare_queryable(key.clone())
                .callback(move |q| {
                    let answer = match q.payload().map(|p| serde_json::from_slice::<crate::owners::ClaimRequest>(&p.to_bytes())) {
                        Some(Ok(request)) => {
                            let mut book = claims.lock().expect("not poisoned");
                            let now = Instant::now();
                            let answers: Vec<(u32, crate::owners::Claim)> = request.actors.iter().map(|&a| (a, book.claim(a, &request.host, now))).collect();
                            tracing::info!(host = %request.host, ?answers, "actor claim");
                            serde_json::to_string(&answers).unwrap_or_default()
                        }
                        _ => String::new(),
                    };
                    let _ = q.reply(q.key_expr().clone(), answer).wait();
                })
                .wait()
                .map_err(|e| anyhow!("declaring the Zenoh queryable {key}: {e}"))?;
            let tokens = session
                .liveliness()
                .declare_subscriber(keys.owners())
                .history(true)
                .with(FifoChannel::new(256))
                .wait()
                .map_err(|e| anyhow!("watching the actor owners' liveliness: {e}"))?;
            (Some(queryable), Some(tokens))
        }
        Side::Spoke => (None, None),
    };
    // Its view of the owners, on this host's status stream (the launcher takes
    // over what the hub was granted; the recorder logs it); the hub also reads
    // the actors' statuses there, for the incarnations their restarts reached.
    let qos_small = settings.runtime.qos(0, 0);
    let status_out = ipc.publisher::<cdp_shared::wire::Status>(&_node, &qos_small)?;
    let status_in = if args.side == Side::Hub { Some(ipc.subscribe::<cdp_shared::wire::Status>(&_node, &qos_small)?) } else { None };
    let mut last_status = Instant::now() - Duration::from_secs(10);
    // The hub: the ids whose actors may run elsewhere, and its last policy repeat for them.
    let remote_ids = &net.remote_actors;
    let mut last_policy_ask = None;
    let hosts = session
        .liveliness()
        .declare_subscriber(Keys::any_token())
        .history(true)
        .with(FifoChannel::new(256))
        .wait()
        .map_err(|e| anyhow!("watching the hosts' liveliness: {e}"))?;
    tracing::info!(run = %args.run_id, side = args.side.name(), host = %me, endpoint = %if args.side == Side::Hub { net.listen_endpoint() } else { &net.hub }, redial, "bridge up");

    let opened = Instant::now();
    let mut joined: BTreeMap<String, Instant> = BTreeMap::new();
    let mut stop_seen: Option<Instant> = None;
    // The hub: the spokes that may not have heard the stop yet (`farewell.rs`).
    // A spoke: its token saying it heard the stop.
    let mut farewell = crate::farewell::Farewell::default();
    let mut _stopped_token = None;
    let mut last_waiting: Vec<String> = Vec::new();
    let mut last_repeat = Instant::now();
    let mut last_beat = Instant::now();
    // A spoke: since when the hub's token is gone; whether this session sees it.
    let mut hub_away: Option<Instant> = None;
    let mut hub_here = false;
    let mut last_report = Instant::now();
    let result = loop {
        if last_report.elapsed() > Duration::from_secs(10) {
            tracing::info!(hosts = joined.len(), traffic = %shared.traffic(), "bridge traffic (messages carried)");
            last_report = Instant::now();
        }
        if stop_requested() {
            break Ok(SessionEnd::Stopped);
        }
        if let Some(e) = shared.failure.lock().expect("not poisoned").take() {
            // A stream thread gave up (a local service failed, a send over a
            // dead link): the session ends and a fresh one takes over.
            tracing::warn!("a stream thread failed: {e:#}; redialling with a fresh session");
            break Ok(SessionEnd::Redial);
        }
        // The run is over: carry the last statuses for a moment, then end;
        // the hub not before every spoke that may come back heard the stop.
        if let Some(t) = stop_seen.filter(|t| t.elapsed() > LINGER) {
            let patience = Duration::from_secs_f64(net.host_timeout);
            let waiting = if args.side == Side::Hub { farewell.waiting_for(Instant::now(), patience) } else { Vec::new() };
            if waiting.is_empty() {
                break Ok(SessionEnd::Stopped);
            }
            if t.elapsed() > patience {
                tracing::warn!(?waiting, "the run is over, but these hosts did not hear the stop within network.host_timeout; ending anyway (they give up by themselves)");
                break Ok(SessionEnd::Stopped);
            }
            if waiting != last_waiting {
                tracing::info!(?waiting, "the run is over; repeating the stop until these hosts hear it (at most network.host_timeout)");
                last_waiting = waiting;
            }
        }
        if stop_seen.is_none() && shared.stop.load(Ordering::SeqCst) {
            stop_seen = Some(Instant::now());
            if args.side == Side::Spoke {
                // The hub waits for this before it ends (`farewell.rs`).
                let token = session.liveliness().declare_token(keys.token("stopped", args.side, &me)).wait();
                _stopped_token = Some(token.map_err(|e| anyhow!("declaring this host's stopped token: {e}"))?);
            }
        }
        if stop_seen.is_some() && args.side == Side::Hub && last_repeat.elapsed() > STOP_REPEAT {
            // The control thread repeats its newest message: the stop.
            shared.stop_repeats.fetch_add(1, Ordering::SeqCst);
            last_repeat = Instant::now();
        }
        if let Beat::Send(p) = &beat {
            if last_beat.elapsed() > BEAT {
                // Dropped under congestion, never blocking: a beat only says the link carries.
                let _ = p.put(Vec::<u8>::new()).wait();
                last_beat = Instant::now();
            }
        }
        let mut redial_now = false;
        while let Some(s) = hosts.try_recv().map_err(|e| anyhow!("host liveliness: {e}"))? {
            let key = s.key_expr().as_str().to_string();
            let Some((run, version, kind, side, name)) = parse_token(&key) else { continue };
            if run != args.run_id || version != format!("v{}", args.protocol) {
                if s.kind() == SampleKind::Put && kind == "knock" {
                    tracing::error!(
                        host = name,
                        "refused a {side} of run {run:?} protocol {version}: this bridge serves run {:?} protocol v{}; nothing of it crosses",
                        args.run_id,
                        args.protocol
                    );
                }
                continue;
            }
            // This process's own sessions, the old ones included, are not other hosts.
            if kind == "knock" || (side == args.side.name() && is_this_bridge(name, &args.host, std::process::id())) {
                continue;
            }
            if side == Side::Spoke.name() {
                match (kind, s.kind()) {
                    ("stopped", SampleKind::Put) => farewell.acknowledged(name),
                    ("host", up) => farewell.host(name, up == SampleKind::Put, Instant::now()),
                    _ => {}
                }
            }
            if kind != "host" {
                continue;
            }
            if side == Side::Hub.name() {
                if let (SampleKind::Put, Some(_), Some(grants)) = (s.kind(), hub_away, &owned) {
                    // Back after its link was down: this host may have been taken
                    // over meanwhile. Nothing leaves (hub_away still holds the
                    // threads) until the hub grants every id again, as it was.
                    // A link that came back carrying nothing down (no answer
                    // within BEAT_STALE) is redialled, and the fresh session claims.
                    let ids: Vec<u32> = grants.keys().copied().collect();
                    match claim_actors(&session, &keys, &args.host, &ids, &net.hub, BEAT_STALE, Instant::now()) {
                        Ok(again) if again == **grants => {}
                        Ok(again) => bail!(OwnedElsewhere(format!("the hub granted this host's actors as {again:?} after its link came back, not as {grants:?}"))),
                        Err(e) if e.is::<HubSilent>() => {
                            tracing::warn!("{e:#} after its link came back: redialling with a fresh session");
                            redial_now = true;
                            break;
                        }
                        Err(e) => return Err(e),
                    }
                }
                if s.kind() == SampleKind::Put && hub_away.is_some() {
                    // What was on the way while the link was down arrived or is lost.
                    shared.forgive.store(true, Ordering::SeqCst);
                }
                hub_away = (s.kind() == SampleKind::Delete).then(Instant::now);
                hub_here = s.kind() == SampleKind::Put;
                shared.hub_away.store(hub_away.is_some(), Ordering::SeqCst);
            }
            match s.kind() {
                SampleKind::Put => {
                    tracing::info!(host = name, side, "a host joined the run");
                    joined.insert(key, Instant::now());
                    // History does not cross hosts: the newcomer gets the newest policy and control now.
                    shared.joins.fetch_add(1, Ordering::SeqCst);
                }
                SampleKind::Delete => {
                    tracing::warn!(host = name, side, "a host left the run (or its link is down)");
                    joined.remove(&key);
                }
            }
        }
        if let Some(tokens) = &owner_tokens {
            let mut book = book.lock().expect("not poisoned");
            while let Some(s) = tokens.try_recv().map_err(|e| anyhow!("owner liveliness: {e}"))? {
                if let Some((actor, incarnation, host)) = parse_owner(s.key_expr().as_str()) {
                    book.token(actor, incarnation, host, s.kind() == SampleKind::Put, Instant::now());
                }
            }
        }
        if let Some(inbox) = &status_in {
            let mut book = book.lock().expect("not poisoned");
            while let Some(m) = inbox.next()? {
                match m {
                    Ok(cdp_shared::wire::Status::Actor(a)) => {
                        book.seen(a.actor, a.incarnation);
                        if remote_ids.contains(&(a.actor as usize)) && shared.ask_policy_repeat(a.policy_version, Instant::now(), &mut last_policy_ask) {
                            tracing::info!(actor = a.actor, version = a.policy_version, "a remote actor still runs an older policy than the newest: sending the newest again");
                        }
                    }
                    // Every incarnation whose batches the learner took: a restarted
                    // bridge, whose book is new, learns them here before any takeover.
                    Ok(cdp_shared::wire::Status::Learner(l)) => {
                        for i in &l.actor_intake {
                            book.seen(i.actor, i.incarnation);
                        }
                    }
                    _ => {}
                }
            }
        }
        if last_status.elapsed() > Duration::from_secs(1) {
            let owners = match (args.side, &owned) {
                (Side::Hub, _) => {
                    let mut book = book.lock().expect("not poisoned");
                    for (actor, incarnation) in book.take_over_due(Instant::now()) {
                        tracing::warn!(actor, incarnation, "a remote actor's owner has been away longer than network.host_timeout + 15 s: the hub runs it from now on");
                    }
                    book.owners()
                }
                (Side::Spoke, Some(grants)) => {
                    grants.iter().map(|(&actor, &incarnation)| cdp_shared::wire::ActorOwner { actor, incarnation, host: me.clone(), alive: true }).collect()
                }
                (Side::Spoke, None) => Vec::new(),
            };
            let status = cdp_shared::wire::BridgeStatus {
                side: args.side.name().into(),
                host: args.host.clone(),
                pid: std::process::id(),
                owners,
                redials,
                batches_unowned: shared.unowned.load(Ordering::Relaxed),
                malformed: shared.malformed.load(Ordering::Relaxed),
                policy_repeats: shared.policy_repeats.load(Ordering::Relaxed),
                labeler: args.labeler,
            };
            status_out.send(&cdp_shared::wire::Status::Bridge(status))?;
            last_status = Instant::now();
        }
        if let Some(t) = hub_away.filter(|t| t.elapsed().as_secs_f64() > net.host_timeout) {
            tracing::error!(hub = %net.hub, seconds = t.elapsed().as_secs_f64(), "the hub has been unreachable longer than network.host_timeout: giving up");
            std::process::exit(HUB_GONE);
        }
        if redial_now {
            break Ok(SessionEnd::Redial);
        }
        let quiet = beats.newest().map(|t| t.elapsed());
        if stop_seen.is_none() && hub_here && opened.elapsed() > BEAT_STALE && quiet.is_some_and(|q| q > BEAT_STALE) {
            tracing::warn!(hub = %net.hub, quiet_s = quiet.unwrap_or_default().as_secs_f64(), "the hub is seen but nothing of it arrives (a half-open link): redialling with a fresh session");
            break Ok(SessionEnd::Redial);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    shared.done.store(true, Ordering::SeqCst);
    // The hold keeps the actors' transitions until the next session carries them.
    shared.carrying.store(false, Ordering::SeqCst);
    if matches!(result, Ok(SessionEnd::Redial)) {
        // Closing the session fails the puts of any thread blocked on the dead link.
        drop((hosts, _config_queryable, _claim_queryable, owner_tokens, _owner_tokens, _token, status_out, status_in, _node, beat, _knock));
        // A close over a dead link can time out (eclipse-zenoh/zenoh#2675); the new session does not need it.
        if let Err(e) = session.close().wait() {
            tracing::warn!(error = %e, "closing the Zenoh session to redial");
        }
    }
    // A thread blocked on a peer that is gone would hold the exit: give them a moment, then leave without them.
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline && !threads.iter().all(|t| t.is_finished()) {
        std::thread::sleep(Duration::from_millis(20));
    }
    // Once its threads are gone (none can say "carrying" again).
    shared.carrying.store(false, Ordering::SeqCst);
    tracing::info!(traffic = %shared.traffic(), hosts = joined.len(), "bridge stopped");
    if threads.iter().all(|t| t.is_finished()) {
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

/// The beat's end in this host: the hub sends, a spoke hears.
enum Beat {
    Send(zenoh::pubsub::Publisher<'static>),
    /// Held for its callback, which notes each beat.
    Hear { _subscriber: zenoh::pubsub::Subscriber<()> },
}

/// An error kind a caller tells apart (`anyhow::Error::is`), carrying its message.
macro_rules! error_kind {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug)]
        struct $name(String);

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl std::error::Error for $name {}
    };
}

error_kind!(
    /// No hub answered within the time allowed.
    HubSilent
);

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

/// Claim `actors` for this host (`host`: `cdp join`'s name, the same across
/// its bridge's restarts and redials) from the hub, waiting while an id's last owner may still be
/// running it; the incarnation granted to each. A refusal (another host runs
/// an id) is an [`OwnedElsewhere`] error naming it; a hub silent for
/// `patience` after `since` is a [`HubSilent`] one.
fn claim_actors(session: &zenoh::Session, keys: &Keys, host: &str, actors: &[u32], hub: &str, patience: Duration, since: Instant) -> Result<BTreeMap<u32, u32>> {
    use crate::owners::{Claim, ClaimRequest};
    let mut granted = BTreeMap::new();
    let mut waiting: Vec<u32> = actors.to_vec();
    let mut heard = since;
    let mut said_wait = false;
    while !waiting.is_empty() {
        let request = serde_json::to_string(&ClaimRequest { host: host.to_string(), actors: waiting.clone() })?;
        let replies = session.get(keys.claim()).payload(request).timeout(Duration::from_secs(2)).wait().map_err(|e| anyhow!("claiming actors {waiting:?} from the hub: {e}"))?;
        let mut answered = false;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let answers: Vec<(u32, Claim)> = serde_json::from_slice(&sample.payload().to_bytes()).context("the hub's answer to an actor claim")?;
            answered = true;
            heard = Instant::now();
            for (actor, claim) in answers {
                match claim {
                    Claim::Granted(incarnation) => {
                        granted.insert(actor, incarnation);
                        waiting.retain(|&a| a != actor);
                    }
                    Claim::Wait(why) if !said_wait => {
                        tracing::warn!("waiting for the hub to grant actor {actor}: {why}");
                        said_wait = true;
                    }
                    Claim::Wait(_) => {}
                    Claim::Refused(why) => bail!(OwnedElsewhere(format!("the hub refused this host actor {actor}: {why}"))),
                }
            }
            break;
        }
        if stop_requested() {
            bail!("stopped while claiming actors {waiting:?} from the hub");
        }
        if !answered && heard.elapsed() > patience {
            return Err(HubSilent(format!("the hub at {hub} did not answer the claim of actors {waiting:?} within {:.0} s", patience.as_secs_f64())).into());
        }
        if !waiting.is_empty() {
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    tracing::info!(?granted, "the hub granted this host its actors (id: incarnation)");
    Ok(granted)
}

error_kind!(
    /// The hub refused an actor id: another host runs it.
    OwnedElsewhere
);

/// The exit status of a spoke's bridge refused one of its actor ids: `cdp
/// join` stops (another host runs it; starting it here would run it twice).
pub const OWNED_ELSEWHERE: i32 = 4;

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

    /// A join repeats the newest policy and control; a stop repeat, control alone.
    #[test]
    fn a_stop_repeat_resends_control_but_not_the_policy() {
        let shared = Shared::default();
        let before = (shared.repeats_for(Stream::Policy), shared.repeats_for(Stream::Control));
        shared.stop_repeats.fetch_add(1, Ordering::SeqCst);
        assert_eq!(shared.repeats_for(Stream::Policy), before.0, "the policy went again for a stop repeat");
        assert_ne!(shared.repeats_for(Stream::Control), before.1);
        let after_stop = shared.repeats_for(Stream::Control);
        shared.joins.fetch_add(1, Ordering::SeqCst);
        assert_ne!(shared.repeats_for(Stream::Policy), before.0, "a join repeats the policy");
        assert_ne!(shared.repeats_for(Stream::Control), after_stop, "a join repeats control");
    }

    /// The newest policy goes again only for an actor still behind it
    /// POLICY_STALE after it went out, at most once per POLICY_STALE, and
    /// each repeat makes the policy stream (alone) put its newest again.
    #[test]
    fn a_policy_repeat_is_asked_for_an_actor_left_behind() {
        let shared = Shared::default();
        let t0 = Instant::now();
        let mut last = None;
        assert!(!shared.ask_policy_repeat(0, t0, &mut last), "no policy went out yet");
        *shared.newest_policy.lock().unwrap() = Some((7, t0));
        let before = (shared.repeats_for(Stream::Policy), shared.repeats_for(Stream::Control));
        assert!(!shared.ask_policy_repeat(6, t0 + POLICY_STALE / 2, &mut last), "the newest may still be on its way");
        assert!(!shared.ask_policy_repeat(7, t0 + POLICY_STALE * 2, &mut last), "it has the newest");
        assert!(shared.ask_policy_repeat(6, t0 + POLICY_STALE, &mut last));
        assert!(!shared.ask_policy_repeat(5, t0 + POLICY_STALE * 3 / 2, &mut last), "a repeat went out just now");
        assert!(shared.ask_policy_repeat(5, t0 + POLICY_STALE * 2, &mut last));
        assert_eq!(shared.repeats_for(Stream::Policy), before.0 + 2);
        assert_eq!(shared.repeats_for(Stream::Control), before.1, "control does not repeat for it");
    }

    /// A lane sends while fewer than the window are on the way: the hub's
    /// credit for a batch frees it and every one before it (a lost one too),
    /// of any seqs and incarnations; the hub back frees them all.
    #[test]
    fn a_lane_sends_at_most_its_window_beyond_what_the_hub_took() {
        let mut c = Credit { acks: BTreeMap::new(), window: 3, on_way: BTreeMap::new(), held: None };
        let send = |c: &mut Credit, batch: (u32, u64)| {
            let ok = c.allows(5);
            if ok {
                c.sent(5, batch);
            }
            ok
        };
        assert!(send(&mut c, (0, 40)) && send(&mut c, (0, 41)) && send(&mut c, (0, 1 << 50)) && !send(&mut c, (0, (1 << 50) + 1)));
        assert!(c.allows(6), "another lane has its own window");
        // The hub took 41 (40 was lost on the way, or taken): two more go.
        c.took(5, (0, 41));
        assert!(send(&mut c, (0, (1 << 50) + 1)) && send(&mut c, (0, (1 << 50) + 2)) && !send(&mut c, (0, 7)));
        // A restarted actor's batches (incarnation 1, from seq 0): the hub's
        // first of them frees every older incarnation's.
        c.took(5, (1, 0));
        assert!(c.on_way[&5].is_empty());
        assert!(send(&mut c, (1, 1)) && send(&mut c, (1, 2)) && send(&mut c, (1, 3)) && !send(&mut c, (1, 4)));
        c.forgive();
        assert!(send(&mut c, (1, 4)));
        assert_eq!(decode_credit(&encode_credit((7, 1 << 40))).unwrap(), (7, 1 << 40));
        assert!(decode_credit(&[0; 11]).is_err());
    }

    #[test]
    fn differences_are_named_by_setting_and_comments_do_not_count() {
        assert_eq!(first_difference("a = 1\nb = 2\n", "a = 1\nb = 3\n").as_deref(), Some("hub \"b = 2\", here \"b = 3\" (setting line 2)"));
        assert_eq!(first_difference("a = 1", "a = 1\nx = 0").as_deref(), Some("hub \"<end>\", here \"x = 0\" (setting line 2)"));
        // Resolved from files in other folders on each host: the same settings.
        assert_eq!(first_difference("# resolved from /a/c.toml\na = 1\n", "# resolved from /home/b/c.toml\n\na = 1\n"), None);
        assert_eq!(first_difference("[network]\ntls_dir = \"/a/hub\"\n", "[network]\ntls_dir = \"/a/act\"\n"), None, "each host has its own certificates");
    }
}
