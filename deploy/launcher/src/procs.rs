//! Child processes: finding the other cdp binaries, starting them with
//! their role's arguments and priority, restarting them, stopping them, and
//! the configuration every one of them reads.
//!
//! The launcher never links the actors, learner or labeler: it runs their
//! binaries, which sit beside its own in the build's output folder.

use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::SUPERVISOR_ENV;
use cdp_shared::runtime::ProcessSettings;
use serde::Serialize;

/// The path of the cdp binary `name` (`cdp-actor`, `cdp-learner`, ...):
/// `$CDP_BIN_DIR/name` if that is set, else beside the running `cdp`.
pub fn binary(name: &str) -> Result<PathBuf> {
    let dir = match std::env::var_os("CDP_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => std::env::current_exe()
            .context("finding the running cdp binary")?
            .parent()
            .context("the cdp binary has no parent folder")?
            .to_path_buf(),
    };
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "{name} not found at {} (build every binary with `cargo build --release --workspace`, \
             or set CDP_BIN_DIR to the folder that holds them)",
            path.display()
        );
    }
    Ok(path)
}

/// A command for binary `name` whose stderr (its log) goes to ours and whose
/// stdout is captured.
pub fn command(name: &str) -> Result<Command> {
    let mut cmd = Command::new(binary(name)?);
    cmd.stdout(Stdio::piped()).stderr(Stdio::inherit()).stdin(Stdio::null());
    Ok(cmd)
}

/// What a child process is: its binary, its name, how it restarts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Role {
    /// `cdp record`: restarted into the log's next segment.
    Recorder,
    /// `cdp bridge`: the run's streams to other hosts.
    Bridge,
    /// `cdp-learner serve`: restarted from its checkpoint and query journal.
    Learner,
    /// `cdp-labeler run`.
    Labeler,
    /// `cdp-actor run --actor N`: restarted as its next incarnation.
    Actor(usize),
}

impl Role {
    fn binary(self) -> &'static str {
        match self {
            Role::Recorder | Role::Bridge => "cdp",
            Role::Learner => "cdp-learner",
            Role::Labeler => "cdp-labeler",
            Role::Actor(_) => "cdp-actor",
        }
    }

    /// Its name in the logs (OUT/logs/NAME.log) and in processes.json.
    pub(crate) fn name(self) -> String {
        match self {
            Role::Recorder => "recorder".into(),
            Role::Bridge => "bridge".into(),
            Role::Learner => "learner".into(),
            Role::Labeler => "labeler".into(),
            Role::Actor(a) => format!("actor-{a}"),
        }
    }

    /// Runs at [`HELPER_NICE`].
    fn helper(self) -> bool {
        matches!(self, Role::Recorder | Role::Bridge | Role::Actor(_))
    }
}

/// The exit status of a process whose command line was refused (clap's).
const USAGE_ERROR: i32 = 2;

/// One child process and its history.
#[derive(Debug, Serialize)]
pub(crate) struct Proc {
    pub(crate) name: String,
    #[serde(skip)]
    child: Option<Child>,
    pids: Vec<u32>,
    restarts: usize,
    /// How each incarnation ended.
    exits: Vec<String>,
    /// The last status message it sent (rates, counters), if any.
    pub(crate) last_status: Option<serde_json::Value>,
    #[serde(skip)]
    args: Vec<String>,
    #[serde(skip)]
    role: Role,
    #[serde(skip)]
    restartable: bool,
    /// What the last incarnation printed on stdout (the learner's table).
    #[serde(skip)]
    stdout: String,
    /// Its first incarnation number (an actor taken over from a silent host
    /// counts on from the incarnations that host ran).
    #[serde(skip_serializing_if = "is_zero")]
    pub(crate) first_incarnation: u32,
    /// Started here in place of a host that went silent (`network.host_timeout`).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub(crate) taken_over: bool,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

pub(crate) fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// The niceness of the actors and the recorder. The learner is the run's
/// bottleneck, two OpenMP threads meeting at a barrier after each kernel: a
/// wake-up of another process that preempts one of them stalls both. At +10
/// the scheduler weighs a helper at a tenth of the learner, so its wake-ups
/// rarely preempt; a helper that needs a core (MuJoCo actors) still gets
/// every core the learner leaves (`learner/src/threads.rs`). The labeler
/// keeps the learner's priority: it serves a person, wakes rarely, and must
/// be up before the first queries can expire.
pub(crate) const HELPER_NICE: libc::c_int = 10;

/// Raise `pid`'s niceness by `by` (best effort: a failure is logged, the run goes on).
fn lower_priority(pid: u32, by: libc::c_int) {
    // SAFETY: getpriority/setpriority(2) on a pid we just started; no memory is shared.
    let rc = unsafe {
        let now = libc::getpriority(libc::PRIO_PROCESS, pid as libc::id_t);
        libc::setpriority(libc::PRIO_PROCESS, pid as libc::id_t, (now + by).min(19))
    };
    if rc != 0 {
        tracing::warn!(pid, error = %std::io::Error::last_os_error(), "could not lower the priority of a helper process");
    }
}

impl Proc {
    /// A process `name` (its log is OUT/logs/NAME.log) running `binary args`, not started yet.
    pub(crate) fn new(role: Role, args: Vec<String>, restartable: bool) -> Self {
        Self {
            name: role.name(),
            child: None,
            pids: vec![],
            restarts: 0,
            exits: vec![],
            last_status: None,
            args,
            role,
            restartable,
            stdout: String::new(),
            first_incarnation: 0,
            taken_over: false,
        }
    }

    pub(crate) fn log_path(&self, out: &Path) -> PathBuf {
        out.join("logs").join(format!("{}.log", self.name))
    }

    pub(crate) fn start(&mut self, out: &Path) -> Result<()> {
        let log = File::options().create(true).append(true).open(self.log_path(out)).with_context(|| format!("opening {}", self.log_path(out).display()))?;
        let mut args = self.args.clone();
        if matches!(self.role, Role::Actor(_)) {
            args.extend(["--incarnation".into(), (self.first_incarnation as usize + self.restarts).to_string()]);
        }
        if self.role == Role::Recorder && self.restarts > 0 {
            // The log continues in its next segment (run.N.mcap); readers take them as one.
            args.extend(["--segment".into(), self.restarts.to_string()]);
        }
        if self.role == Role::Bridge && self.restarts > 0 {
            // Its book of actor owners went with the process that failed (bridge/owners.rs).
            args.push("--restarted".into());
        }
        if self.role == Role::Learner && self.restarts > 0 {
            // Continue from its checkpoint and query journal (learner/src/serve.rs).
            args.extend(["--restart".into(), "--incarnation".into(), self.restarts.to_string()]);
        }
        let child = Command::new(binary(self.role.binary())?)
            .args(&args)
            .env(SUPERVISOR_ENV, std::process::id().to_string())
            .stdin(Stdio::null())
            .stdout(if self.role == Role::Learner { Stdio::piped() } else { Stdio::null() })
            .stderr(log)
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", self.name))?;
        if self.role.helper() {
            lower_priority(child.id(), HELPER_NICE);
        }
        tracing::debug!(name = %self.name, pid = child.id(), "started");
        self.pids.push(child.id());
        self.child = Some(child);
        Ok(())
    }

    pub(crate) fn signal(&self, sig: libc::c_int) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on a pid we started and have not reaped.
            unsafe {
                libc::kill(c.id() as libc::pid_t, sig);
            }
        }
    }

    /// Reap the child if it ended (then it is no longer running).
    pub(crate) fn poll(&mut self) -> Result<Option<ExitStatus>> {
        let Some(c) = self.child.as_mut() else { return Ok(None) };
        let status = c.try_wait().with_context(|| format!("waiting for {}", self.name))?;
        if let Some(s) = status {
            self.exits.push(describe(s));
            if let Some(mut o) = c.stdout.take() {
                use std::io::Read;
                self.stdout.clear();
                let _ = o.read_to_string(&mut self.stdout);
            }
            self.child = None;
        }
        Ok(status)
    }

    /// After a failed `exit`: start it again if it may be restarted and has
    /// restarts left, else the error that ends the run (naming its log).
    pub(crate) fn restart_or_fail(&mut self, exit: ExitStatus, max_restarts: usize, out: &Path) -> Result<()> {
        if exit.code() == Some(USAGE_ERROR) {
            bail!(
                "{} refused its command line ({}): a usage error, not restarted (it would fail the same way); the end of {}:\n{}",
                self.name,
                describe(exit),
                self.log_path(out).display(),
                self.log_tail(out, 15)
            );
        }
        if self.restartable && self.restarts < max_restarts {
            self.restarts += 1;
            tracing::warn!(name = %self.name, how = %describe(exit), restart = self.restarts, "a process ended early; restarting it");
            return self.start(out);
        }
        bail!(
            "{} ended ({}) and was restarted {} times already; the end of {}:\n{}",
            self.name,
            describe(exit),
            self.restarts,
            self.log_path(out).display(),
            self.log_tail(out, 15)
        )
    }

    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    pub(crate) fn role(&self) -> Role {
        self.role
    }

    /// What the last incarnation printed on stdout (the learner's table).
    pub(crate) fn stdout(&self) -> &str {
        &self.stdout
    }

    pub(crate) fn running(&self) -> bool {
        self.child.is_some()
    }

    /// CPU seconds (user + system) the running incarnation has used;
    /// `None` when it is not running or /proc cannot tell.
    pub(crate) fn cpu_seconds(&self) -> Option<f64> {
        cdp_shared::runtime::cpu_seconds_of(self.child.as_ref()?.id())
    }

    /// The last lines of its log, for an error message.
    pub(crate) fn log_tail(&self, out: &Path, lines: usize) -> String {
        let text = std::fs::read_to_string(self.log_path(out)).unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }
}

/// The labeler process; `human`: served on the web page at this address.
pub(crate) fn labeler_proc(common: &dyn Fn(&[&str]) -> Vec<String>, human: Option<&str>) -> Proc {
    let mut args = common(&["run"]);
    if let Some(bind) = human {
        args.extend(["--human".into(), "--bind".into(), bind.to_string()]);
    }
    Proc::new(Role::Labeler, args, true)
}

/// Actor process `a`.
pub(crate) fn actor_proc(common: &dyn Fn(&[&str]) -> Vec<String>, a: usize) -> Proc {
    Proc::new(Role::Actor(a), [common(&["run"]), vec!["--actor".into(), a.to_string()]].concat(), true)
}

pub(crate) fn default_run_id() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    format!("run-{secs}-{}", std::process::id())
}

/// Write the checked, whole configuration of `config` (with `sets` applied)
/// to `out/config.toml` (`schema::RunConfig::resolve`, the one check every process agrees on).
/// Returns its path and the tables the launcher itself reads.
pub fn resolve_config(config: &Path, sets: &[String], out: &Path) -> Result<(PathBuf, ProcessSettings)> {
    let path = out.join("config.toml");
    let (config, text) = cdp_shared::schema::RunConfig::resolve(config, sets).context("the configuration was refused")?;
    std::fs::write(&path, text).with_context(|| format!("writing the resolved configuration {}", path.display()))?;
    Ok((path, config.process_settings()))
}

/// Stop every child still running: SIGTERM, then SIGKILL after `grace`.
pub(crate) fn stop_all(procs: &mut [Proc], grace: Duration) -> Result<()> {
    for p in procs.iter() {
        p.signal(libc::SIGTERM);
    }
    let start = Instant::now();
    loop {
        for p in procs.iter_mut() {
            p.poll()?;
        }
        if !procs.iter().any(Proc::running) {
            return Ok(());
        }
        if start.elapsed() > grace {
            for p in procs.iter_mut() {
                if p.running() {
                    tracing::warn!(name = %p.name, "did not stop in time; killing it");
                    p.signal(libc::SIGKILL);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
