//! `cdp bridge`: a run's streams between hosts, over Zenoh.
//!
//! Every host of a run keeps its own iceoryx2 services (shared memory); one
//! bridge process per host carries each stream across, in one direction:
//!
//! ```text
//! stream        direction       zenoh key (under cdp/<run>/v<protocol>/)
//! transitions   spoke -> hub    transitions   a BatchHeader log record + payload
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
//! - Lossless: every Zenoh publisher blocks under congestion and never gives
//!   up on a slow peer, so with `runtime.backpressure = "block"` a slow
//!   learner stalls the remote actors exactly as it stalls local ones. With
//!   `drop_oldest` the transitions publisher drops instead; the learner counts
//!   every lost batch from the sequence numbers, as it does locally.
//! - Late joiners: iceoryx2 history does not cross hosts, so the hub repeats
//!   the newest policy and control whenever a host (re)joins.
//! - Isolation: keys carry the run id and the protocol version; a host of
//!   another run or version is named in the log and nothing of it crosses.
//!   A spoke checks that the hub runs the same resolved configuration.
//! - Authentication: Zenoh user/password (`[network] user`, `password_file`);
//!   a hub reachable from other machines refuses to start without one.
//! - Partitions: the spoke redials the hub until it answers; what was sent
//!   while the link was down is lost and counted by the learner.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::ipc::{iox, MsgPublisher, MsgSubscriber, RunIpc, UpdateConnections};
use cdp_shared::network::NetworkConfig;
use cdp_shared::runtime::{stop_requested, ProcessSettings};
use cdp_shared::wire::{BatchHeader, BatchLayout, LogRecord, PolicyHeader, PROTOCOL_VERSION};
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;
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

/// The streams that cross, each in one direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stream {
    Transitions,
    Labels,
    Status,
    Events,
    Policy,
    Control,
    Queries,
}

impl Stream {
    const ALL: [Stream; 7] = [Stream::Transitions, Stream::Labels, Stream::Status, Stream::Events, Stream::Policy, Stream::Control, Stream::Queries];

    fn name(self) -> &'static str {
        match self {
            Stream::Transitions => "transitions",
            Stream::Labels => "labels",
            Stream::Status => "status",
            Stream::Events => "events",
            Stream::Policy => "policy",
            Stream::Control => "control",
            Stream::Queries => "queries",
        }
    }

    /// Written by the hub's processes (else by the spokes').
    fn from_hub(self) -> bool {
        matches!(self, Stream::Policy | Stream::Control | Stream::Queries)
    }

    /// Only its newest message matters to a host that joins late.
    fn newest_matters(self) -> bool {
        matches!(self, Stream::Policy | Stream::Control)
    }
}

/// The Zenoh keys of one run and protocol version.
pub(crate) struct Keys {
    run: String,
}

impl Keys {
    pub(crate) fn new(run: &str) -> Self {
        Self { run: run.to_string() }
    }

    fn stream(&self, s: Stream) -> String {
        format!("cdp/{}/v{PROTOCOL_VERSION}/{}", self.run, s.name())
    }

    /// The hub answers queries here with its resolved configuration.
    fn config(&self) -> String {
        format!("cdp/{}/v{PROTOCOL_VERSION}/config", self.run)
    }

    /// A host's liveliness token.
    fn host(&self, side: Side, name: &str) -> String {
        format!("cdp/{}/v{PROTOCOL_VERSION}/host/{}/{name}", self.run, side.name())
    }

    /// Every host token of every run and version (to name the foreign ones).
    fn any_host() -> &'static str {
        "cdp/*/*/host/*/*"
    }
}

/// A host token's parts: (run, version, side, name).
fn parse_host(key: &str) -> Option<(&str, &str, &str, &str)> {
    let mut p = key.split('/');
    match (p.next(), p.next(), p.next(), p.next(), p.next(), p.next(), p.next()) {
        (Some("cdp"), Some(run), Some(v), Some("host"), Some(side), Some(name), None) => Some((run, v, side, name)),
        _ => None,
    }
}

/// The Zenoh session of one host: peer mode, no scouting (only the
/// configured endpoints), user/password authentication when a password is set.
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
    // A blocked publisher waits for its peer as long as it takes (a learner in
    // a long round): closing the link would lose what is queued. (A day, in
    // microseconds; zenoh's "forever", -1, overflows its clock.)
    set(&mut c, "transport/link/tx/queue/congestion_control/block/wait_before_close", "86400000000".into())?;
    if let Some(password) = password {
        write_private(dictionary, &format!("{}:{password}\n", net.user))?;
        set(&mut c, "transport/auth/usrpwd/user", serde_json::to_string(&net.user)?)?;
        set(&mut c, "transport/auth/usrpwd/password", serde_json::to_string(password)?)?;
        set(&mut c, "transport/auth/usrpwd/dictionary_file", serde_json::to_string(&dictionary.display().to_string())?)?;
    }
    let endpoint = if side == Side::Hub { net.listen_endpoint() } else { net.hub.as_str() };
    zenoh::open(c).wait().map_err(|e| anyhow!("opening the Zenoh session ({} at {endpoint}): {e}", side.name()))
}

/// Write `text` to a new file only its owner can read.
fn write_private(path: &Path, text: &str) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path).with_context(|| format!("creating {}", path.display()))?;
    f.write_all(text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Local end of a stream that leaves this host.
enum Outgoing {
    Batches(cdp_shared::ipc::BatchSubscriber),
    Policy(cdp_shared::ipc::PolicySubscriber),
    Messages(MsgSubscriber),
}

/// Local end of a stream that arrives on this host.
enum Incoming {
    Batches(cdp_shared::ipc::BatchPublisher),
    Policy(cdp_shared::ipc::PolicyPublisher),
    Messages(MsgPublisher),
}

/// Is `bytes` a control message that ends the run?
fn says_stop(stream: Stream, bytes: &[u8]) -> bool {
    stream == Stream::Control && cdp_shared::wire::decode::<cdp_shared::wire::Control>(bytes).is_ok_and(|c| c.stop)
}

struct Out {
    stream: Stream,
    local: Outgoing,
    remote: zenoh::pubsub::Publisher<'static>,
    /// The newest message, for hosts that join later (policy, control).
    newest: Option<Vec<u8>>,
    sent: u64,
    /// The learner's last word passed.
    stopped: bool,
}

struct In {
    stream: Stream,
    remote: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    local: Incoming,
    received: u64,
    /// The learner's last word passed.
    stopped: bool,
}

impl Out {
    /// Forward what waits locally, at most [`TURN`] messages.
    fn pump(&mut self) -> Result<usize> {
        let mut n = 0;
        while n < TURN {
            let bytes = match &self.local {
                Outgoing::Batches(s) => s.receive().map_err(iox)?.map(|m| m.user_header().record(m.payload())),
                Outgoing::Policy(s) => s.receive().map_err(iox)?.map(|m| m.user_header().record(m.payload())),
                Outgoing::Messages(s) => s.receive().map_err(iox)?.map(|m| m.payload().to_vec()),
            };
            let Some(bytes) = bytes else { return Ok(n) };
            if self.stream.newest_matters() {
                self.newest = Some(bytes.clone());
            }
            self.stopped |= says_stop(self.stream, &bytes);
            self.remote.put(bytes).wait().map_err(|e| anyhow!("sending {} over Zenoh: {e}", self.stream.name()))?;
            self.sent += 1;
            n += 1;
        }
        Ok(n)
    }

    /// Send the newest message again (a host joined).
    fn repeat_newest(&mut self) -> Result<()> {
        if let Some(bytes) = &self.newest {
            self.remote.put(bytes.clone()).wait().map_err(|e| anyhow!("repeating {} over Zenoh: {e}", self.stream.name()))?;
        }
        Ok(())
    }
}

impl In {
    /// Publish locally what arrived.
    fn pump(&mut self) -> Result<usize> {
        // A process that subscribed since gets the service's history (the
        // newest policy and control) only when its publisher connects to it.
        let connected = match &self.local {
            Incoming::Batches(p) => p.update_connections(),
            Incoming::Policy(p) => p.update_connections(),
            Incoming::Messages(p) => p.update_connections(),
        };
        connected.map_err(iox).with_context(|| format!("connecting {} to new local subscribers", self.stream.name()))?;
        let mut n = 0;
        while n < TURN {
            let Some(sample) = self.remote.try_recv().map_err(|e| anyhow!("receiving {} from Zenoh: {e}", self.stream.name()))? else { break };
            let bytes = sample.payload().to_bytes();
            let what = || format!("a {} message from another host", self.stream.name());
            self.stopped |= says_stop(self.stream, &bytes);
            match &self.local {
                Incoming::Batches(p) => {
                    let (h, words) = BatchHeader::split_record(&bytes).with_context(what)?;
                    let mut m = p.loan_slice_uninit(words.len()).map_err(iox).with_context(what)?.write_from_slice(&words);
                    *m.user_header_mut() = h;
                    m.send().map_err(iox).with_context(what)?;
                }
                Incoming::Policy(p) => {
                    let (h, words) = PolicyHeader::split_record(&bytes).with_context(what)?;
                    let mut m = p.loan_slice_uninit(words.len()).map_err(iox).with_context(what)?.write_from_slice(&words);
                    *m.user_header_mut() = h;
                    m.send().map_err(iox).with_context(what)?;
                }
                Incoming::Messages(p) => cdp_shared::ipc::send_bytes(p, &bytes).with_context(what)?,
            }
            self.received += 1;
            n += 1;
        }
        Ok(n)
    }
}

/// Messages one stream moves per loop turn at most, so that a stream in
/// flood (transitions) never starves the others (queries, control).
const TURN: usize = 64;

/// How long a bridge keeps carrying after the learner's stop.
const LINGER: Duration = Duration::from_secs(2);

/// What `cdp bridge` was asked.
#[derive(Debug, Clone)]
pub struct BridgeArgs {
    pub config: PathBuf,
    pub run_id: String,
    pub side: Side,
    /// This host's name in the other hosts' logs.
    pub host: String,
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
    let text = std::fs::read_to_string(&args.config).with_context(|| format!("reading the run configuration {}", args.config.display()))?;
    let settings = ProcessSettings::from_toml(&text, &args.config.display().to_string())?;
    let net = &settings.network;
    if !net.enabled() {
        bail!("{} has no [network] hub: this run stays on one host and needs no bridge", args.config.display());
    }
    if args.host.is_empty() || args.host.contains(['/', '*', '$', '#', '?']) {
        bail!("host name {:?} must be non-empty, without / * $ # ?", args.host);
    }
    let password = net.password()?;
    let dictionary = std::env::temp_dir().join(format!("cdp-bridge-{}", std::process::id())).join("users");
    let session = open_session(net, args.side, password.as_deref(), &dictionary);
    let _ = std::fs::remove_dir_all(dictionary.parent().expect("a file in a folder"));
    let session = session?;
    let keys = Keys::new(&args.run_id);
    if args.side == Side::Spoke {
        check_hub_config(&session, &keys, &text, net)?;
    }

    // Our own services first, with the run's sizes and protocol attribute.
    let ipc = RunIpc::new(&args.run_id)?;
    let node = ipc.node(&format!("bridge-{}", args.side.name()))?;
    let spec = settings.env.spec().context("the run's env shapes")?;
    let words = BatchLayout { count: settings.runtime.batch_transitions(), obs: spec.obs_dim, act: spec.act_dim, state: spec.state_dim }.words();
    let qos = settings.runtime.qos(words, 1 << 16);
    let mut outs = Vec::new();
    let mut ins = Vec::new();
    for stream in Stream::ALL {
        let leaves = stream.from_hub() == (args.side == Side::Hub);
        let key = keys.stream(stream);
        if leaves {
            let local = match stream {
                Stream::Transitions => Outgoing::Batches(ipc.transitions(&node, &qos)?.subscriber_builder().create().map_err(iox)?),
                Stream::Policy => Outgoing::Policy(ipc.policy(&node, &qos)?.subscriber_builder().create().map_err(iox)?),
                s => Outgoing::Messages(ipc.messages(&node, s.name(), &qos)?.subscriber_builder().create().map_err(iox)?),
            };
            let congestion = if stream == Stream::Transitions && qos.backpressure == cdp_shared::ipc::Backpressure::DropOldest {
                CongestionControl::Drop
            } else {
                CongestionControl::Block
            };
            let remote = session
                .declare_publisher(key.clone())
                .congestion_control(congestion)
                .wait()
                .map_err(|e| anyhow!("declaring the Zenoh publisher {key}: {e}"))?;
            outs.push(Out { stream, local, remote, newest: None, sent: 0, stopped: false });
        } else {
            let local = match stream {
                Stream::Transitions => Incoming::Batches(ipc.batch_publisher(&ipc.transitions(&node, &qos)?, &qos)?),
                Stream::Policy => Incoming::Policy(ipc.policy_publisher(&ipc.policy(&node, &qos)?, &qos)?),
                s => Incoming::Messages(ipc.message_publisher(&ipc.messages(&node, s.name(), &qos)?)?),
            };
            let remote = session
                .declare_subscriber(key.clone())
                .with(FifoChannel::new(256))
                .wait()
                .map_err(|e| anyhow!("declaring the Zenoh subscriber {key}: {e}"))?;
            ins.push(In { stream, remote, local, received: 0, stopped: false });
        }
    }

    // The hub answers with its configuration; a spoke compares it with its own.
    let _config_queryable = match args.side {
        Side::Hub => {
            let text = text.clone();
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
    let hosts = session
        .liveliness()
        .declare_subscriber(Keys::any_host())
        .history(true)
        .with(FifoChannel::new(256))
        .wait()
        .map_err(|e| anyhow!("watching the hosts' liveliness: {e}"))?;
    let _token = session
        .liveliness()
        .declare_token(keys.host(args.side, &args.host))
        .wait()
        .map_err(|e| anyhow!("declaring this host's liveliness token: {e}"))?;
    tracing::info!(run = %args.run_id, side = args.side.name(), host = %args.host, endpoint = %if args.side == Side::Hub { net.listen_endpoint() } else { &net.hub }, "bridge up");

    let mut joined: BTreeMap<String, Instant> = BTreeMap::new();
    let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(2));
    let mut last_report = Instant::now();
    let mut stop_seen: Option<Instant> = None;
    while !stop_requested() {
        // The run is over: carry the last statuses for a moment, then end.
        if stop_seen.is_some_and(|t| t.elapsed() > LINGER) {
            break;
        }
        if stop_seen.is_none() && (outs.iter().any(|o| o.stopped) || ins.iter().any(|i| i.stopped)) {
            stop_seen = Some(Instant::now());
        }
        let mut moved = 0;
        for o in outs.iter_mut() {
            moved += o.pump()?;
        }
        for i in ins.iter_mut() {
            moved += i.pump()?;
        }
        while let Some(s) = hosts.try_recv().map_err(|e| anyhow!("host liveliness: {e}"))? {
            moved += 1;
            let key = s.key_expr().as_str().to_string();
            let Some((run, version, side, name)) = parse_host(&key) else { continue };
            if run != args.run_id || version != format!("v{PROTOCOL_VERSION}") {
                if s.kind() == SampleKind::Put {
                    tracing::error!(
                        host = name,
                        "refused a {side} of run {run:?} protocol {version}: this bridge serves run {:?} protocol v{PROTOCOL_VERSION}; nothing of it crosses",
                        args.run_id
                    );
                }
                continue;
            }
            if side == args.side.name() && name == args.host {
                continue;
            }
            match s.kind() {
                SampleKind::Put => {
                    tracing::info!(host = name, side, "a host joined the run");
                    joined.insert(key, Instant::now());
                    // History does not cross hosts: the newcomer gets the newest policy and control now.
                    for o in outs.iter_mut() {
                        o.repeat_newest()?;
                    }
                }
                SampleKind::Delete => {
                    tracing::warn!(host = name, side, "a host left the run (or its link is down)");
                    joined.remove(&key);
                }
            }
        }
        if last_report.elapsed() > Duration::from_secs(10) {
            let sent: Vec<String> = outs.iter().map(|o| format!("{} {}", o.stream.name(), o.sent)).collect();
            let received: Vec<String> = ins.iter().map(|i| format!("{} {}", i.stream.name(), i.received)).collect();
            tracing::info!(hosts = joined.len(), sent = %sent.join(", "), received = %received.join(", "), "bridge traffic");
            last_report = Instant::now();
        }
        idle.turn(moved > 0);
    }
    tracing::info!("bridge stopped");
    Ok(())
}

/// A spoke joins only a hub that runs the same configuration (same protocol
/// version: the key carries it). Waits up to `network.host_timeout` for the hub.
fn check_hub_config(session: &zenoh::Session, keys: &Keys, ours: &str, net: &NetworkConfig) -> Result<()> {
    let start = Instant::now();
    loop {
        let replies = session.get(keys.config()).timeout(Duration::from_secs(2)).wait().map_err(|e| anyhow!("asking the hub for its configuration: {e}"))?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                let theirs = sample.payload().try_to_string().map_err(|e| anyhow!("the hub's configuration is not text: {e}"))?;
                if theirs != ours {
                    bail!("the hub runs another configuration than this host: {}", first_difference(&theirs, ours));
                }
                return Ok(());
            }
        }
        if stop_requested() {
            bail!("stopped while waiting for the hub");
        }
        if start.elapsed().as_secs_f64() > net.host_timeout {
            bail!(
                "no hub of this run (protocol v{PROTOCOL_VERSION}) answered at {} within {} s (network.host_timeout): is `cdp run` up there, \
                 with the same --run-id, password and cdp version?",
                net.hub,
                net.host_timeout
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The first line where two configurations differ.
fn first_difference(hub: &str, here: &str) -> String {
    let (h, o): (Vec<&str>, Vec<&str>) = (hub.lines().collect(), here.lines().collect());
    for i in 0..h.len().max(o.len()) {
        let (a, b) = (h.get(i).copied().unwrap_or("<end>"), o.get(i).copied().unwrap_or("<end>"));
        if a != b {
            return format!("line {}: hub {a:?}, here {b:?}", i + 1);
        }
    }
    "they differ".into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_tokens_name_run_version_side_and_host() {
        let k = Keys::new("r1");
        assert_eq!(parse_host(&k.host(Side::Spoke, "box")), Some(("r1", &*format!("v{PROTOCOL_VERSION}"), "spoke", "box")));
        assert_eq!(parse_host("cdp/r1/v5/transitions"), None);
    }

    /// What the processes of a spoke write goes up; what the learner writes comes down.
    #[test]
    fn streams_cross_towards_their_readers() {
        let up: Vec<&str> = Stream::ALL.iter().filter(|s| !s.from_hub()).map(|s| s.name()).collect();
        assert_eq!(up, ["transitions", "labels", "status", "events"]);
        let newest: Vec<&str> = Stream::ALL.iter().filter(|s| s.newest_matters()).map(|s| s.name()).collect();
        assert_eq!(newest, ["policy", "control"], "what a late joiner needs at once");
    }

    #[test]
    fn differences_are_named_by_line() {
        assert_eq!(first_difference("a\nb\n", "a\nc\n"), "line 2: hub \"b\", here \"c\"");
        assert_eq!(first_difference("a", "a\nx"), "line 2: hub \"<end>\", here \"x\"");
    }
}
