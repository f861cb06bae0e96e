//! Who is there, and who runs which actor: the watch on the hosts'
//! liveliness tokens (`knock`, `host`, `stopped`; a session's main loop
//! reads it, `session.rs`), the hub's beat, and the actor ids the hub grants
//! (`owners.rs`) and whose owners' tokens it watches.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::runtime::stop_requested;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

use super::keys::{parse_owner, Keys};
use super::owners::OwnerBook;
use super::{HubSilent, OwnedElsewhere, Side};

/// How often the hub says it is there (on `beat`, outside the streams).
pub(super) const BEAT: Duration = Duration::from_millis(250);

/// A spoke that still sees the hub's liveliness token but has had no beat for
/// this long redials with a fresh Zenoh session. A link redialled right after
/// a partition can come back carrying the spoke's traffic up but nothing down
/// (Zenoh's session close is not atomic: eclipse-zenoh/zenoh#1886); the
/// spoke's actors would then run on a stale policy and never hear the stop.
/// A fresh session is a new Zenoh peer, which that race cannot touch.
pub(super) const BEAT_STALE: Duration = Duration::from_secs(3);

/// The hub's beats as a spoke hears them, kept across its sessions.
pub(super) struct Beats {
    start: Instant,
    /// Milliseconds from `start` to the newest beat; 0 before the first
    /// (a hub that does not beat is never redialled for it).
    newest_ms: AtomicU64,
}

impl Beats {
    pub(super) fn new() -> Self {
        Self { start: Instant::now(), newest_ms: AtomicU64::new(0) }
    }

    pub(super) fn heard(&self) {
        self.newest_ms.store((self.start.elapsed().as_millis() as u64).max(1), Ordering::SeqCst);
    }

    /// When the newest beat came, `None` before the first.
    pub(super) fn newest(&self) -> Option<Instant> {
        let ms = self.newest_ms.load(Ordering::SeqCst);
        (ms > 0).then(|| self.start + Duration::from_millis(ms))
    }
}

/// The beat's end in this host: the hub sends, a spoke hears.
pub(super) enum Beat {
    Send(zenoh::pubsub::Publisher<'static>),
    /// Held for its callback, which notes each beat.
    Hear { _subscriber: zenoh::pubsub::Subscriber<()> },
}

impl Beat {
    pub(super) fn declare(session: &zenoh::Session, keys: &Keys, side: Side, beats: &Arc<Beats>) -> Result<Self> {
        Ok(match side {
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
        })
    }

    /// The hub: beat if [`BEAT`] has passed since the `last`.
    pub(super) fn send_due(&self, last: &mut Instant) {
        if let Beat::Send(publisher) = self {
            if last.elapsed() > BEAT {
                // Dropped under congestion, never blocking: a beat only says the link carries.
                let _ = publisher.put(Vec::<u8>::new()).wait();
                *last = Instant::now();
            }
        }
    }
}

/// A liveliness subscriber whose samples are read in the main loop.
pub(super) type Tokens = zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>;

/// Every host's tokens, of every run and version (so that one of another
/// run or version can be named), with those up already.
pub(super) fn watch_hosts(session: &zenoh::Session) -> Result<Tokens> {
    session
        .liveliness()
        .declare_subscriber(Keys::any_token())
        .history(true)
        .with(FifoChannel::new(256))
        .wait()
        .map_err(|e| anyhow!("watching the hosts' liveliness: {e}"))
}

/// The hub's grants of actor ids: the queryable that answers claims from
/// `book`, and the watch on the owners' tokens.
pub(super) struct Claims {
    _queryable: zenoh::query::Queryable<()>,
    owners: Tokens,
}

impl Claims {
    pub(super) fn declare(session: &zenoh::Session, keys: &Keys, book: &Arc<Mutex<OwnerBook>>) -> Result<Self> {
        let key = keys.claim();
        let claims = book.clone();
        let queryable = session
            .declare_queryable(key.clone())
            .callback(move |q| {
                let answer = match q.payload().map(|p| serde_json::from_slice::<super::owners::ClaimRequest>(&p.to_bytes())) {
                    Some(Ok(request)) => {
                        let mut book = claims.lock().expect("not poisoned");
                        let now = Instant::now();
                        let answers: Vec<(u32, super::owners::Claim)> = request.actors.iter().map(|&a| (a, book.claim(a, &request.host, now))).collect();
                        tracing::info!(host = %request.host, ?answers, "actor claim");
                        serde_json::to_string(&answers).unwrap_or_default()
                    }
                    _ => String::new(),
                };
                let _ = q.reply(q.key_expr().clone(), answer).wait();
            })
            .wait()
            .map_err(|e| anyhow!("declaring the Zenoh queryable {key}: {e}"))?;
        let owners = session
            .liveliness()
            .declare_subscriber(keys.owners())
            .history(true)
            .with(FifoChannel::new(256))
            .wait()
            .map_err(|e| anyhow!("watching the actor owners' liveliness: {e}"))?;
        Ok(Self { _queryable: queryable, owners })
    }

    /// Take in the owners' tokens that came and went.
    pub(super) fn hear_owners(&self, book: &Mutex<OwnerBook>) -> Result<()> {
        let mut book = book.lock().expect("not poisoned");
        while let Some(s) = self.owners.try_recv().map_err(|e| anyhow!("owner liveliness: {e}"))? {
            if let Some((actor, incarnation, host)) = parse_owner(s.key_expr().as_str()) {
                book.token(actor, incarnation, host, s.kind() == SampleKind::Put, Instant::now());
            }
        }
        Ok(())
    }
}

/// A spoke's token for each actor id granted to it, held while the session lives.
pub(super) fn owner_tokens(session: &zenoh::Session, keys: &Keys, grants: &BTreeMap<u32, u32>, me: &str) -> Result<Vec<zenoh::liveliness::LivelinessToken>> {
    grants
        .iter()
        .map(|(&a, &i)| {
            let key = keys.owner(a, i, me);
            session.liveliness().declare_token(key.clone()).wait().map_err(|e| anyhow!("declaring the owner token {key}: {e}"))
        })
        .collect()
}

/// Claim `actors` for this host (`host`: `cdp join`'s name, the same across
/// its bridge's restarts and redials) from the hub, waiting while an id's last owner may still be
/// running it; the incarnation granted to each. A refusal (another host runs
/// an id) is an [`OwnedElsewhere`] error naming it; a hub silent for
/// `patience` after `since` is a [`HubSilent`] one.
pub(super) fn claim_actors(session: &zenoh::Session, keys: &Keys, host: &str, actors: &[u32], hub: &str, patience: Duration, since: Instant) -> Result<BTreeMap<u32, u32>> {
    use super::owners::{Claim, ClaimRequest};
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
