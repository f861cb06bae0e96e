//! Helpers shared by the integration tests.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};

/// The Python of the reference environment deploy/setup.sh made
/// (`$CDP_PYTHON` at run time, else the one compiled in).
pub fn python() -> Result<PathBuf> {
    let p = std::env::var_os("CDP_PYTHON")
        .map(PathBuf::from)
        .or_else(|| option_env!("CDP_PYTHON").map(PathBuf::from))
        .context("no reference Python: run deploy/setup.sh before building the tests")?;
    if !p.exists() {
        bail!("reference Python {} is missing: run deploy/setup.sh", p.display());
    }
    Ok(p)
}

/// A file of the tests folder, by its path relative to it.
pub fn tests_file(rel: &str) -> PathBuf {
    cdp_shared::assets::package_dir(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Run a Python script of the tests folder with `input` as JSON on stdin and
/// parse its stdout as JSON.
pub fn run_python_json(script: &str, input: &serde_json::Value) -> Result<serde_json::Value> {
    let path = tests_file(script);
    let mut child = Command::new(python()?)
        .arg(&path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", path.display()))?;
    child.stdin.take().context("stdin")?.write_all(serde_json::to_string(input)?.as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("{} failed ({}): {}", path.display(), out.status, String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("parsing the output of {}", path.display()))
}

/// The path of a workspace binary (`cdp`, `cdp-actor`, ...). `cargo test
/// --workspace` builds them into the same folder as this test binary's parent.
pub fn bin(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the test binary")?;
    let dir = exe.parent().and_then(|deps| deps.parent()).context("the test binary has no target folder")?;
    let path = dir.join(name);
    if !path.is_file() {
        bail!("{} is missing: build with `cargo build --release --workspace`", path.display());
    }
    Ok(path)
}

/// `prefix binary args` in a mount namespace of its own with private, empty
/// /dev/shm and /tmp/cdp_iox2: a process tree that shares no memory with
/// this one, as on another host (needs root). `prefix` runs first, e.g.
/// `ip netns exec NS` for a network namespace too.
pub fn private_memory(prefix: &[&str], binary: &std::path::Path, args: &[String]) -> Command {
    let script = "mount -t tmpfs cdp-shm /dev/shm && mkdir -p /tmp/cdp_iox2 && mount -t tmpfs cdp-iox2 /tmp/cdp_iox2 && exec \"$@\"";
    let mut all: Vec<&str> = prefix.to_vec();
    all.extend(["unshare", "--mount", "--propagation", "private", "sh", "-c", script, "sh"]);
    let mut cmd = Command::new(all[0]);
    cmd.args(&all[1..]).arg(binary).args(args);
    cmd
}

/// Run a workspace binary with `args` and return (success, stdout, stderr).
pub fn run_bin(name: &str, args: &[&str]) -> Result<(bool, String, String)> {
    let out = Command::new(bin(name)?)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("running {name} {}", args.join(" ")))?;
    Ok((
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

/// A `cdp run` started in the background, its output folder and run id.
pub struct Launched {
    pub child: std::process::Child,
    pub out: PathBuf,
    pub run_id: String,
}

/// The repository's `configs/NAME`.
pub fn config_file(name: &str) -> PathBuf {
    cdp_shared::assets::package_dir(env!("CARGO_MANIFEST_DIR")).join("../configs").join(name)
}

/// A fresh output folder under the temp dir for test `tag`. A test
/// process's folders stay after it (to look into a failure) until the next
/// test process makes its first one, which removes those of every test
/// process that has ended.
pub fn scratch(tag: &str) -> PathBuf {
    static STALE: std::sync::Once = std::sync::Once::new();
    STALE.call_once(remove_stale_scratch);
    let dir = std::env::temp_dir().join(format!("cdp-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("creating a scratch folder");
    dir
}

/// Remove the scratch folders (`cdp-test-TAG-PID`) of test processes that have ended.
fn remove_stale_scratch() {
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix("cdp-test-").and_then(|rest| rest.rsplit('-').next()).and_then(|p| p.parse::<u32>().ok()) else { continue };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Start `cdp run --config configs/CONFIG` with a run id and output folder of its own.
pub fn launch(tag: &str, config: &str, extra: &[&str]) -> Result<Launched> {
    launch_with_id(tag, config, &format!("test-{tag}-{}", std::process::id()), extra)
}

/// [`launch`] with a given run id.
pub fn launch_with_id(tag: &str, config: &str, run_id: &str, extra: &[&str]) -> Result<Launched> {
    let out = scratch(tag);
    let run_id = run_id.to_string();
    let child = Command::new(bin("cdp")?)
        .arg("run")
        .arg("--config")
        .arg(config_file(config))
        .arg("--out")
        .arg(&out)
        .args(["--run-id", &run_id, "--progress-every", "1"])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting cdp run")?;
    Ok(Launched { child, out, run_id })
}

impl Launched {
    /// Wait for the launcher to end: (success, stdout, stderr).
    pub fn finish(mut self) -> Result<(bool, String, String)> {
        use std::io::Read;
        let read_all = |pipe: Option<Box<dyn Read + Send>>| {
            std::thread::spawn(move || {
                let mut text = Vec::new();
                if let Some(mut p) = pipe {
                    let _ = p.read_to_end(&mut text);
                }
                String::from_utf8_lossy(&text).into_owned()
            })
        };
        let stdout = read_all(self.child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
        let stderr = read_all(self.child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
        let status = self.child.wait().context("waiting for cdp run")?;
        Ok((status.success(), stdout.join().unwrap_or_default(), stderr.join().unwrap_or_default()))
    }

    /// A JSON file the run wrote into its output folder.
    pub fn json(out: &std::path::Path, name: &str) -> Result<serde_json::Value> {
        let path = out.join(name);
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// The pid of the run's live process whose iceoryx2 node is `node`, once it is up.
    pub fn pid_of(&self, node: &str, timeout: std::time::Duration) -> Result<u32> {
        let ipc = cdp_shared::ipc::RunIpc::new(&self.run_id)?;
        let start = std::time::Instant::now();
        loop {
            if let Some((_, pid)) = ipc.live_nodes()?.into_iter().find(|(n, _)| n == node) {
                return Ok(pid);
            }
            if start.elapsed() > timeout {
                bail!("no live node {node} in run {} after {timeout:?}", self.run_id);
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
}

/// A test that fails half-way must not leave its run behind (it would wait
/// for answers for ever, and slow every later test): stop the launcher, which
/// stops its processes, as Ctrl-C would.
impl Drop for Launched {
    fn drop(&mut self) {
        if !matches!(self.child.try_wait(), Ok(None)) {
            return;
        }
        signal(self.child.id(), libc::SIGTERM);
        let start = std::time::Instant::now();
        while matches!(self.child.try_wait(), Ok(None)) && start.elapsed() < std::time::Duration::from_secs(10) {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What run `run_id` has left in /tmp/cdp_iox2 and /dev/shm.
pub fn run_files(run_id: &str) -> Vec<String> {
    let mut left: Vec<String> = std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.starts_with(&format!("cdp_{run_id}_"))).collect();
    let root = format!("/tmp/cdp_iox2/{run_id}");
    if std::path::Path::new(&root).exists() {
        left.push(root);
    }
    left
}

/// Send `signal` to `pid`.
pub fn signal(pid: u32, signal: libc::c_int) {
    // SAFETY: kill(2) with a pid from the run's node list.
    unsafe {
        libc::kill(pid as libc::pid_t, signal);
    }
}

/// Watch a run's status stream. Its node outlives the launcher, which then
/// cannot remove the run's iceoryx2 files: the watch removes them when it
/// goes, after its own node (fields drop in order), if the run has ended.
pub struct StatusWatch {
    _node: iceoryx2::prelude::Node<cdp_shared::ipc::Service>,
    sub: cdp_shared::ipc::Inbox<cdp_shared::wire::Status>,
    pub learner: Option<cdp_shared::wire::LearnerStatus>,
    _files: cdp_shared::ipc::RunFilesGuard,
}

impl StatusWatch {
    pub fn new(run_id: &str) -> Result<Self> {
        let ipc = cdp_shared::ipc::RunIpc::new(run_id)?;
        let node = ipc.node("test-watch")?;
        let qos = cdp_shared::runtime::RuntimeConfig::default().qos(0, 0);
        let sub = ipc.subscribe(&node, &qos)?;
        Ok(Self { _node: node, sub, learner: None, _files: cdp_shared::ipc::RunFilesGuard(run_id.to_string()) })
    }

    /// Every actor status that arrives within `for_`, in order.
    pub fn actor_statuses(&mut self, for_: std::time::Duration) -> Result<Vec<cdp_shared::wire::ActorStatus>> {
        let start = std::time::Instant::now();
        let mut seen = Vec::new();
        while start.elapsed() < for_ {
            while let Some(s) = self.sub.next()? {
                match s {
                    Ok(cdp_shared::wire::Status::Actor(a)) => seen.push(a),
                    Ok(cdp_shared::wire::Status::Learner(l)) => self.learner = Some(l),
                    _ => {}
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        Ok(seen)
    }

    /// Read status messages until `pred` holds for the learner's newest one.
    pub fn until(&mut self, timeout: std::time::Duration, pred: impl Fn(&cdp_shared::wire::LearnerStatus) -> bool) -> Result<cdp_shared::wire::LearnerStatus> {
        let start = std::time::Instant::now();
        loop {
            while let Some(s) = self.sub.next()? {
                if let Ok(cdp_shared::wire::Status::Learner(l)) = s {
                    self.learner = Some(l);
                }
            }
            if let Some(l) = &self.learner {
                if pred(l) {
                    return Ok(l.clone());
                }
            }
            if start.elapsed() > timeout {
                bail!("the learner's status did not reach the condition in {timeout:?}; last: {:?}", self.learner);
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
}

/// One HTTP/1.1 request over a real socket to `addr` (`host:port`): (status,
/// body). The body is read to its Content-Length (chromedriver says
/// `Connection: close` and keeps the socket open), else to the end.
pub fn http(addr: &str, method: &str, path: &str, body: &str) -> Result<(u16, String)> {
    use std::io::{BufRead, BufReader, Read};
    let mut s = std::net::TcpStream::connect(addr).with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(60)))?;
    write!(s, "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len())?;
    let mut r = BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).with_context(|| format!("{method} {path}: reading the status line"))?;
    let status = line.get(9..12).with_context(|| format!("{method} {path}: no HTTP status line in {line:?}"))?.parse()?;
    let mut length = None;
    loop {
        line.clear();
        r.read_line(&mut line)?;
        let header = line.trim_end();
        if header.is_empty() {
            break;
        }
        if let Some((name, value)) = header.split_once(':') {
            if name.eq_ignore_ascii_case("content-length") {
                length = Some(value.trim().parse::<usize>().with_context(|| format!("a Content-Length of {value:?}"))?);
            }
        }
    }
    let mut out = Vec::new();
    match length {
        Some(n) => {
            out.resize(n, 0);
            r.read_exact(&mut out).with_context(|| format!("{method} {path}: reading {n} bytes of body"))?;
        }
        None => {
            r.read_to_end(&mut out)?;
        }
    }
    Ok((status, String::from_utf8(out).with_context(|| format!("{method} {path}: a body that is not UTF-8"))?))
}
