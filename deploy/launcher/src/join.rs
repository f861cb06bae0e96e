//! `cdp join`: this host's part of a run whose learner runs elsewhere.
//!
//! ```text
//! resolve (schema)    -> OUT/config.toml (must equal the hub's: the bridge checks)
//! start  cdp bridge --side spoke --actors IDS, and wait until it has joined the
//!        hub and the hub granted it every id (refused: another host runs one; exit)
//! start  cdp-actor run for each actor id of this host, at its granted incarnation,
//!        cdp-labeler run if asked
//! loop:  a process fails -> restart it (runtime.max_restarts; the bridge
//!                           restarts while the run lives, unless it keeps failing at once)
//!        every actor and the labeler finished (the learner said stop) -> stop the bridge, exit 0
//!        Ctrl-C -> SIGTERM to all
//! ```

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::RunIpc;
use cdp_shared::runtime::{stop_requested, ProcessSettings};

use crate::procs::{self, actor_proc, labeler_proc, stop_all, Proc, Role};

/// What `cdp join` was asked.
#[derive(Debug, Clone)]
pub struct JoinArgs {
    pub config: PathBuf,
    pub run_id: String,
    pub out: PathBuf,
    pub sets: Vec<String>,
    /// Actor ids to run here; `None`: those of `network.remote_actors`
    /// (unless only the labeler was asked for).
    pub actors: Option<Vec<usize>>,
    /// Run the labeler here; default `network.remote_labeler` when no actors were named.
    pub labeler: bool,
    /// The labeler serves a person on the web page at this address.
    pub human: Option<String>,
}

/// Which actor ids and whether the labeler run on this host.
fn parts(args: &JoinArgs, settings: &ProcessSettings) -> Result<(Vec<usize>, bool)> {
    let net = &settings.network;
    let (actors, labeler) = match (&args.actors, args.labeler) {
        (Some(a), l) => (a.clone(), l),
        (None, true) => (vec![], true),
        (None, false) => (net.remote_actors.clone(), net.remote_labeler),
    };
    for a in &actors {
        if !net.remote_actors.contains(a) {
            bail!(
                "actor {a} is not in network.remote_actors {:?}: the learner's host runs it itself (the same file must list it there on every host)",
                net.remote_actors
            );
        }
    }
    if labeler && !net.remote_labeler {
        bail!("--labeler, but network.remote_labeler is false: the learner's host runs the labeler itself");
    }
    if actors.is_empty() && !labeler {
        bail!("nothing to run here: network.remote_actors is empty and network.remote_labeler is false (or name --actors / --labeler)");
    }
    Ok((actors, labeler))
}

pub fn run(args: JoinArgs) -> Result<()> {
    cdp_shared::runtime::install_stop_signals();
    let started = Instant::now();
    let out = args.out.clone();
    std::fs::create_dir_all(out.join("logs")).map_err(|e| anyhow::anyhow!("creating {}: {e}", out.join("logs").display()))?;
    let (config, settings) = procs::resolve_config(&args.config, &args.sets, &out)?;
    if !settings.network.enabled() {
        bail!("{} has no [network] hub: nothing to join (set network.hub to the learner's host, tcp/HOST:PORT)", args.config.display());
    }
    cdp_shared::ipc::check_run_id(&args.run_id)?;
    // This host's iceoryx2 files of the run go on every way out, a failed start too
    // (declared before the processes' nodes exist; it removes nothing while one lives).
    let _files = cdp_shared::ipc::RunFilesGuard(args.run_id.clone());
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend(["--config".into(), config.display().to_string(), "--run-id".into(), args.run_id.clone()]);
        v
    };
    let mut procs = start_parts(&args, &settings, &common)?;
    let result = watch(&mut procs, &settings, &out);
    stop_all(&mut procs, Duration::from_secs(3))?;
    result?;
    tracing::info!(seconds = started.elapsed().as_secs_f64(), "this host's part of the run finished");
    Ok(())
}

/// Start this host's part: the bridge first (which claims the actor ids from
/// the hub, waited for), then the labeler and each actor at the incarnation
/// the hub granted it.
fn start_parts(args: &JoinArgs, settings: &ProcessSettings, common: &dyn Fn(&[&str]) -> Vec<String>) -> Result<Vec<Proc>> {
    let out = &args.out;
    let (actors, labeler) = parts(args, settings)?;
    let host = cdp_bridge::host_name();
    let grants_file = out.join("grants.json");
    let _ = std::fs::remove_file(&grants_file);
    let mut bridge_args = [common(&["bridge", "--side", "spoke"]), vec!["--host".into(), host.clone()]].concat();
    if !actors.is_empty() {
        let ids: Vec<String> = actors.iter().map(usize::to_string).collect();
        bridge_args.extend(["--actors".into(), ids.join(","), "--grants".into(), grants_file.display().to_string()]);
    }
    if labeler {
        bridge_args.push("--labeler".into());
    }
    let mut procs = vec![Proc::new(Role::Bridge, bridge_args, true)];
    procs[0].start(out)?;
    wait_for_bridge(&mut procs[0], &args.run_id, out, settings.network.host_timeout)?;
    let grants: std::collections::BTreeMap<u32, u32> = if actors.is_empty() {
        Default::default()
    } else {
        let text = std::fs::read_to_string(&grants_file).with_context(|| format!("reading the incarnations the hub granted ({})", grants_file.display()))?;
        serde_json::from_str(&text).with_context(|| format!("reading {}", grants_file.display()))?
    };
    if labeler {
        procs.push(labeler_proc(common, args.human.as_deref()));
    }
    for &a in &actors {
        let mut p = actor_proc(common, a);
        p.first_incarnation = *grants.get(&(a as u32)).with_context(|| format!("the hub granted no incarnation for actor {a} ({})", grants_file.display()))?;
        procs.push(p);
    }
    for p in procs[1..].iter_mut() {
        p.start(out)?;
    }
    tracing::info!(run = %args.run_id, host = %host, hub = %settings.network.hub, ?actors, labeler, "joined; logs in {}", out.join("logs").display());
    Ok(procs)
}

/// Watch this host's processes until the learner's stop has reached all of
/// them (Ok), one fails past its restarts, the bridge gives up, or a stop
/// signal. `procs[0]` is the bridge.
fn watch(procs: &mut [Proc], settings: &ProcessSettings, out: &std::path::Path) -> Result<()> {
    let mut bridge = BridgeRestarts { started: Instant::now(), quick_failures: 0 };
    loop {
        if stop_requested() {
            bail!("interrupted");
        }
        for p in procs.iter_mut() {
            let Some(exit) = p.poll()? else { continue };
            if exit.success() {
                tracing::info!(name = %p.name(), "finished");
            } else if p.role() == Role::Bridge {
                bridge.ended(p, exit, settings, out)?;
            } else {
                p.restart_or_fail(exit, settings.runtime.max_restarts, out)?;
            }
        }
        // The learner's stop reached every process of this host.
        if procs[1..].iter().all(|p| !p.running()) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// When this host's bridge last started, and how often in a row it failed soon after.
struct BridgeRestarts {
    started: Instant,
    quick_failures: usize,
}

impl BridgeRestarts {
    /// The bridge ended with a failure: the hub refused an actor id or stayed
    /// away (this host stops), else a link's trouble (it starts again, without
    /// using up runtime.max_restarts, unless it keeps failing as it starts).
    fn ended(&mut self, p: &mut Proc, exit: std::process::ExitStatus, settings: &ProcessSettings, out: &std::path::Path) -> Result<()> {
        if exit.code() == Some(cdp_bridge::OWNED_ELSEWHERE) {
            bail!(
                "the hub refused this host one of its actor ids (another host runs it, or the hub took it over while this host was away); \
                 this host's processes are stopped so that no actor runs twice. The end of {}:\n{}",
                p.log_path(out).display(),
                p.log_tail(out, 10)
            );
        }
        if exit.code() == Some(cdp_bridge::HUB_GONE) {
            bail!(
                "the hub {} stayed unreachable longer than network.host_timeout ({} s); this host's processes are stopped. The end of {}:\n{}",
                settings.network.hub,
                settings.network.host_timeout,
                p.log_path(out).display(),
                p.log_tail(out, 10)
            );
        }
        self.quick_failures = if self.started.elapsed() < BRIDGE_QUICK_FAILURE { self.quick_failures + 1 } else { 1 };
        if self.quick_failures > BRIDGE_QUICK_FAILURES {
            bail!(
                "the bridge failed {} times within {} s of its start ({}); the end of {}:\n{}",
                self.quick_failures,
                BRIDGE_QUICK_FAILURE.as_secs(),
                procs::describe(exit),
                p.log_path(out).display(),
                p.log_tail(out, 10)
            );
        }
        tracing::warn!(how = %procs::describe(exit), "the bridge ended; starting it again (see {})", p.log_path(out).display());
        std::thread::sleep(Duration::from_secs(1));
        p.start(out)?;
        self.started = Instant::now();
        Ok(())
    }
}

/// A bridge that ends this soon after its start failed at once...
const BRIDGE_QUICK_FAILURE: Duration = Duration::from_secs(10);
/// ... and after this many such failures in a row, the host gives up.
const BRIDGE_QUICK_FAILURES: usize = 5;

/// Wait until the bridge has checked the hub and opened this host's services
/// (its node appears), so the processes started next find them.
fn wait_for_bridge(bridge: &mut Proc, run_id: &str, out: &std::path::Path, host_timeout: f64) -> Result<()> {
    let ipc = RunIpc::new(run_id)?;
    let start = Instant::now();
    loop {
        if ipc.live_nodes()?.iter().any(|(name, _)| name == "bridge-spoke") {
            return Ok(());
        }
        if let Some(exit) = bridge.poll()? {
            if exit.code() == Some(cdp_bridge::OWNED_ELSEWHERE) {
                bail!(
                    "the hub refused this host an actor id: another host runs it (so starting it here would run it twice). The end of {}:\n{}",
                    bridge.log_path(out).display(),
                    bridge.log_tail(out, 5)
                );
            }
            bail!("the bridge could not join the hub ({}); the end of {}:\n{}", procs::describe(exit), bridge.log_path(out).display(), bridge.log_tail(out, 15));
        }
        if stop_requested() {
            bail!("interrupted while joining");
        }
        // The hub's answer (host_timeout), then the claims, which wait out an id's last owner (host_timeout + slack).
        let limit = 2.0 * host_timeout + cdp_bridge::owners::TAKEOVER_SLACK_S + 30.0;
        if start.elapsed().as_secs_f64() > limit {
            bridge.signal(libc::SIGKILL);
            bail!("the bridge did not join the hub within {limit:.0} s; see {}", bridge.log_path(out).display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
