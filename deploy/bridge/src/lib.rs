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
//!
//! The code, by concern: `certs.rs` (`cdp certs`: the run's certificate
//! authority and host certificates for mutual TLS), `keys.rs` (the key space and token names),
//! `session.rs` (one Zenoh session from opening to end, and its main loop),
//! `pumps.rs` (the stream threads and the lanes' credit), `liveliness.rs`
//! (hosts, beats, actor claims and owners' tokens), `owners.rs` (the hub's
//! book of who runs which actor id), `farewell.rs` (the spokes that must
//! hear the stop).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::{Qos, RunIpc};
use cdp_shared::runtime::ProcessSettings;
use cdp_shared::wire::BatchLayout;

pub mod certs;
mod farewell;
mod keys;
mod liveliness;
pub mod owners;
mod pumps;
mod session;

use liveliness::Beats;
use session::SessionEnd;

/// Which host this bridge serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Side {
    /// The learner's host: listens.
    Hub,
    /// Another host (actors, the labeler): connects to the hub.
    Spoke,
}

impl Side {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Side::Hub => "hub",
            Side::Spoke => "spoke",
        }
    }
}

/// The exit status of a spoke's bridge whose hub stayed away longer than
/// `network.host_timeout`: `cdp join` then stops this host's processes.
pub const HUB_GONE: i32 = 3;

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
    let _files = cdp_shared::ipc::run_files_guard_if_alone(&args.run_id);
    // The hub's book of actor owners outlives its sessions.
    let grace = Duration::from_secs_f64(net.host_timeout + owners::TAKEOVER_SLACK_S);
    let book = if args.restarted {
        owners::OwnerBook::after_restart(&args.host, grace, &net.remote_actors.iter().map(|&a| a as u32).collect::<Vec<_>>(), Instant::now())
    } else {
        owners::OwnerBook::new(&args.host, grace)
    };
    let carrying = Arc::new(AtomicBool::new(false));
    if args.side == Side::Spoke && !args.actors.is_empty() && settings.runtime.backpressure == cdp_shared::ipc::Backpressure::Block {
        hold_transitions(&args.run_id, run_qos(&settings)?, carrying.clone())?;
    }
    let bridge = Bridge { args, settings, text, password, beats: Arc::new(Beats::new()), book: Arc::new(Mutex::new(book)), carrying };
    let mut redials = 0;
    loop {
        match session::run(&bridge, redials) {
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

/// What a bridge keeps across its sessions.
struct Bridge {
    args: BridgeArgs,
    settings: ProcessSettings,
    /// The resolved configuration's text (the hub answers with it; a spoke compares).
    text: String,
    password: Option<String>,
    /// A spoke: the hub's beats.
    beats: Arc<Beats>,
    /// The hub: who runs which remote actor id.
    book: Arc<Mutex<owners::OwnerBook>>,
    /// A spoke: a session carries this host's transitions now (`hold_transitions`).
    carrying: Arc<AtomicBool>,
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

/// An error kind a caller tells apart (`anyhow::Error::is`), carrying its message.
macro_rules! error_kind {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug)]
        pub(crate) struct $name(String);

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

error_kind!(
    /// The hub refused an actor id: another host runs it.
    OwnedElsewhere
);

/// The exit status of a spoke's bridge refused one of its actor ids: `cdp
/// join` stops (another host runs it; starting it here would run it twice).
pub const OWNED_ELSEWHERE: i32 = 4;
