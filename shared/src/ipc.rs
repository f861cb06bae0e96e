//! The run's iceoryx2 services: one place that names them, sizes them and
//! opens them, so every process of a run sees the same streams.
//!
//! ```text
//! service        pattern   payload                 publishers       subscribers
//! transitions    pub-sub   [f32] + BatchHeader     actors           learner, recorder
//! policy         pub-sub   [f32] + PolicyHeader    learner          actors, recorder
//! control        pub-sub   [u8]  Control           learner          actors, labeler, recorder
//! queries        pub-sub   [u8]  Query             learner          labeler, recorder
//! labels         pub-sub   [u8]  LabelerMsg        labeler          learner, recorder
//! status         pub-sub   [u8]  Status            every process    launcher, recorder
//! events         pub-sub   [u8]  Event             every process    recorder
//! ```
//!
//! Isolation: every run has its own iceoryx2 prefix and root directory
//! (`/tmp/cdp_iox2/<run>/`), so runs side by side never see each other and
//! the leftovers of a crashed run never block a new one. Each service carries
//! the attribute `cdp.protocol = PROTOCOL_VERSION`; a process of another
//! version is refused when it opens the service, and each message carries the
//! version again. Sizes (publishers, subscribers, nodes, buffers) follow the
//! configured number of actors ([`Qos`]).

use std::fmt::Debug;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use iceoryx2::node::NodeView;
pub use iceoryx2::port::publisher::Publisher;
pub use iceoryx2::node::Node;
pub use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
pub use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSub;
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::wire::{self, BatchHeader, Control, Event, LabelerMsg, PolicyHeader, Query, Status, WireError, PROTOCOL_VERSION};

pub type Service = ipc::Service;
pub type MsgPublisher = Publisher<Service, [u8], ()>;
pub type MsgSubscriber = Subscriber<Service, [u8], ()>;

/// The streams of a run (the table above), named once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    Transitions,
    Policy,
    Control,
    Queries,
    Labels,
    Status,
    Events,
}

impl Stream {
    pub const ALL: [Stream; 7] = [Stream::Transitions, Stream::Policy, Stream::Control, Stream::Queries, Stream::Labels, Stream::Status, Stream::Events];

    /// The stream's name: its iceoryx2 service `cdp/NAME`, its key across hosts.
    pub fn name(self) -> &'static str {
        match self {
            Stream::Transitions => "transitions",
            Stream::Policy => "policy",
            Stream::Control => "control",
            Stream::Queries => "queries",
            Stream::Labels => "labels",
            Stream::Status => "status",
            Stream::Events => "events",
        }
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A small message and the stream it travels on.
pub trait Message: Serialize + DeserializeOwned {
    const STREAM: Stream;
}

impl Message for Control {
    const STREAM: Stream = Stream::Control;
}
impl Message for Query {
    const STREAM: Stream = Stream::Queries;
}
impl Message for LabelerMsg {
    const STREAM: Stream = Stream::Labels;
}
impl Message for Status {
    const STREAM: Stream = Stream::Status;
}
impl Message for Event {
    const STREAM: Stream = Stream::Events;
}

/// A reader of the stream of `T` ([`RunIpc::subscribe`]): each message decoded.
pub struct Inbox<T> {
    subscriber: MsgSubscriber,
    _message: std::marker::PhantomData<fn() -> T>,
}

impl<T: Message> Inbox<T> {
    /// The next waiting message (`None` when none waits); one that does not
    /// decode (another protocol version, damaged bytes) is `Some(Err)`.
    pub fn next(&self) -> Result<Option<Result<T, WireError>>> {
        let sample = self.subscriber.receive().map_err(iox).with_context(|| format!("receiving from {}", T::STREAM))?;
        Ok(sample.map(|s| wire::decode::<T>(s.payload())))
    }

    /// Every waiting message, the newest kept (`None` when none waits); one
    /// that does not decode is an error naming the stream.
    pub fn latest(&self) -> Result<Option<T>> {
        let mut newest = None;
        while let Some(m) = self.next()? {
            newest = Some(m.with_context(|| format!("a message on {}", T::STREAM))?);
        }
        Ok(newest)
    }
}

/// A writer of the stream of `T` ([`RunIpc::publisher`]).
pub struct Outbox<T> {
    publisher: MsgPublisher,
    _message: std::marker::PhantomData<fn(T)>,
}

impl<T: Message> Outbox<T> {
    /// Encode `message` with the protocol version and send it.
    pub fn send(&self, message: &T) -> Result<()> {
        send_bytes(&self.publisher, &wire::encode(message)).with_context(|| format!("sending on {}", T::STREAM))
    }

    /// Hand the stream's history to subscribers that came since the last send.
    pub fn update_connections(&self) -> Result<()> {
        self.publisher.update_connections().map_err(iox).with_context(|| format!("connecting {} to new subscribers", T::STREAM))
    }
}

/// The attribute every service carries.
const PROTOCOL_KEY: &str = "cdp.protocol";

/// What happens when the learner falls behind the actors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backpressure {
    /// An actor waits until the learner frees a slot: nothing is lost.
    Block,
    /// The oldest queued batch is replaced: actors never wait; the learner
    /// counts each lost batch from the gap in the actor's sequence numbers.
    DropOldest,
}

/// The sizes of a run's services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Actor processes of the run.
    pub actors: usize,
    /// Batches queued per actor at the learner.
    pub queue_batches: usize,
    pub backpressure: Backpressure,
    /// Transitions in one batch (its slice length follows from the shapes).
    pub batch_words: usize,
    /// f32 words of the largest policy.
    pub policy_words: usize,
}

impl Qos {
    /// Actor ports alive at once: a restarted actor's dead ports linger until cleaned up.
    fn actor_ports(&self) -> usize {
        2 * self.actors + 1
    }

    /// Subscribers of any stream: its consumer, the recorder, a replayer, a launcher and spare.
    const READERS: usize = 4;
}

/// The iceoryx2 configuration and names of one run.
#[derive(Debug, Clone)]
pub struct RunIpc {
    run: String,
    config: Config,
}

/// The header types of the bulk streams: a binary header beside an `[f32]`
/// payload in shared memory (transitions: [`BatchHeader`]; policy weights:
/// [`PolicyHeader`]).
pub trait BulkHeader: Debug + Copy + Default + ZeroCopySend + 'static {
    /// What one message of the stream is called in errors.
    const WHAT: &'static str;
}

impl BulkHeader for BatchHeader {
    const WHAT: &'static str = "transition batch";
}

impl BulkHeader for PolicyHeader {
    const WHAT: &'static str = "policy weights";
}

/// The writing end of a bulk stream: it owns the loans and the headers, so no
/// caller touches iceoryx2 ([`RunIpc::batch_publisher`], [`RunIpc::policy_publisher`]).
pub struct BulkOut<H: BulkHeader> {
    publisher: Publisher<Service, [f32], H>,
}

/// A zeroed payload of `words` loaned in shared memory, written in place and then sent.
pub struct Loan<H: BulkHeader> {
    sample: iceoryx2::sample_mut::SampleMut<Service, [f32], H>,
}

impl<H: BulkHeader> BulkOut<H> {
    /// A payload of `words` floats, zeroed, to write before [`Loan::send`].
    pub fn loan(&self, words: usize) -> Result<Loan<H>> {
        let loan = self.publisher.loan_slice_uninit(words).map_err(iox).with_context(|| format!("loaning a {} of {words} words", H::WHAT))?;
        Ok(Loan { sample: loan.write_from_fn(|_| 0.0) })
    }

    /// Send `header` with a payload at hand (a resend, a record from another
    /// host or from a log); how many readers it reached.
    pub fn send(&self, header: H, payload: &[f32]) -> Result<usize> {
        let loan = self.publisher.loan_slice_uninit(payload.len()).map_err(iox).with_context(|| format!("loaning a {} of {} words", H::WHAT, payload.len()))?;
        let mut sample = loan.write_from_slice(payload);
        *sample.user_header_mut() = header;
        sample.send().map_err(iox).with_context(|| format!("sending a {}", H::WHAT))
    }

    /// Connect to the readers that started since (they get the stream's history).
    pub fn update_connections(&self) -> Result<()> {
        self.publisher.update_connections().map_err(iox).with_context(|| format!("connecting the {} publisher to new readers", H::WHAT))
    }
}

impl<H: BulkHeader> Loan<H> {
    pub fn payload(&self) -> &[f32] {
        self.sample.payload()
    }

    pub fn payload_mut(&mut self) -> &mut [f32] {
        self.sample.payload_mut()
    }

    /// Send it with `header`; how many readers it reached (0: none is
    /// connected yet, and the payload is gone).
    pub fn send(mut self, header: H) -> Result<usize> {
        *self.sample.user_header_mut() = header;
        self.sample.send().map_err(iox).with_context(|| format!("sending a {}", H::WHAT))
    }
}

/// The reading end of a bulk stream ([`RunIpc::batch_subscriber`], [`RunIpc::policy_subscriber`]).
pub struct BulkIn<H: BulkHeader> {
    subscriber: Subscriber<Service, [f32], H>,
}

/// One message of a bulk stream, still in shared memory.
pub struct Received<H: BulkHeader> {
    sample: iceoryx2::sample::Sample<Service, [f32], H>,
}

impl<H: BulkHeader> BulkIn<H> {
    /// The next message of any writer, if one waits.
    pub fn receive(&self) -> Result<Option<Received<H>>> {
        Ok(self.subscriber.receive().map_err(iox).with_context(|| format!("receiving a {}", H::WHAT))?.map(|sample| Received { sample }))
    }

    /// Connect the writers that started since, read or not. iceoryx2 treats a
    /// writer's queue its reader has not connected as having no reader: a
    /// blocking send into it, once full, drops the message. A reader that
    /// may go a while without [`BulkIn::receive`] calls this meanwhile.
    pub fn update_connections(&self) -> Result<()> {
        self.subscriber.update_connections().map_err(iox).with_context(|| format!("connecting the {} reader to new writers", H::WHAT))
    }
}

impl<H: BulkHeader> Received<H> {
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    pub fn payload(&self) -> &[f32] {
        self.sample.payload()
    }
}

pub type BatchOut = BulkOut<BatchHeader>;
pub type BatchIn = BulkIn<BatchHeader>;
pub type PolicyOut = BulkOut<PolicyHeader>;
pub type PolicyIn = BulkIn<PolicyHeader>;

/// A run id: letters, digits, '-' and '_', at most 40 characters.
pub fn check_run_id(run: &str) -> Result<()> {
    if run.is_empty() || run.len() > 40 || !run.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
        bail!("run id {run:?} must be 1-40 letters, digits, '-' or '_'");
    }
    Ok(())
}

/// Removes run `0`'s files from this machine when dropped, on every way out
/// of a scope ([`RunIpc::remove_run_files`]: nothing while a node of the run
/// lives, so declare it before the run's nodes, which then drop first).
pub struct RunFilesGuard(pub String);

impl Drop for RunFilesGuard {
    fn drop(&mut self) {
        // Listing a run's nodes makes its (tiny) node-counter file: remove it too.
        if let Err(e) = RunIpc::new(&self.0).and_then(RunIpc::remove_run_files) {
            tracing::warn!(run = %self.0, "could not remove the run's iceoryx2 files: {e:#}");
        }
    }
}

/// Set in every child's environment to the launcher's pid (`cdp run`,
/// `join`, `replay`): a supervised process leaves the run's files to its
/// launcher, which removes them once every child is reaped.
pub const SUPERVISOR_ENV: &str = "CDP_SUPERVISOR_PID";

/// For a process that may run alone (`cdp record`, `cdp bridge`): a guard
/// that removes the run's iceoryx2 files when it ends as the run's last live
/// process, or none under a launcher. A supervised one must not: between a
/// child's exit and its restart, or before the others have made their nodes,
/// it could find no live node and remove files the run goes on with.
pub fn run_files_guard_if_alone(run_id: &str) -> Option<RunFilesGuard> {
    std::env::var_os(SUPERVISOR_ENV).is_none().then(|| RunFilesGuard(run_id.to_string()))
}

impl RunIpc {
    /// The configuration of run `run`; its files live under `/tmp/cdp_iox2/<run>/`.
    pub fn new(run: &str) -> Result<Self> {
        check_run_id(run)?;
        let mut config = Config::default();
        config.global.prefix = FileName::new(format!("cdp_{run}_").as_bytes()).with_context(|| format!("iceoryx2 prefix for run {run}"))?;
        let root = format!("/tmp/cdp_iox2/{run}/");
        std::fs::create_dir_all(&root).with_context(|| format!("creating {root}"))?;
        config.global.set_root_path(&Path::new(root.as_bytes()).with_context(|| format!("iceoryx2 root {root}"))?);
        Ok(Self { run: run.to_string(), config })
    }

    pub fn run(&self) -> &str {
        &self.run
    }

    /// The iceoryx2 configuration every process of the run uses.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// A node of this run named `name`, after removing what dead processes of
    /// the run left behind (the number removed is logged).
    pub fn node(&self, name: &str) -> Result<Node<Service>> {
        let removed = self.cleanup_dead_nodes()?;
        if removed > 0 {
            tracing::warn!(run = %self.run, removed, "removed the iceoryx2 resources of dead processes");
        }
        NodeBuilder::new()
            .name(&NodeName::new(name).with_context(|| format!("node name {name:?}"))?)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .config(&self.config)
            .create::<Service>()
            .map_err(iox)
            .with_context(|| format!("creating iceoryx2 node {name} of run {}", self.run))
    }

    /// Remove the resources of this run's dead nodes; returns how many.
    pub fn cleanup_dead_nodes(&self) -> Result<usize> {
        let mut removed = 0;
        Node::<Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                if view.try_remove_stale_resources().is_ok() {
                    removed += 1;
                }
            }
            CallbackProgression::Continue
        })
        .map_err(iox)
        .with_context(|| format!("listing the iceoryx2 nodes of run {}", self.run))?;
        Ok(removed)
    }

    /// Remove what the run leaves on this machine once every process of it
    /// has ended: its folder `/tmp/cdp_iox2/<run>/` and its iceoryx2 files in
    /// /dev/shm (`cdp_<run>_<40 hex>_...`). Does nothing while a node of the
    /// run is alive (its processes still use them); returns the entries removed.
    pub fn remove_run_files(self) -> Result<usize> {
        self.cleanup_dead_nodes()?;
        if !self.live_nodes()?.is_empty() {
            return Ok(0);
        }
        let prefix = format!("cdp_{}_", self.run);
        let mut removed = 0;
        let shm = std::fs::read_dir("/dev/shm").context("listing /dev/shm")?;
        for entry in shm.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            // The prefix, then iceoryx2's 40-hex-digit hash and '_': never another run's (ids may share a prefix).
            let ours = name.strip_prefix(&prefix).is_some_and(|rest| rest.len() > 41 && rest.as_bytes()[40] == b'_' && rest[..40].bytes().all(|b| b.is_ascii_hexdigit()));
            if ours && std::fs::remove_file(entry.path()).is_ok() {
                removed += 1;
            }
        }
        let root = format!("/tmp/cdp_iox2/{}", self.run);
        drop(self);
        if std::fs::remove_dir_all(&root).is_ok() {
            removed += 1;
        }
        Ok(removed)
    }

    /// Names of this run's live nodes (and their process ids).
    pub fn live_nodes(&self) -> Result<Vec<(String, u32)>> {
        let mut out = Vec::new();
        Node::<Service>::list(&self.config, |state| {
            if let NodeState::Alive(view) = state {
                if let Some(d) = view.details() {
                    out.push((d.name().to_string(), d.process_id().value() as u32));
                }
            }
            CallbackProgression::Continue
        })
        .map_err(iox)
        .with_context(|| format!("listing the iceoryx2 nodes of run {}", self.run))?;
        Ok(out)
    }

    fn service_name(&self, stream: Stream) -> Result<ServiceName> {
        ServiceName::new(&format!("cdp/{stream}")).with_context(|| format!("service name for {stream}"))
    }

    fn protocol() -> Result<AttributeVerifier> {
        let key = AttributeKey::try_from(PROTOCOL_KEY).map_err(iox)?;
        let value = AttributeValue::try_from(PROTOCOL_VERSION.to_string().as_str()).map_err(iox)?;
        AttributeVerifier::new().require(&key, &value).map_err(iox)
    }

    /// Open (or create) the pub-sub service `stream` with `payload` messages.
    fn open<P, H>(
        &self,
        node: &Node<Service>,
        stream: Stream,
        publishers: usize,
        subscribers: usize,
        buffer: usize,
        history: usize,
        safe_overflow: bool,
    ) -> Result<PubSub<Service, [P], H>>
    where
        P: Debug + ZeroCopySend + 'static,
        H: Debug + ZeroCopySend + 'static,
    {
        let name = self.service_name(stream)?;
        let nodes = publishers + subscribers + 4;
        node.service_builder(&name)
            .publish_subscribe::<[P]>()
            .user_header::<H>()
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(nodes)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .subscriber_max_borrowed_samples(4)
            .enable_safe_overflow(safe_overflow)
            .open_or_create_with_attributes(&Self::protocol()?)
            .map_err(iox)
            .with_context(|| {
                format!(
                    "opening stream {stream} of run {} (protocol {PROTOCOL_VERSION}; IncompatibleAttributes means a process of another cdp version, \
                     DoesNotSupportRequested... means a process configured for other sizes; IOX2_LOG_LEVEL=debug tells more)",
                    self.run
                )
            })
    }

    /// Transition batches, actors to learner.
    pub fn transitions(&self, node: &Node<Service>, qos: &Qos) -> Result<PubSub<Service, [f32], BatchHeader>> {
        let safe = qos.backpressure == Backpressure::DropOldest;
        self.open::<f32, BatchHeader>(node, Stream::Transitions, qos.actor_ports(), Qos::READERS, qos.queue_batches, 0, safe)
    }

    /// The transitions publisher of an actor: blocks or overwrites as `qos` says.
    pub fn batch_publisher(&self, service: &PubSub<Service, [f32], BatchHeader>, qos: &Qos) -> Result<BatchOut> {
        let strategy = match qos.backpressure {
            Backpressure::Block => BackpressureStrategy::RetryUntilDelivered,
            Backpressure::DropOldest => BackpressureStrategy::DiscardData,
        };
        service
            .publisher_builder()
            .initial_max_slice_len(qos.batch_words)
            .max_loaned_samples(2)
            .backpressure_strategy(strategy)
            // A blocked actor waits for the learner by sleeping. iceoryx2's own wait
            // first spins through thousands of sched_yield calls, and on a machine
            // the learner's threads keep busy every yield takes a time slice from them.
            .set_backpressure_handler(|info: &iceoryx2::port::BackpressureInfo| {
                std::thread::sleep(blocked_send_sleep(info.retries));
                WHILE_BLOCKED.with(|hook| {
                    if let Ok(mut hook) = hook.try_borrow_mut() {
                        if let Some(f) = hook.as_mut() {
                            f(info.elapsed_time);
                        }
                    }
                });
                iceoryx2::port::BackpressureAction::Retry
            })
            .create()
            .map(|publisher| BulkOut { publisher })
            .map_err(iox)
            .context("creating the transitions publisher")
    }

    /// A reader of the transitions (the learner, the recorder, a spoke's
    /// bridge), `buffer` batches deep per actor (default: the service's).
    pub fn batch_subscriber(&self, node: &Node<Service>, qos: &Qos, buffer: Option<usize>) -> Result<BatchIn> {
        let service = self.transitions(node, qos)?;
        let builder = service.subscriber_builder();
        let builder = match buffer {
            Some(n) => builder.buffer_size(n),
            None => builder,
        };
        builder.create().map(|subscriber| BulkIn { subscriber }).map_err(iox).context("subscribing to transitions")
    }

    /// A reader of the policy weights (an actor, the recorder, a spoke's bridge).
    pub fn policy_subscriber(&self, node: &Node<Service>, qos: &Qos) -> Result<PolicyIn> {
        self.policy(node, qos)?.subscriber_builder().create().map(|subscriber| BulkIn { subscriber }).map_err(iox).context("subscribing to the policy")
    }

    /// Policy weights, learner to actors; a late joiner gets the newest at once.
    pub fn policy(&self, node: &Node<Service>, qos: &Qos) -> Result<PubSub<Service, [f32], PolicyHeader>> {
        self.open::<f32, PolicyHeader>(node, Stream::Policy, 2, qos.actor_ports() + Qos::READERS, 2, 1, true)
    }

    pub fn policy_publisher(&self, service: &PubSub<Service, [f32], PolicyHeader>, qos: &Qos) -> Result<PolicyOut> {
        service
            .publisher_builder()
            .initial_max_slice_len(qos.policy_words)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map(|publisher| BulkOut { publisher })
            .map_err(iox)
            .context("creating the policy publisher")
    }

    /// A small-message stream as bytes (`control`, `queries`, `labels`,
    /// `status`, `events`), for those that pass messages on without reading
    /// them; the rest use [`RunIpc::subscribe`] and [`RunIpc::publisher`].
    /// `history` newest messages go to late subscribers; `buffer` queue per
    /// publisher; the oldest is replaced when a reader falls behind (these
    /// streams never block their writer: training never waits for a labeler).
    pub fn messages(&self, node: &Node<Service>, stream: Stream, qos: &Qos) -> Result<PubSub<Service, [u8], ()>> {
        let (publishers, subscribers, buffer, history) = match stream {
            Stream::Control => (2, qos.actor_ports() + Qos::READERS + 2, 4, 1),
            Stream::Queries => (2, Qos::READERS + 2, 2048, 0),
            Stream::Labels => (4, Qos::READERS, 2048, 0),
            // Read by the launcher, the recorder, the labeler (and a restarted one), a replayer, tools.
            Stream::Status => (qos.actor_ports() + 6, Qos::READERS + 4, 64, 0),
            Stream::Events => (qos.actor_ports() + 6, Qos::READERS + 4, 256, 0),
            Stream::Transitions | Stream::Policy => bail!("{stream} is not a small-message stream"),
        };
        self.open::<u8, ()>(node, stream, publishers, subscribers, buffer, history, true)
    }

    /// A subscriber of the stream `T` travels on, each message decoded.
    pub fn subscribe<T: Message>(&self, node: &Node<Service>, qos: &Qos) -> Result<Inbox<T>> {
        let subscriber = self.messages(node, T::STREAM, qos)?.subscriber_builder().create().map_err(iox).with_context(|| format!("subscribing to {}", T::STREAM))?;
        Ok(Inbox { subscriber, _message: std::marker::PhantomData })
    }

    /// A publisher on the stream `T` travels on.
    pub fn publisher<T: Message>(&self, node: &Node<Service>, qos: &Qos) -> Result<Outbox<T>> {
        let publisher = self.message_publisher(&self.messages(node, T::STREAM, qos)?).with_context(|| format!("publishing on {}", T::STREAM))?;
        Ok(Outbox { publisher, _message: std::marker::PhantomData })
    }

    pub fn message_publisher(&self, service: &PubSub<Service, [u8], ()>) -> Result<MsgPublisher> {
        service
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(4)
            .create()
            .map_err(iox)
            .context("creating a message publisher")
    }
}

/// An iceoryx2 error as an `anyhow` error (iceoryx2's `Display` is its `Debug` form).
pub fn iox<E: Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("{e:?}")
}

/// Send one small message (already encoded).
pub fn send_bytes(publisher: &MsgPublisher, bytes: &[u8]) -> Result<()> {
    let sample = publisher.loan_slice_uninit(bytes.len()).map_err(iox).context("loaning a message")?;
    sample.write_from_slice(bytes).send().map_err(iox).context("sending a message")?;
    Ok(())
}

/// Wait up to `timeout` for `f` to hold, polling every millisecond.
pub fn wait_for(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let start = std::time::Instant::now();
    while start.elapsed() < timeout {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    f()
}

/// How long a blocked actor sleeps before its `retries`-th retry: 100 us,
/// doubling up to 8 ms. The learner frees one batch's slot per actor every
/// few tens of ms and the queue holds `runtime.queue_batches` of them, so a
/// longer sleep costs no throughput, and each wake-up is a time slice taken
/// from the learner's threads (about 130 wake-ups a second per blocked actor
/// instead of 1 000).
pub fn blocked_send_sleep(retries: u64) -> Duration {
    Duration::from_micros(100u64 << retries.min(7)).min(Duration::from_millis(8))
}

thread_local! {
    /// What this thread does between the retries of a transitions send that
    /// backpressure holds up (`while_blocked`).
    static WHILE_BLOCKED: std::cell::RefCell<Option<Box<dyn FnMut(Duration)>>> = const { std::cell::RefCell::new(None) };
}

/// Call `f` with the time blocked so far after each retry of a transitions
/// send on this thread that backpressure holds up (every few ms): an actor
/// waiting for the learner keeps its status flowing, so that it reads as
/// alive and blocked, not as silent.
pub fn while_blocked(f: impl FnMut(Duration) + 'static) {
    WHILE_BLOCKED.with(|hook| *hook.borrow_mut() = Some(Box::new(f)));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_process_no_launcher_started_holds_the_run_files_guard() {
        // Nothing else in this test binary reads the variable.
        let run = format!("guard-test-{}", std::process::id());
        std::env::remove_var(SUPERVISOR_ENV);
        assert!(run_files_guard_if_alone(&run).is_some());
        std::env::set_var(SUPERVISOR_ENV, "1");
        assert!(run_files_guard_if_alone(&run).is_none());
        std::env::remove_var(SUPERVISOR_ENV);
        assert!(!std::path::Path::new("/tmp/cdp_iox2").join(&run).exists(), "the alone guard left the run's folder");
    }
    use crate::wire::Phase;

    #[test]
    fn typed_streams_decode_each_message_and_name_the_stream_of_one_that_does_not() {
        let ipc = RunIpc::new(&format!("ipc-typed-{}", std::process::id())).unwrap();
        let node = ipc.node("typed").unwrap();
        let qos = crate::runtime::RuntimeConfig::default().qos(0, 0);
        let inbox = ipc.subscribe::<Control>(&node, &qos).unwrap();
        let outbox = ipc.publisher::<Control>(&node, &qos).unwrap();
        let raw = ipc.message_publisher(&ipc.messages(&node, Stream::Control, &qos).unwrap()).unwrap();
        for seed in [1, 2] {
            outbox.send(&Control { phase: Phase::Exploration, stop: false, eval_seed: seed }).unwrap();
        }
        assert_eq!(inbox.latest().unwrap().map(|c| c.eval_seed), Some(2), "the newest of two");
        assert!(inbox.latest().unwrap().is_none(), "nothing waits any more");
        // Bytes of another protocol version: next says so, latest refuses them naming the stream.
        send_bytes(&raw, &[99, 0, 0, 0]).unwrap();
        assert!(matches!(inbox.next().unwrap(), Some(Err(WireError::Protocol { got: 99, .. }))));
        send_bytes(&raw, &[99, 0, 0, 0]).unwrap();
        let err = format!("{:#}", inbox.latest().unwrap_err());
        assert!(err.contains("a message on control") && err.contains("protocol version 99"), "{err}");
        assert!(ipc.messages(&node, Stream::Transitions, &qos).is_err(), "transitions are not small messages");
        drop((inbox, outbox, raw, node));
        assert!(ipc.remove_run_files().unwrap() > 0);
    }
}
