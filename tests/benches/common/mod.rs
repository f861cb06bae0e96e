//! What the runtime benchmarks share: clocks, throwaway configs, a random
//! policy, the env-steps/s measurement of actor processes, and the loopback
//! stand-in for "another host" (a process tree in memory of its own, talking
//! to a hub bridge on 127.0.0.1).

// Each benchmark uses its own part of this module.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use cdp_shared::env::EnvConfig;
use cdp_shared::ipc::{self, RunIpc};
use cdp_shared::wire::{BatchLayout, Control, Phase, PolicyShape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// A throwaway run's config for the actors.
pub fn actor_config(dir: &Path, env: &str, actors: usize, envs: usize, batch_steps: usize, across: Option<&Across>) -> Result<PathBuf> {
    let path = dir.join(format!("bench-{env}-{actors}-{batch_steps}-{}.toml", std::process::id()));
    let mut text = format!(
        "skills = 10\nseed = 1\n[env]\nname = \"{env}\"\n[runtime]\nactors = {actors}\nenvs_per_actor = {envs}\nbatch_steps = {batch_steps}\nqueue_batches = 8\nstatus_every = 0.5\n"
    );
    if let Some(a) = across {
        let ids: Vec<String> = (0..actors).map(|a| a.to_string()).collect();
        text += &format!("[network]\nhub = \"tcp/127.0.0.1:{}\"\nremote_actors = [{}]\npassword_file = \"{}\"\n", a.port, ids.join(", "), a.password.display());
    }
    std::fs::write(&path, text)?;
    if across.is_none() {
        return Ok(path);
    }
    // Every host reads the same resolved file (the bridges compare it).
    let resolved = dir.join(format!("bench-{env}-{actors}-{batch_steps}-{}-resolved.toml", std::process::id()));
    let out = Command::new(cdp_tests::bin("cdp-learner")?).args(["resolve", "--config"]).arg(&path).arg("--write").arg(&resolved).output()?;
    let _ = std::fs::remove_file(&path);
    anyhow::ensure!(out.status.success(), "resolving {}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
    Ok(resolved)
}

pub fn random_policy(in_dim: usize, act: usize, rng: &mut ChaCha8Rng) -> (PolicyShape, Vec<f32>) {
    let shape = PolicyShape { dims: vec![in_dim, 300, 300, 2 * act], act_dim: act, log_std_min: -5.0, log_std_max: 2.0 };
    let w = (0..shape.words()).map(|_| rng.random_range(-0.05f32..0.05)).collect();
    (shape, w)
}

/// What the recorder reported while the actors ran.
#[derive(Default)]
pub struct Recorded {
    pub messages_per_s: f64,
    pub mb_per_s: f64,
    pub batches_missed: u64,
}

/// Env steps/s the learner (this process) receives from `actors` actor
/// processes over `secs`, with a recorder writing every stream to `record`
/// if given; `across`: the actors run on "another host" (`cdp join` in
/// memory of its own, over a bridge on loopback).
/// What actor processes delivered to a reader here.
pub struct Delivery {
    pub steps_per_s: f64,
    pub recorded: Recorded,
    /// Across hosts: the hub bridge's CPU time (user + system) per batch it carried, in us.
    pub hub_cpu_us_per_batch: Option<f64>,
}

/// Env steps/s that `actors` actor processes deliver here: on this host, or
/// with `across = (hub, hosts)` on `hosts` other hosts (1: one `cdp join`
/// runs them all; `actors`: one host, one `cdp join --actors i`, per actor).
pub fn actors_steps_per_s(env: &str, actors: usize, envs: usize, secs: f64, record: Option<&Path>, across: Option<(&Across, usize)>) -> Result<Delivery> {
    let dir = std::env::temp_dir();
    let (across, hosts) = (across.map(|a| a.0), across.map_or(0, |a| a.1));
    anyhow::ensure!(across.is_none() || hosts == 1 || hosts == actors, "the actors go on one other host or one host each, not on {hosts}");
    let config = actor_config(&dir, env, actors, envs, 10, across)?;
    let run = format!("bench-{env}-{actors}-{}", std::process::id());
    // The hub's bridge first, so that it takes the policy and control sent next.
    let _files = cdp_shared::ipc::RunFilesGuard(run.clone());
    let _hub = across.map(|a| a.hub(&config, &run)).transpose()?;
    let ipc = RunIpc::new(&run)?;
    let node = ipc.node("bench-learner")?;
    let spec = EnvConfig::by_name(env)?.spec()?;
    let rt = cdp_shared::runtime::ProcessSettings::from_file(&config)?.runtime;
    let layout = BatchLayout::for_run(&rt, &spec);
    let (shape, weights) = random_policy(spec.obs_dim + 10, spec.act_dim, &mut ChaCha8Rng::seed_from_u64(3));
    let qos = rt.qos(layout.words(), weights.len());
    let sub = ipc.batch_subscriber(&node, &qos, Some(rt.queue_batches))?;
    let control = ipc.publisher::<Control>(&node, &qos)?;
    let policy = ipc.policy_publisher(&ipc.policy(&node, &qos)?, &qos)?;
    policy.send(shape.header(Phase::Exploration, 1, &weights)?, &weights)?;
    let go = Control { phase: Phase::Exploration, stop: false, eval_seed: 0 };
    control.send(&go)?;
    let status = ipc.subscribe::<cdp_shared::wire::Status>(&node, &qos)?;
    let mut recorder = match record {
        Some(path) => {
            let child = Command::new(cdp_tests::bin("cdp")?)
                .args(["record", "--config"])
                .arg(&config)
                .args(["--run-id", &run, "--out"])
                .arg(path)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .context("starting cdp record")?;
            if !ipc::wait_for(Duration::from_secs(10), || ipc.live_nodes().is_ok_and(|n| n.iter().any(|(name, _)| name == "recorder"))) {
                anyhow::bail!("the recorder did not start");
            }
            Some(child)
        }
        None => None,
    };
    let mut children: Vec<Child> = match across {
        None => {
            let bin = cdp_tests::bin("cdp-actor")?;
            (0..actors)
                .map(|a| {
                    Command::new(&bin)
                        .args(["run", "--config"])
                        .arg(&config)
                        .args(["--run-id", &run, "--actor", &a.to_string()])
                        .stdout(Stdio::null())
                        .stderr(Stdio::null())
                        .spawn()
                        .context("starting cdp-actor")
                })
                .collect::<Result<_>>()?
        }
        Some(_) => {
            let join = |ids: Option<usize>, out: PathBuf| -> Result<Child> {
                let mut args = vec!["join".to_string(), "--config".into(), config.display().to_string(), "--run-id".into(), run.clone(), "--out".into(), out.display().to_string()];
                if let Some(i) = ids {
                    args.extend(["--actors".into(), i.to_string()]);
                }
                cdp_tests::private_memory(&[], &cdp_tests::bin("cdp")?, &args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().context("starting cdp join")
            };
            if hosts == 1 {
                vec![join(None, dir.join(format!("bench-join-{run}")))?]
            } else {
                (0..actors).map(|i| join(Some(i), dir.join(format!("bench-join-{run}")).join(i.to_string()))).collect::<Result<_>>()?
            }
        }
    };
    // Warm up until every actor acts with the policy, then count.
    let mut seen = std::collections::HashSet::new();
    let count = |seen: &mut std::collections::HashSet<u32>| -> Result<u64> {
        control.update_connections()?;
        policy.update_connections()?;
        let mut n = 0;
        while let Some(s) = sub.receive()? {
            if s.header().policy_version == 1 {
                seen.insert(s.header().actor);
                n += u64::from(s.header().count);
            }
        }
        Ok(n)
    };
    let warm = Instant::now();
    while seen.len() < actors && warm.elapsed() < Duration::from_secs(30) {
        count(&mut seen)?;
        std::thread::sleep(Duration::from_micros(200));
    }
    while status.next()?.is_some() {}
    let hub_pid = _hub.as_ref().map(|h| h.0.id());
    let hub_cpu0 = hub_pid.and_then(cdp_shared::runtime::cpu_seconds_of);
    let t0 = Instant::now();
    let mut steps = 0;
    let mut periods = Vec::new();
    while t0.elapsed().as_secs_f64() < secs {
        steps += count(&mut seen)?;
        while let Some(m) = status.next()? {
            if let Ok(cdp_shared::wire::Status::Recorder(r)) = m {
                periods.push((Instant::now(), r));
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    let rate = steps as f64 / t0.elapsed().as_secs_f64();
    let batches = steps as f64 / (envs * 10) as f64;
    let hub_cpu_us_per_batch = match (hub_pid, hub_cpu0) {
        (Some(pid), Some(c0)) => cdp_shared::runtime::cpu_seconds_of(pid).map(|c1| (c1 - c0) * 1e6 / batches.max(1.0)),
        _ => None,
    };
    // From the recorder's running totals between its first and last status in the window.
    let recorded = match (periods.first(), periods.last()) {
        (Some((t0, a)), Some((t1, b))) if t1 > t0 => {
            let dt = t1.duration_since(*t0).as_secs_f64();
            Recorded { messages_per_s: (b.messages - a.messages) as f64 / dt, mb_per_s: (b.data_bytes - a.data_bytes) as f64 / dt / 1e6, batches_missed: b.batches_missed }
        }
        _ => Recorded::default(),
    };
    control.send(&Control { stop: true, ..go })?;
    let stop_at = Instant::now();
    for c in children.iter_mut() {
        while c.try_wait()?.is_none() {
            control.update_connections()?;
            if stop_at.elapsed() > Duration::from_secs(10) {
                c.kill()?;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    if let Some(r) = recorder.as_mut() {
        // It finishes the log a second after the stop.
        let stop_at = Instant::now();
        while r.try_wait()?.is_none() {
            if stop_at.elapsed() > Duration::from_secs(10) {
                r.kill()?;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let _ = std::fs::remove_file(config);
    // What `cdp join` wrote for the "other host" (its logs, its config copy).
    let _ = std::fs::remove_dir_all(dir.join(format!("bench-join-{run}")));
    Ok(Delivery { steps_per_s: rate, recorded, hub_cpu_us_per_batch })
}

/// A hub on loopback for benchmarks across "hosts": the port, the password
/// file, and whether this machine can make the private memory (root).
pub struct Across {
    pub port: u16,
    pub password: PathBuf,
}

impl Across {
    /// `None` where private mount namespaces cannot be made (not root).
    pub fn new() -> Result<Option<Self>> {
        if unsafe { libc::geteuid() } != 0 {
            return Ok(None);
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let password = std::env::temp_dir().join(format!("bench-password-{}", std::process::id()));
        std::fs::write(&password, "bench\n")?;
        Ok(Some(Self { port, password }))
    }

    /// Start the hub's bridge (`cdp bridge --side hub`) for `run` here and
    /// wait until its local ends are open.
    pub fn hub(&self, config: &Path, run: &str) -> Result<KillOnDrop> {
        let child = Command::new(cdp_tests::bin("cdp")?)
            .args(["bridge", "--side", "hub", "--host", "bench-hub", "--config"])
            .arg(config)
            .args(["--run-id", run])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting cdp bridge --side hub")?;
        let guard = KillOnDrop(child);
        let ipc = RunIpc::new(run)?;
        anyhow::ensure!(
            ipc::wait_for(Duration::from_secs(20), || ipc.live_nodes().is_ok_and(|n| n.iter().any(|(name, _)| name == "bridge-hub"))),
            "the hub's bridge did not come up"
        );
        Ok(guard)
    }
}

impl Drop for Across {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.password);
    }
}

/// A child process stopped (SIGTERM, then SIGKILL) when dropped.
pub struct KillOnDrop(pub Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // SAFETY: kill(2) of a child we started and have not reaped.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
        }
        let start = Instant::now();
        while self.0.try_wait().ok().flatten().is_none() && start.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
