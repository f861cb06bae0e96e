//! A run across hosts: three network namespaces ("hosts") joined by a bridge
//! device in the learner's, each process tree with its own /dev/shm and
//! /tmp/cdp_iox2, so the hosts share no memory and talk only over the
//! namespaces' own addresses. Needs root (CI runs the tests as root).
//!
//! ```text
//! hub      10.201.0.1   cdp run   (learner, recorder, bridge)
//! actors   10.201.0.2   cdp join --actors 0,1
//! labeler  10.201.0.3   cdp join --labeler
//! twin     10.201.0.4   cdp join --actors 0 (a second join of actor 0: refused)
//! ```
//!
//! Other tests make their own hosts (a partition, a dead host, one host of
//! two cut off while the other goes on).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};

use cdp_tests::{bin, config_file, private_memory, run_bin, scratch, signal, Launched};

/// The hosts of one test: created at once, removed on drop (also on failure),
/// with every process still inside them killed first.
struct Hosts {
    names: Vec<String>,
}

fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip").args(args).output().context("running ip (iproute2)")?;
    if !out.status.success() {
        bail!("ip {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(())
}

impl Hosts {
    /// `hub` plus `spokes`, each spoke on a veth pair to the hub's bridge
    /// device; addresses 10.201.0.1 (hub), .2, .3, ... in spoke order.
    fn new(tag: &str, spokes: &[&str]) -> Result<Self> {
        if unsafe { libc::geteuid() } != 0 {
            bail!("the across-hosts test makes network namespaces and needs root (CI runs the tests as root)");
        }
        let ns = |h: &str| format!("cdp{}{tag}{h}", std::process::id());
        let hub = ns("hub");
        let mut hosts = Self { names: vec![hub.clone()] };
        ip(&["netns", "add", &hub])?;
        ip(&["-n", &hub, "link", "set", "lo", "up"])?;
        ip(&["-n", &hub, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &hub, "addr", "add", "10.201.0.1/24", "dev", "br0"])?;
        ip(&["-n", &hub, "link", "set", "br0", "up"])?;
        for (i, s) in spokes.iter().enumerate() {
            let name = ns(s);
            ip(&["netns", "add", &name])?;
            hosts.names.push(name.clone());
            let (here, there) = (format!("h{i}"), format!("s{i}"));
            ip(&["link", "add", &here, "netns", &hub, "type", "veth", "peer", "name", &there, "netns", &name])?;
            ip(&["-n", &hub, "link", "set", &here, "master", "br0", "up"])?;
            ip(&["-n", &name, "link", "set", "lo", "up"])?;
            ip(&["-n", &name, "addr", "add", &format!("10.201.0.{}/24", i + 2), "dev", &there])?;
            ip(&["-n", &name, "link", "set", &there, "up"])?;
        }
        Ok(hosts)
    }

    /// Start `binary args` on host `i` (0 the hub) in a mount namespace of its
    /// own, with private /dev/shm and /tmp/cdp_iox2; stdout and stderr to `log`.
    fn spawn(&self, i: usize, log: &Path, binary: &Path, args: &[String]) -> Result<Child> {
        let out = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        private_memory(&["ip", "netns", "exec", &self.names[i]], binary, args)
            .stdin(Stdio::null())
            .stdout(out.try_clone()?)
            .stderr(out)
            .spawn()
            .with_context(|| format!("starting {} in {}", binary.display(), self.names[i]))
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for n in &self.names {
            if let Ok(out) = Command::new("ip").args(["netns", "pids", n]).output() {
                for pid in String::from_utf8_lossy(&out.stdout).split_whitespace().filter_map(|p| p.parse::<i32>().ok()) {
                    // SAFETY: kill(2) of a process inside a namespace this test made.
                    unsafe {
                        libc::kill(pid, libc::SIGKILL);
                    }
                }
            }
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

/// Wait for `child` at most `timeout`: its exit success.
fn wait(child: &mut Child, timeout: Duration, what: &str, log: &Path) -> Result<bool> {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait()? {
            return Ok(s.success());
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            bail!("{what} did not end within {timeout:?}; its output:\n{}", tail(log, 40));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// How the hosts of a test prove themselves.
enum Auth<'a> {
    /// The password in this file, over TCP.
    Password(&'a Path),
    /// Mutual TLS with this host's folder from `cdp certs`, no password.
    Tls(&'a Path),
}

/// The smoke config with a [network] table naming `remote` (the body of
/// the table after `hub`), written as `dir/NAME`.
fn networked_config(dir: &Path, name: &str, remote: &str, auth: Auth) -> Result<PathBuf> {
    let base = std::fs::read_to_string(config_file("nav2d_smoke.toml"))?;
    let (scheme, auth) = match auth {
        Auth::Password(file) => ("tcp", format!("password_file = \"{}\"", file.display())),
        Auth::Tls(folder) => ("tls", format!("tls_dir = \"{}\"", folder.display())),
    };
    let text = format!("{base}\n[network]\nhub = \"{scheme}/10.201.0.1:7447\"\n{remote}\n{auth}\nhost_timeout = 15.0\n");
    let path = dir.join(name);
    std::fs::write(&path, text)?;
    Ok(path)
}

/// Poll `log` until `pred` holds for one of its lines, at most `timeout`.
fn wait_for_line(log: &Path, timeout: Duration, pred: impl Fn(&str) -> bool) -> Result<()> {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if std::fs::read_to_string(log).unwrap_or_default().lines().any(&pred) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    bail!("no such line in {} within {timeout:?}; its end:\n{}", log.display(), tail(log, 20))
}

/// `text` without its terminal colour codes (ESC [ ... m).
fn strip_colours(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// The env steps of the newest progress line of a `cdp run`.
fn env_steps(line: &str) -> Option<u64> {
    line.split("env steps ").nth(1)?.split('/').next()?.parse().ok()
}

/// Actors and the labeler on two other hosts: the smoke run completes, the
/// hub's log holds the remote actors' transitions and the remote labeler's
/// answers; an actor on a host without a bridge reaches nothing.
#[test]
fn a_run_spans_three_hosts_and_nothing_crosses_without_the_bridge() {
    let dir = scratch("hosts");
    let hosts = Hosts::new("a", &["act", "lab", "twin"]).unwrap();
    let password = dir.join("password");
    std::fs::write(&password, "correct horse\n").unwrap();
    let config = networked_config(&dir, "config.toml", "remote_actors = [0, 1]\nremote_labeler = true", Auth::Password(&password)).unwrap();
    let run_id = format!("hosts-{}", std::process::id());
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let common = |out: &str| s(&["--config", &config.display().to_string(), "--run-id", &run_id, "--out", &dir.join(out).display().to_string()]);
    let cdp = bin("cdp").unwrap();

    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[s(&["run", "--progress-every", "2"]), common("hub")].concat()).unwrap();
    // An actor alone on the actors' network, in memory of its own, with no bridge: incarnation 7 marks it.
    let lone_log = dir.join("lone.txt");
    let lone_args = s(&["run", "--config", &config.display().to_string(), "--run-id", &run_id, "--actor", "0", "--incarnation", "7"]);
    let mut lone = hosts.spawn(1, &lone_log, &bin("cdp-actor").unwrap(), &lone_args).unwrap();
    let act_log = dir.join("actors.txt");
    let mut actors = hosts.spawn(1, &act_log, &cdp, &[s(&["join", "--actors", "0,1"]), common("act")].concat()).unwrap();
    let lab_log = dir.join("labeler.txt");
    let mut labeler = hosts.spawn(2, &lab_log, &cdp, &[s(&["join", "--labeler"]), common("lab")].concat()).unwrap();

    // A second join of actor 0, on a fourth host, while the first runs it: refused, nothing started.
    // (At once after the grant: the smoke run is over some 12 s later, and a claim the hub
    // has not answered by then goes unanswered.)
    wait_for_line(&dir.join("hub/logs/bridge.log"), Duration::from_secs(120), |l| l.contains("actor claim") && l.contains("Granted")).unwrap();
    let twin_log = dir.join("twin.txt");
    let mut twin = hosts.spawn(3, &twin_log, &cdp, &[s(&["join", "--actors", "0"]), common("twin")].concat()).unwrap();
    assert!(!wait(&mut twin, Duration::from_secs(90), "the second join of actor 0", &twin_log).unwrap(), "a second join of actor 0 ran:\n{}", tail(&twin_log, 20));
    let twin_text = std::fs::read_to_string(&twin_log).unwrap();
    assert!(twin_text.contains("another host runs it"), "{}", tail(&twin_log, 20));
    assert!(!dir.join("twin/logs/actor-0.log").exists(), "the refused join started its actor");

    let ok = wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap();
    assert!(ok, "the hub's run failed:\n{}", tail(&hub_log, 40));
    for (child, what, log) in [(&mut actors, "the actors' host", &act_log), (&mut labeler, "the labeler's host", &lab_log)] {
        assert!(wait(child, Duration::from_secs(30), what, log).unwrap(), "{what} failed:\n{}", tail(log, 40));
    }
    let _ = lone.kill();
    let _ = lone.wait();

    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap())).collect();
    for id in [0, 1] {
        assert!(seen.iter().any(|&(a, _)| a == id), "no batch of remote actor {id} reached the learner: {rt}");
    }
    assert!(!seen.iter().any(|&(_, inc)| inc == 7), "the actor on a host without a bridge reached the learner: {rt}");
    assert!(seen.iter().all(|&(_, inc)| inc == 0), "an actor ran as a second incarnation: {rt}");
    assert_eq!(rt["batches_lost"], 0, "block backpressure lost batches across hosts: {rt}");
    assert!(rt["labels_used"].as_u64().unwrap() > 0, "no answer of the remote labeler arrived: {rt}");
    // Per host: the hub's line first (no actor of its own here), then the actors' host's.
    let lines = rt["hosts"].as_array().unwrap_or_else(|| panic!("no hosts in runtime.json: {rt}"));
    let remote = lines.iter().find(|h| h["actors"] == serde_json::json!([0, 1])).unwrap_or_else(|| panic!("no host ran actors 0 and 1: {rt}"));
    assert!(remote["batches_sent"].as_u64() > Some(0) && remote["batches_taken"].as_u64() > Some(0) && remote["batches_lost"] == 0, "{remote}");
    eprintln!("per host: {}", rt["hosts"]);
    // The hub's recorder logged the remote actors' transitions and the remote labeler's answers.
    let (ok, report, err) = run_bin("cdp", &["inspect", "--json", &dir.join("hub/run.mcap").display().to_string()]).unwrap();
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    let count = |topic: &str| report["channels"].as_array().unwrap().iter().find(|c| c["topic"] == topic).and_then(|c| c["messages"].as_u64()).unwrap_or(0);
    assert!(count("/transitions") > 0 && count("/labels") > 0 && count("/status/actor") > 0, "{report}");
    let hub_text = std::fs::read_to_string(dir.join("hub/logs/bridge.log")).unwrap_or_default();
    assert!(hub_text.contains("a host joined the run"), "{hub_text}");
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A 40 s partition of the actors' link mid-run heals without a restart and
/// the run completes; a second one across the run's end heals too, and the
/// spoke, which missed the stop, hears it then and finishes with success; a
/// host with the wrong password, and one of another run, are refused, each
/// with its reason.
#[test]
fn a_partition_heals_and_strangers_are_refused() {
    let dir = scratch("partition");
    let hosts = Hosts::new("p", &["act", "bad"]).unwrap();
    let password = dir.join("password");
    std::fs::write(&password, "correct horse\n").unwrap();
    let wrong = dir.join("wrong");
    std::fs::write(&wrong, "battery staple\n").unwrap();
    let remote = "remote_actors = [1]";
    // A sender blocked by the cut gives up after 8 s; the link is redialled once it is back.
    let remote = format!("{remote}\nblock_timeout = 8.0");
    let config = networked_config(&dir, "config.toml", &remote, Auth::Password(&password)).unwrap();
    let bad_config = networked_config(&dir, "bad.toml", &remote, Auth::Password(&wrong)).unwrap();
    let run_id = format!("part-{}", std::process::id());
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let args = |cmd: &[&str], config: &Path, run: &str, out: &str| {
        [s(cmd), s(&["--config", &config.display().to_string(), "--run-id", run, "--out", &dir.join(out).display().to_string()])].concat()
    };
    // Long enough that the run outlasts the partition by tens of seconds (the hub's own
    // actor goes on meanwhile). host_timeout 60 s: the spoke's new session reaches the
    // hub once the link is back, which can take seconds more on a loaded machine, and
    // the second cut lasts from the evaluation until the hub waits for the spoke.
    // The skill-learning phase lasts some seconds (at 3 700 steps/s, 3000 steps
    // were seen to pass between two progress lines, and the second cut waits for one).
    let longer = ["--set", "schedule.explore_steps=200000", "--set", "schedule.skill_steps=15000", "--set", "network.host_timeout=60.0"];
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[args(&["run", "--progress-every", "1"], &config, &run_id, "hub"), s(&longer)].concat()).unwrap();
    let act_log = dir.join("actors.txt");
    let mut actors = hosts.spawn(1, &act_log, &cdp, &[args(&["join"], &config, &run_id, "act"), s(&longer)].concat()).unwrap();

    // Strangers: the right run with the wrong password; the right password for another run.
    let intruder_log = dir.join("intruder.txt");
    let mut intruder = hosts.spawn(2, &intruder_log, &cdp, &[args(&["join"], &bad_config, &run_id, "intruder"), s(&longer)].concat()).unwrap();
    let other_log = dir.join("other.txt");
    let other_run = format!("other-{}", std::process::id());
    let mut other = hosts.spawn(2, &other_log, &cdp, &[args(&["join"], &config, &other_run, "other"), s(&longer)].concat()).unwrap();
    // A bridge of another protocol version (protocol 0 never shipped), for the right run and password.
    let old_log = dir.join("old.txt");
    let old_args = s(&["bridge", "--side", "spoke", "--protocol", "0", "--host", "old-peer", "--config", &config.display().to_string(), "--run-id", &run_id]);
    let mut old = hosts.spawn(2, &old_log, &cdp, &old_args).unwrap();

    // Once the remote actor reports, cut its link for 40 s (past Zenoh's 10 s lease: the hub sees it
    // leave; within host_timeout, 60 s: the spoke redials and keeps its actor).
    wait_for_line(&hub_log, Duration::from_secs(120), |l| l.contains("actors 2/2") && env_steps(l).is_some_and(|n| n >= 1000)).unwrap();
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "down"]).unwrap();
    std::thread::sleep(Duration::from_secs(40));
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "up"]).unwrap();

    // Cut again from the skill-learning phase on, across the run's end (the hub's own
    // actor finishes the run): the hub's bridge waits for the spoke, which hears the
    // stop once its link is back.
    wait_for_line(&hub_log, Duration::from_secs(240), |l| l.contains("] skill learning:")).unwrap();
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "down"]).unwrap();
    let hub_bridge_log = dir.join("hub/logs/bridge.log");
    let waited = wait_for_line(&hub_bridge_log, Duration::from_secs(90), |l| l.contains("repeating the stop until these hosts hear it"));
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "up"]).unwrap();
    waited.unwrap();

    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete after the partition:\n{}", tail(&hub_log, 30));
    // The learner's stop reaches the actors' host, cut off when it was sent, which finishes.
    assert!(wait(&mut actors, Duration::from_secs(60), "the actors' host", &act_log).unwrap(), "{}", tail(&act_log, 30));
    let hub_bridge = std::fs::read_to_string(&hub_bridge_log).unwrap();
    assert!(!hub_bridge.contains("did not hear the stop"), "the hub ended before the spoke heard the stop:\n{}", tail(&hub_bridge_log, 30));
    // The hub's beats stopped with the cut: the spoke redialled with a fresh Zenoh session
    // (a link that Zenoh itself redials can come back carrying nothing down to the spoke).
    let spoke_bridge = std::fs::read_to_string(dir.join("act/logs/bridge.log")).unwrap();
    assert!(spoke_bridge.contains("redialling with a fresh session") && spoke_bridge.matches("bridge up").count() >= 2, "{}", tail(&dir.join("act/logs/bridge.log"), 30));
    for (child, log, what) in [(&mut intruder, &intruder_log, "the wrong password"), (&mut other, &other_log, "another run"), (&mut old, &old_log, "another protocol")] {
        assert!(!wait(child, Duration::from_secs(60), what, log).unwrap(), "a host with {what} joined:\n{}", tail(log, 20));
        let text = std::fs::read_to_string(log).unwrap();
        assert!(text.contains("no hub of this run"), "{what}: {}", tail(log, 20));
    }
    assert!(std::fs::read_to_string(&old_log).unwrap().contains("(protocol v0)"), "{}", tail(&old_log, 10));
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[2].as_u64().unwrap())).collect();
    assert!(seen.iter().any(|&(a, n)| a == 1 && n > 0), "{rt}");
    // What the partition cost is counted, never silently taken as whole episodes.
    let lost = rt["batches_lost"].as_u64().unwrap();
    let stale = rt["batches_stale"].as_u64().unwrap();
    eprintln!("partition: {lost} batches lost, {stale} stale; per host: {}", rt["hosts"]);
    // Two cuts, each costing what was in flight and queued (the spoke's actor
    // blocks meanwhile): not the partition's length of batches.
    assert!(lost <= 64, "{lost} batches lost over two cuts: the actor ran on while its host was cut off");
    let spoke = rt["hosts"].as_array().and_then(|h| h.iter().find(|h| h["actors"] == serde_json::json!([1]))).unwrap_or_else(|| panic!("no host line of actor 1: {rt}"));
    assert!(spoke["redials"].as_u64() >= Some(1), "the spoke's redials are not counted: {spoke}");
    assert_eq!(spoke["batches_lost"].as_u64().unwrap() + rt["hosts"][0]["batches_lost"].as_u64().unwrap(), lost, "{rt}");
    let bridge = std::fs::read_to_string(dir.join("hub/logs/bridge.log")).unwrap();
    assert!(bridge.contains("a host left the run") && bridge.matches("a host joined the run").count() >= 2, "the partition was not seen and healed:\n{bridge}");
    // The spoke's fresh session (a redial, "+r1", or a restarted bridge, another pid) joins under a
    // name of its own, so its old session's token expiring later is not taken for it.
    let plain = strip_colours(&bridge);
    let joins: Vec<&str> = plain.lines().filter(|l| l.contains("a host joined the run")).filter_map(|l| l.split("host=").nth(1)).collect();
    assert!(joins.len() >= 2 && joins[1..].iter().all(|j| *j != joins[0]), "the new session did not join by its own name:\n{bridge}");
    // The host got its actor back at once, as it was: no second incarnation, no wait for the grace.
    assert!(!bridge.contains("Wait(") && !bridge.contains("Granted(1)"), "the healed host was not given its actor back as it was:\n{bridge}");
    assert!(bridge.contains(&format!("refused a spoke of run \"{other_run}\"")), "{bridge}");
    // The wrong password is named at warn (Zenoh itself says it at debug only).
    assert!(bridge.contains("WARN") && bridge.contains("its user or password does not match"), "the wrong password was not reported:\n{bridge}");
    assert!(bridge.contains(&format!("refused a spoke of run \"{run_id}\" protocol v0")), "{bridge}");
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One test's run across hosts, proven by a password: its scratch folder,
/// configuration and run id.
struct TestRun {
    dir: PathBuf,
    config: PathBuf,
    run_id: String,
}

impl TestRun {
    /// Replace `from` with `to` in the run's config file (it must be there).
    fn edit_config(&self, from: &str, to: &str) {
        let text = std::fs::read_to_string(&self.config).unwrap();
        assert!(text.contains(from), "{from:?} is not in {}:\n{text}", self.config.display());
        std::fs::write(&self.config, text.replace(from, to)).unwrap();
    }

    /// The smoke config with `remote` in its [network] table and a password file.
    fn with_password(tag: &str, remote: &str) -> Self {
        let dir = scratch(tag);
        let password = dir.join("password");
        std::fs::write(&password, "correct horse\n").unwrap();
        let config = networked_config(&dir, "config.toml", remote, Auth::Password(&password)).unwrap();
        Self { run_id: format!("{tag}-{}", std::process::id()), dir, config }
    }

    /// `cmd` for this run, writing into `out` of the scratch folder.
    fn args(&self, cmd: &[&str], out: &str) -> Vec<String> {
        [strings(cmd), strings(&["--config", &self.config.display().to_string(), "--run-id", &self.run_id, "--out", &self.dir.join(out).display().to_string()])].concat()
    }
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// Seconds since the Unix epoch: the run log's clock (`log_time`).
fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_secs_f64()
}

/// Four hosts with an actor each, one of them cut off for 12 s: the others'
/// actors go on stepping and get every newer policy meanwhile (one publisher
/// feeds them all, and a put that blocked on the dead link would hold it
/// back for up to network.block_timeout, here 60 s); the cut host comes back,
/// gets its actor back as it was, and the run completes with all four.
#[test]
fn four_actor_hosts_and_cutting_one_off_leaves_the_others_untouched() {
    let run = TestRun::with_password("onecut", "remote_actors = [1, 2, 3, 4]\nblock_timeout = 60.0");
    let hosts = Hosts::new("c", &["a", "b", "c", "d"]).unwrap();
    let (dir, s, args) = (&run.dir, strings, |cmd: &[&str], out: &str| run.args(cmd, out));
    let longer = s(&["--set", "runtime.actors=5", "--set", "schedule.explore_steps=60000", "--set", "schedule.skill_steps=3000", "--set", "network.host_timeout=60.0"]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[args(&["run", "--progress-every", "1"], "hub"), longer.clone()].concat()).unwrap();
    // Host i (1..=4) runs actor i.
    let mut spokes: Vec<(Child, PathBuf)> = (1..=4)
        .map(|i| {
            let log = dir.join(format!("spoke{i}.txt"));
            let child = hosts.spawn(i, &log, &cdp, &[args(&["join", "--actors", &i.to_string()], &format!("spoke{i}")), longer.clone()].concat()).unwrap();
            (child, log)
        })
        .collect();

    wait_for_line(&hub_log, Duration::from_secs(180), |l| l.contains("actors 5/5") && env_steps(l).is_some_and(|n| n >= 1000)).unwrap();
    let cut = unix_now();
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "down"]).unwrap();
    std::thread::sleep(Duration::from_secs(12));
    ip(&["-n", &hosts.names[1], "link", "set", "s0", "up"]).unwrap();
    let healed = unix_now();

    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete:\n{}", tail(&hub_log, 30));
    for (i, (child, log)) in spokes.iter_mut().enumerate() {
        assert!(wait(child, Duration::from_secs(60), &format!("host {}", i + 1), log).unwrap(), "host {} failed:\n{}", i + 1, tail(log, 30));
    }
    let report = cdp_tests::run_python_json("python/read_run_log.py", &serde_json::json!({"path": dir.join("hub/run.mcap"), "seeking": true})).unwrap();
    // Each actor's statuses while the link was down (past the first 3 s, by
    // which a put queued before the cut has gone): (env steps, policy version).
    let during = |actor: &str| -> Vec<(u64, u64)> {
        report["actor_statuses"][actor]
            .as_array()
            .unwrap_or_else(|| panic!("no statuses of actor {actor} in the log"))
            .iter()
            .filter(|r| r[0].as_f64().is_some_and(|t| t > cut + 3.0 && t < healed))
            .map(|r| (r[1].as_u64().unwrap(), r[2].as_u64().unwrap()))
            .collect()
    };
    let local = during("0");
    let (lf, ll) = (local[0].1, local[local.len() - 1].1);
    assert!(ll >= lf + 3, "the learner published too few policies during the cut to tell: hub actor {local:?}");
    for actor in ["2", "3", "4"] {
        let other = during(actor);
        assert!(other.len() >= 5, "too few statuses of actor {actor} (another host) during the cut: {other:?}");
        let (first, last) = (other[0], other[other.len() - 1]);
        assert!(last.0 > first.0, "actor {actor} stood still while host 1 was cut off: {other:?}");
        assert!(last.1 >= first.1 + 3, "actor {actor} got no newer policy while host 1 was cut off (the hub's ran {lf} -> {ll}): {other:?}");
    }
    assert!(during("1").is_empty(), "statuses of the host cut off arrived during the cut: the link was not down");
    // The cut host came back as it was, and every host's actor reached the learner after it.
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|x| (x[0].as_u64().unwrap(), x[1].as_u64().unwrap())).collect();
    assert!(seen.iter().all(|&(_, inc)| inc == 0), "an actor ran as a second incarnation: {rt}");
    let after = |actor: &str| report["actor_statuses"][actor].as_array().unwrap().iter().filter(|r| r[0].as_f64().is_some_and(|t| t > healed)).count();
    assert!(["1", "2", "3", "4"].iter().all(|a| after(a) > 0), "an actor was not heard after the link came back");
    let host = |id: u64| rt["hosts"].as_array().and_then(|h| h.iter().find(|h| h["actors"] == serde_json::json!([id]))).cloned().unwrap_or_else(|| panic!("no host line of actor {id}: {rt}"));
    // The host cut off blocked its actor (its bridge holds the transitions
    // across its redial, and a lane carries at most half a queue beyond the
    // hub) instead of losing what it made: a few queues' worth at most.
    assert!(host(1)["batches_lost"].as_u64().unwrap() <= 32, "the host cut off lost more than four queues of batches: {}", host(1));
    // The other hosts' actors ran near the learner's policy, like a local one
    // (without the lane's credit: 130 versions behind, against 1). Measured
    // 2.5-2.7 against 1.0 with two hosts on a 2-core machine where the hosts
    // and their extra process hops share the cores; the bound leaves room.
    let lag_local = host(0)["policy_lag_mean"].as_f64().unwrap();
    for id in 2..=4 {
        let (h, lag) = (host(id), host(id)["policy_lag_mean"].as_f64().unwrap());
        assert!(lag <= 4.0 * lag_local.max(1.0), "host {id}'s actor ran {lag:.1} policy versions behind the learner, the hub's own {lag_local:.1}: {h}");
        assert_eq!(h["batches_lost"], 0, "host {id} lost batches while another was cut off: {h}");
    }
    eprintln!("one cut of four: per host {}", rt["hosts"]);
    drop(hosts);
    let _ = std::fs::remove_dir_all(dir);
}

/// The pid of the process in `ns` whose program's name ends with `program`
/// and whose arguments include each of `with`.
fn pid_in(ns: &str, program: &str, with: &[&str]) -> Option<i32> {
    let out = Command::new("ip").args(["netns", "pids", ns]).output().ok()?;
    String::from_utf8_lossy(&out.stdout).split_whitespace().filter_map(|p| p.parse::<i32>().ok()).find(|pid| {
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        args.first().is_some_and(|a| a.ends_with(program.as_bytes())) && with.iter().all(|w| args.iter().any(|a| *a == w.as_bytes()))
    })
}

/// The learner stopped (SIGSTOP) for 60 s, twice network.block_timeout: the
/// remote actor's lane fills to its credit and the actor waits, no put
/// blocks on the link (so nothing times out and closes it), and once the
/// learner goes on, the run completes with nothing lost and no redial.
#[test]
fn a_learner_stopped_for_a_minute_loses_nothing_across_hosts() {
    let run = TestRun::with_password("hoststall", "remote_actors = [1]\nblock_timeout = 30.0");
    let hosts = Hosts::new("s", &["act"]).unwrap();
    let (dir, s, args) = (&run.dir, strings, |cmd: &[&str], out: &str| run.args(cmd, out));
    let longer = s(&["--set", "schedule.explore_steps=30000", "--set", "schedule.skill_steps=3000", "--set", "network.host_timeout=30.0"]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[args(&["run", "--progress-every", "1"], "hub"), longer.clone()].concat()).unwrap();
    let act_log = dir.join("actors.txt");
    let mut actors = hosts.spawn(1, &act_log, &cdp, &[args(&["join"], "act"), longer].concat()).unwrap();
    wait_for_line(&hub_log, Duration::from_secs(120), |l| l.contains("actors 2/2") && env_steps(l).is_some_and(|n| n >= 1000)).unwrap();
    let learner = pid_in(&hosts.names[0], "cdp-learner", &[]).expect("the learner's pid");
    signal(learner as u32, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(60));
    signal(learner as u32, libc::SIGCONT);
    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete after the stop:\n{}", tail(&hub_log, 30));
    assert!(wait(&mut actors, Duration::from_secs(60), "the actors' host", &act_log).unwrap(), "{}", tail(&act_log, 30));
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    assert_eq!(rt["batches_lost"], 0, "batches were lost while the learner was stopped: {rt}");
    let spoke = rt["hosts"].as_array().and_then(|h| h.iter().find(|h| h["actors"] == serde_json::json!([1]))).unwrap_or_else(|| panic!("no host line of actor 1: {rt}"));
    assert_eq!(spoke["redials"], 0, "the link was closed while the learner was stopped: {spoke}");
    assert!(spoke["batches_taken"].as_u64() > Some(0), "{spoke}");
    let bridge = std::fs::read_to_string(dir.join("hub/logs/bridge.log")).unwrap();
    assert_eq!(bridge.matches("a host joined the run").count(), 1, "the spoke left and joined again during the stop:\n{}", tail(&dir.join("hub/logs/bridge.log"), 20));
    eprintln!("learner stopped 60 s across hosts: per host {}", rt["hosts"]);
    drop(hosts);
    let _ = std::fs::remove_dir_all(dir);
}

/// A bad link for the whole run: the actors' host reaches the hub only
/// through a proxy of the test's own in the hub's namespace
/// (`python/bad_link.py`: 40 ms +- 10 ms each way, 2 MB/s, a 3 s stall every
/// 15 s, and one reset of the connection 20 s in). The host redials after
/// the reset, keeps its actor as the same incarnation, is never given up on,
/// and the run completes with every batch either taken or counted lost.
#[test]
fn a_bad_link_for_the_whole_run_heals_by_itself() {
    let run = TestRun::with_password("badlink", "remote_actors = [1]\nblock_timeout = 30.0");
    // The others dial the proxy (port 7448); the hub listens behind it.
    run.edit_config("hub = \"tcp/10.201.0.1:7447\"", "hub = \"tcp/10.201.0.1:7448\"\nlisten = \"tcp/10.201.0.1:7447\"");
    let hosts = Hosts::new("b", &["act"]).unwrap();
    let dir = &run.dir;
    let proxy_log = dir.join("proxy.txt");
    let python = cdp_tests::python().unwrap();
    let proxy_args = strings(&[&cdp_tests::tests_file("python/bad_link.py").display().to_string(), "10.201.0.1:7448", "10.201.0.1:7447", "40", "10", "2000000", "15", "3", "20"]);
    let mut proxy = hosts.spawn(0, &proxy_log, &python, &proxy_args).unwrap();
    wait_for_line(&proxy_log, Duration::from_secs(20), |l| l.contains("listening")).unwrap();
    let longer = strings(&["--set", "schedule.explore_steps=100000", "--set", "schedule.skill_steps=3000", "--set", "network.host_timeout=30.0"]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[run.args(&["run", "--progress-every", "1"], "hub"), longer.clone()].concat()).unwrap();
    let act_log = dir.join("actors.txt");
    let mut actors = hosts.spawn(1, &act_log, &cdp, &[run.args(&["join"], "act"), longer].concat()).unwrap();

    assert!(wait(&mut hub, Duration::from_secs(400), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete over the bad link:\n{}", tail(&hub_log, 30));
    assert!(wait(&mut actors, Duration::from_secs(90), "the actors' host", &act_log).unwrap(), "the actors' host gave up or failed:\n{}", tail(&act_log, 30));
    let _ = proxy.kill();
    let _ = proxy.wait();
    let proxy_text = std::fs::read_to_string(&proxy_log).unwrap();
    assert!(proxy_text.contains("reset") && proxy_text.contains("stall") && proxy_text.matches("connection").count() >= 2, "the link was not as bad as meant:\n{proxy_text}");
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap(), a[2].as_u64().unwrap())).collect();
    assert!(seen.iter().all(|&(_, inc, _)| inc == 0), "an actor ran as a second incarnation: {rt}");
    let spoke = rt["hosts"].as_array().and_then(|h| h.iter().find(|h| h["actors"] == serde_json::json!([1]))).cloned().unwrap_or_else(|| panic!("no host line of actor 1: {rt}"));
    assert!(spoke["redials"].as_u64() >= Some(1), "the reset was not redialled: {spoke}");
    // Every batch the actor made was taken or counted lost (a few sent as the run ended may be neither).
    let (sent, taken, lost) = (spoke["batches_sent"].as_u64().unwrap(), spoke["batches_taken"].as_u64().unwrap(), spoke["batches_lost"].as_u64().unwrap());
    assert!(taken > 0 && taken + lost <= sent + 16 && taken + lost + 64 >= sent, "actor 1 sent {sent}, the learner took {taken} and counted {lost} lost: {spoke}");
    assert!(!std::fs::read_to_string(dir.join("act/logs/bridge.log")).unwrap_or_default().contains("giving up"), "the actors' host gave up on the hub");
    eprintln!("bad link: {spoke}");
    drop(hosts);
    let _ = std::fs::remove_dir_all(dir);
}

/// The labels of a progress line: (used, pending).
fn labels(line: &str) -> Option<(u64, u64)> {
    let rest = line.split("| labels ").nth(1)?;
    let used = rest.split('/').next()?.parse().ok()?;
    let pending = rest.split('(').nth(1)?.split(' ').next()?.parse().ok()?;
    Some((used, pending))
}

/// The remote labeler's link cut for 20 s while queries wait for it, then
/// the hub's learner killed (SIGKILL) and restarted from its checkpoint:
/// every query is answered once (the learner's labels are the labeler's
/// answers, none double counted), the remote actor goes on as the same
/// incarnation and reaches the restarted learner, and the run completes.
#[test]
fn a_labeler_cut_off_and_a_killed_learner_lose_no_label_across_hosts() {
    let run = TestRun::with_password("hostlabel", "remote_actors = [1]\nremote_labeler = true");
    let hosts = Hosts::new("l", &["act", "lab"]).unwrap();
    let (dir, s, args) = (&run.dir, strings, |cmd: &[&str], out: &str| run.args(cmd, out));
    // Four rounds of 16 queries, 10 000 steps apart; a checkpoint every 5 000 steps.
    let longer = s(&[
        "--set", "schedule.explore_steps=80000", "--set", "schedule.skill_steps=3000", "--set", "schedule.reward_every=10000",
        "--set", "schedule.checkpoint_every=5000", "--set", "network.host_timeout=60.0",
    ]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[args(&["run", "--progress-every", "1"], "hub"), longer.clone()].concat()).unwrap();
    let (act_log, lab_log) = (dir.join("actors.txt"), dir.join("labeler.txt"));
    // (A plain `cdp join` would run the remote labeler too: the actors' host runs its actor alone.)
    let mut actors = hosts.spawn(1, &act_log, &cdp, &[args(&["join", "--actors", "1"], "act"), longer.clone()].concat()).unwrap();
    let mut labeler = hosts.spawn(2, &lab_log, &cdp, &[args(&["join", "--labeler"], "lab"), longer].concat()).unwrap();

    // Once the first round is answered, the labeler's host is cut off for 20 s (past Zenoh's lease).
    wait_for_line(&hub_log, Duration::from_secs(120), |l| l.contains("actors 2/2") && labels(l).is_some_and(|(used, _)| used >= 16)).unwrap();
    let before = std::fs::read_to_string(&hub_log).unwrap().lines().count();
    ip(&["-n", &hosts.names[2], "link", "set", "s1", "down"]).unwrap();
    std::thread::sleep(Duration::from_secs(20));
    ip(&["-n", &hosts.names[2], "link", "set", "s1", "up"]).unwrap();
    // Queries waited for the labeler cut off (the cut fell between rounds, or it would prove nothing).
    let during: Vec<(u64, u64)> = std::fs::read_to_string(&hub_log).unwrap().lines().skip(before).filter_map(labels).collect();
    assert!(during.iter().any(|&(used, pending)| used < 64 && pending > 0), "no query waited during the cut: {during:?}");
    // Then the learner dies at once and is restarted from its checkpoint.
    let learner = pid_in(&hosts.names[0], "cdp-learner", &[]).expect("the learner's pid");
    signal(learner as u32, libc::SIGKILL);

    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete:\n{}", tail(&hub_log, 30));
    for (child, log, what) in [(&mut actors, &act_log, "the actors' host"), (&mut labeler, &lab_log, "the labeler's host")] {
        assert!(wait(child, Duration::from_secs(60), what, log).unwrap(), "{what} failed:\n{}", tail(log, 30));
    }
    let procs = Launched::json(&dir.join("hub"), "processes.json").unwrap();
    let restarts = procs.as_array().unwrap().iter().find(|p| p["name"] == "learner").map(|p| p["restarts"].clone());
    assert_eq!(restarts, Some(serde_json::json!(1)), "{procs}");
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], 64, "not every query was answered: {rt}");
    assert_eq!(rt["pending_queries"], 0, "{rt}");
    // The labeler's own count: every answer it gave, each taken once.
    let segments: Vec<PathBuf> = (0..4).map(|i| dir.join(if i == 0 { "hub/run.mcap".to_string() } else { format!("hub/run.{i}.mcap") })).filter(|p| p.exists()).collect();
    let report = cdp_tests::run_python_json("python/read_run_log.py", &serde_json::json!({"paths": segments, "seeking": false})).unwrap();
    let last = &report["json"]["/status/labeler"]["last"];
    assert_eq!(last["answered"], 64, "the labeler answered otherwise than the learner counted: {last}");
    // runtime.json counts them for the labeler's host, which runs no actor: sent and taken.
    let with_labels: Vec<&serde_json::Value> = rt["hosts"].as_array().unwrap().iter().filter(|h| h["labels_sent"].as_u64() > Some(0)).collect();
    assert!(
        with_labels.len() == 1 && with_labels[0]["actors"] == serde_json::json!([]) && with_labels[0]["labels_sent"] == 64 && with_labels[0]["labels_taken"] == 64,
        "the labels per host are not the labeler's host's 64 sent and taken: {}",
        rt["hosts"]
    );
    // The labeler said hello again once its host was back (the hub repeats control to a host that joins).
    let learner_log = std::fs::read_to_string(dir.join("hub/logs/learner.log")).unwrap();
    assert!(learner_log.matches("a labeler said hello").count() >= 2, "the labeler did not say hello again after its link came back:\n{learner_log}");
    // The remote actor ran as one incarnation throughout and reached the restarted learner.
    let seen: Vec<(u64, u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap(), a[2].as_u64().unwrap())).collect();
    assert!(seen.iter().any(|&(a, inc, n)| a == 1 && inc == 0 && n > 0), "the restarted learner took nothing of the remote actor: {rt}");
    assert!(seen.iter().all(|&(_, inc, _)| inc == 0), "an actor ran as a second incarnation: {rt}");
    eprintln!("labeler cut 20 s, learner killed: labels {} (labeler answered {}, resent {}), per host {}", rt["labels_used"], last["answered"], last["answers_resent"], rt["hosts"]);
    drop(hosts);
    let _ = std::fs::remove_dir_all(dir);
}

/// The hub's bridge and the actors' host die at once: the launcher restarts
/// the bridge, whose book of owners died with it; it hears no token of
/// actor 1's owner within network.host_timeout + 15 s, takes the id over,
/// and the run completes with the actor run on the hub.
#[test]
fn a_restarted_hub_bridge_takes_over_the_actor_of_a_host_that_died_meanwhile() {
    let run = TestRun::with_password("bridgekill", "remote_actors = [1]\nhost_timeout = 8.0");
    run.edit_config("host_timeout = 15.0\n", "");
    let hosts = Hosts::new("k", &["act"]).unwrap();
    let dir = &run.dir;
    let longer = strings(&["--set", "schedule.explore_steps=120000", "--set", "schedule.skill_steps=3000"]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[run.args(&["run", "--progress-every", "1"], "hub"), longer.clone()].concat()).unwrap();
    let act_log = dir.join("actors.txt");
    let _actors = hosts.spawn(1, &act_log, &cdp, &[run.args(&["join"], "act"), longer].concat()).unwrap();
    wait_for_line(&hub_log, Duration::from_secs(120), |l| l.contains("actors 2/2") && env_steps(l).is_some_and(|n| n >= 1000)).unwrap();
    let bridge = pid_in(&hosts.names[0], "cdp", &["bridge", "hub"]).expect("the hub bridge's pid");
    let out = Command::new("ip").args(["netns", "pids", &hosts.names[1]]).output().unwrap();
    let mut doomed: Vec<i32> = String::from_utf8_lossy(&out.stdout).split_whitespace().filter_map(|p| p.parse().ok()).collect();
    doomed.push(bridge);
    for pid in doomed {
        // SAFETY: kill(2) of a process inside a namespace this test made.
        unsafe {
            libc::kill(pid, libc::SIGKILL);
        }
    }
    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete:\n{}", tail(&hub_log, 30));
    let procs = Launched::json(&dir.join("hub"), "processes.json").unwrap();
    let named = |n: &str| procs.as_array().unwrap().iter().find(|p| p["name"] == n).cloned().unwrap_or_else(|| panic!("no {n} in {procs}"));
    assert_eq!(named("bridge")["restarts"], 1, "{procs}");
    assert_eq!(named("actor-1")["taken_over"], true, "the restarted bridge did not take the dead host's actor over: {procs}");
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap(), a[2].as_u64().unwrap())).collect();
    assert!(seen.iter().any(|&(a, inc, n)| a == 1 && inc >= 1 && n > 0), "no batch of the taken-over actor 1: {rt}");
    // A new incarnation, above the dead host's (which the new book learnt from the
    // learner's intake): its seqs are its own, none taken for a duplicate.
    assert_eq!(rt["batches_duplicated"], 0, "the taken-over actor reused the dead host's incarnation: {rt}");
    drop(hosts);
    let _ = std::fs::remove_dir_all(dir);
}

/// A host that dies mid-run: its actor's owner token is gone for
/// network.host_timeout + 15 s, the hub takes the id over and runs that
/// actor itself (its next incarnation), and the run completes. The hosts
/// prove themselves by mutual TLS alone (certificates by `cdp certs`, no
/// password); a host whose certificate another authority signed is refused.
#[test]
fn a_dead_host_s_actor_is_taken_over_and_the_run_completes() {
    let dir = scratch("takeover");
    let hosts = Hosts::new("t", &["act"]).unwrap();
    let certs = dir.join("certs");
    let foreign = dir.join("foreign");
    for (folder, names) in [(&certs, &["--hub", "10.201.0.1", "--hosts", "act"][..]), (&foreign, &["--hosts", "act"][..])] {
        let (ok, _, err) = run_bin("cdp", &[&["certs", "--dir", &folder.display().to_string()][..], names].concat()).unwrap();
        assert!(ok, "cdp certs: {err}");
    }
    // host_timeout 8 s: the actor is taken over after 23 s of silence.
    let config = |name: &str, tls: &Path| {
        let path = networked_config(&dir, name, "remote_actors = [1]", Auth::Tls(tls)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap().replace("host_timeout = 15.0", "host_timeout = 8.0");
        std::fs::write(&path, text).unwrap();
        path
    };
    let (hub_config, act_config, stranger_config) = (config("hub.toml", &certs.join("hub")), config("act.toml", &certs.join("act")), config("stranger.toml", &foreign.join("act")));
    let run_id = format!("take-{}", std::process::id());
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let args = |cmd: &[&str], config: &Path, out: &str| [s(cmd), s(&["--config", &config.display().to_string(), "--run-id", &run_id, "--out", &dir.join(out).display().to_string()])].concat();
    // Long enough to outlast the silence: the hub's own actor goes on meanwhile,
    // at up to 2 600 steps/s while exploring (seen), so 60000 steps could end
    // before the takeover at 23 s.
    let longer = s(&["--set", "schedule.explore_steps=120000", "--set", "schedule.skill_steps=3000"]);
    let cdp = bin("cdp").unwrap();
    let hub_log = dir.join("hub.txt");
    let mut hub = hosts.spawn(0, &hub_log, &cdp, &[args(&["run", "--progress-every", "1"], &hub_config, "hub"), longer.clone()].concat()).unwrap();
    let act_log = dir.join("actors.txt");
    let _actors = hosts.spawn(1, &act_log, &cdp, &[args(&["join"], &act_config, "act"), longer.clone()].concat()).unwrap();
    let stranger_log = dir.join("stranger.txt");
    let mut stranger = hosts.spawn(1, &stranger_log, &cdp, &[args(&["join"], &stranger_config, "stranger"), longer].concat()).unwrap();
    assert!(!wait(&mut stranger, Duration::from_secs(60), "the host of another authority", &stranger_log).unwrap(), "a host of another authority joined:\n{}", tail(&stranger_log, 20));
    assert!(std::fs::read_to_string(&stranger_log).unwrap().contains("no hub of this run"), "{}", tail(&stranger_log, 20));
    let hub_bridge = std::fs::read_to_string(dir.join("hub/logs/bridge.log")).unwrap_or_default();
    assert!(hub_bridge.contains("refused at the TLS handshake") && !hub_bridge.contains("open file limit"), "the foreign certificate was not reported as such:\n{hub_bridge}");

    wait_for_line(&hub_log, Duration::from_secs(120), |l| l.contains("actors 2/2") && env_steps(l).is_some_and(|n| n >= 1000)).unwrap();
    // The actors' host dies: every process in it, at once.
    let out = Command::new("ip").args(["netns", "pids", &hosts.names[1]]).output().unwrap();
    for pid in String::from_utf8_lossy(&out.stdout).split_whitespace().filter_map(|p| p.parse::<i32>().ok()) {
        // SAFETY: kill(2) of a process inside a namespace this test made.
        unsafe {
            libc::kill(pid, libc::SIGKILL);
        }
    }

    assert!(wait(&mut hub, Duration::from_secs(300), "the hub's cdp run", &hub_log).unwrap(), "the run did not complete without its host:\n{}", tail(&hub_log, 30));
    let text = std::fs::read_to_string(&hub_log).unwrap();
    assert!(text.contains("running the actor on this host"), "{}", tail(&hub_log, 30));
    let rt = Launched::json(&dir.join("hub"), "runtime.json").unwrap();
    let seen: Vec<(u64, u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap(), a[2].as_u64().unwrap())).collect();
    assert!(seen.iter().any(|&(a, inc, n)| a == 1 && inc == 0 && n > 0), "no batch of remote actor 1 before its host died: {rt}");
    assert!(seen.iter().any(|&(a, inc, n)| a == 1 && inc == 1 && n > 0), "no batch of the taken-over actor 1 (incarnation 1): {rt}");
    let procs = Launched::json(&dir.join("hub"), "processes.json").unwrap();
    // The hub's bridge outlives its dead spoke (a TLS write to it once raised SIGPIPE).
    let bridge = procs.as_array().unwrap().iter().find(|p| p["name"] == "bridge").unwrap_or_else(|| panic!("no bridge in {procs}"));
    assert_eq!(bridge["restarts"], 0, "the hub's bridge died with its spoke: {bridge}");
    let taken: Vec<&serde_json::Value> = procs.as_array().unwrap().iter().filter(|p| p["taken_over"] == true).collect();
    assert_eq!(taken.len(), 1, "{procs}");
    assert_eq!(taken[0]["name"], "actor-1", "{procs}");
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}
