//! The stream threads: each carries one stream (the hub's transitions: one
//! remote actor id's lane) between this host's iceoryx2 service and Zenoh,
//! in the one direction the stream crosses. `Out` reads locally and puts
//! over Zenoh, `In` the other way round; under block backpressure a lane's
//! `Credit` bounds what is on the way. `Shared` is what the threads and the
//! session's main loop tell each other.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use cdp_shared::ipc::{iox, MsgPublisher, MsgSubscriber, Qos, RunIpc, Stream, UpdateConnections};
use cdp_shared::wire::LogRecord;
use zenoh::handlers::FifoChannel;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use super::keys::{Crossing, Keys};
use super::Side;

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

    /// Under a lane's credit: take in what the hub took, then send the batch
    /// held for credit if its lane has room now. `false`: it still waits, so
    /// nothing more is read this turn.
    fn send_held(&mut self, shared: &Shared) -> Result<bool> {
        let Some(credit) = &mut self.credit else { return Ok(true) };
        credit.hear(None)?;
        if shared.forgive.swap(false, Ordering::SeqCst) {
            credit.forgive();
        }
        if let Some(&(actor, _, _)) = credit.held.as_ref() {
            if !credit.allows(actor) {
                credit.hear(Some(actor))?;
            }
            if !credit.allows(actor) {
                return Ok(false);
            }
            let (actor, batch, bytes) = credit.held.take().expect("held");
            self.lanes[&actor].put(bytes).wait().map_err(|e| anyhow!("sending transitions over Zenoh: {e}"))?;
            credit.sent(actor, batch);
        }
        Ok(true)
    }

    /// Forward what waits locally, at most [`TURN`] messages; repeat the
    /// newest first if a host joined since (control: or the stop is due again).
    fn pump(&mut self, shared: &Shared) -> Result<usize> {
        if !self.send_held(shared)? {
            return Ok(0);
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
                Incoming::Messages(p) => cdp_shared::ipc::send_bytes(p, &bytes).map_err(Carry::Local),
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

/// A remote actor whose status shows an older policy than one the hub put
/// this long ago (two status periods and then some) missed it: the hub sends
/// the newest again, at most once per this long.
pub(super) const POLICY_STALE: Duration = Duration::from_secs(3);

/// What the stream threads and the main loop share.
#[derive(Default)]
pub(super) struct Shared {
    /// Hosts joined so far: a change makes policy and control repeat their newest.
    pub(super) joins: AtomicU64,
    /// Policy repeats asked for by the hub's main loop (a remote actor on an
    /// older policy than the newest, long after it went out).
    pub(super) policy_repeats: AtomicU64,
    /// The hub: the newest policy's version and when it was put.
    pub(super) newest_policy: Mutex<Option<(u64, Instant)>>,
    /// Stop repeats due so far (the hub, lingering): a change makes control alone repeat.
    pub(super) stop_repeats: AtomicU64,
    /// The learner's stop passed (on control).
    pub(super) stop: AtomicBool,
    /// A spoke: a session carries this host's transitions now (its hold,
    /// `hold_transitions`, may let them go); shared across its sessions.
    pub(super) carrying: Arc<AtomicBool>,
    /// A spoke: the hub came back on this session, so the lanes' credit
    /// starts afresh (`Credit::forgive`).
    pub(super) forgive: AtomicBool,
    /// The main loop is ending: threads leave.
    pub(super) done: AtomicBool,
    /// A spoke: the hub's link is down. What leaves this host waits in the
    /// local queues meanwhile (actors block) instead of being sent into the void.
    pub(super) hub_away: AtomicBool,
    /// Messages carried, per stream (in `Stream::ALL` order).
    pub(super) moved: [AtomicU64; 7],
    /// Transition batches not carried: their actor id is not this host's.
    pub(super) unowned: AtomicU64,
    /// Messages from other hosts that did not decode, skipped.
    pub(super) malformed: AtomicU64,
    /// The first error of a thread after start-up.
    pub(super) failure: Mutex<Option<anyhow::Error>>,
}

impl Shared {
    /// What makes `stream` repeat its newest: joins, and for control the stop repeats too
    /// (both only grow, so their sum changes whenever either does).
    pub(super) fn repeats_for(&self, stream: Stream) -> u64 {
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
    pub(super) fn ask_policy_repeat(&self, version: u64, now: Instant, last_ask: &mut Option<Instant>) -> bool {
        let newest = *self.newest_policy.lock().expect("not poisoned");
        let stale = newest.is_some_and(|(v, at)| version < v && now.saturating_duration_since(at) >= POLICY_STALE);
        let quiet = last_ask.is_none_or(|t| now.saturating_duration_since(t) >= POLICY_STALE);
        if stale && quiet {
            *last_ask = Some(now);
            self.policy_repeats.fetch_add(1, Ordering::SeqCst);
        }
        stale && quiet
    }

    pub(super) fn fail(&self, e: anyhow::Error) {
        self.failure.lock().expect("not poisoned").get_or_insert(e);
    }

    pub(super) fn traffic(&self) -> String {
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
pub(super) fn carry(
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
