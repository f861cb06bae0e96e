//! Across-hosts benchmarks: what the Zenoh bridge costs against shared memory,
//! side by side in one run. "Another host" is a process tree in a mount
//! namespace of its own (private, empty /dev/shm and /tmp/cdp_iox2), so it
//! shares no memory with this one and reaches it only through the bridges,
//! over TCP on 127.0.0.1 with user/password authentication.
//!
//! 1. transition batches (HalfCheetah, 10 and 160 transitions) from a
//!    publisher process to a subscriber here: batches/s and one-way latency,
//!    directly over iceoryx2 (the baseline: the same publisher process, in
//!    this memory) against publisher -> spoke bridge -> Zenoh -> hub bridge
//!    -> subscriber;
//! 2. env steps/s that 2 actor processes deliver (Nav2D, HalfCheetah; a
//!    published 2 x 300 policy): `cdp-actor run` here against `cdp join` on
//!    the other "host";
//! 3. scaling: 1, 2, 4 and 8 Nav2D actors, each on a "host" of its own (a
//!    `cdp join --actors i` in memory of its own), against as many here, with
//!    the hub bridge's CPU per batch.
//!
//! `cargo bench --profile release --workspace --bench hosts [-- --quick]`.
//! Needs root (mount namespaces) and the workspace binaries. Figures only.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::RunIpc;
use cdp_shared::runtime::ProcessSettings;
use cdp_shared::wire::{BatchHeader, BatchLayout, BatchShape, Phase};
use iceoryx2::prelude::PortFactory;

mod common;
use common::{actor_config, actors_steps_per_s, monotonic_ns, percentile, Across, KillOnDrop};

/// The run's batch layout and stream sizes, as every process computes them.
fn sizes(config: &Path) -> Result<(BatchLayout, cdp_shared::ipc::Qos, usize)> {
    let settings = ProcessSettings::from_file(config)?;
    let spec = settings.env.spec()?;
    let layout = BatchLayout::for_run(&settings.runtime, &spec);
    // The bridge's sizes: policies up to 2^16 words.
    Ok((layout, settings.runtime.qos(layout.words(), 1 << 16), settings.runtime.queue_batches))
}

/// The publisher process (this binary, `--publish CONFIG RUN N [--bridge]`),
/// as actor 0: warm-up batches (part 0), N back to back (part 1), then N one
/// at a time, 1 ms apart, with the send time in the header's seq field (part
/// 2); the part rides in the policy version field. With --bridge it first
/// starts this host's spoke bridge, which claims actor 0 from the hub.
fn publish(config: &Path, run: &str, n: usize, bridge: bool) -> Result<()> {
    let _spoke = if bridge {
        let child = Command::new(cdp_tests::bin("cdp")?)
            .args(["bridge", "--side", "spoke", "--host", "bench-spoke", "--actors", "0", "--config"])
            .arg(config)
            .args(["--run-id", run])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting cdp bridge --side spoke")?;
        let guard = KillOnDrop(child);
        let ipc = RunIpc::new(run)?;
        if !cdp_shared::ipc::wait_for(Duration::from_secs(30), || ipc.live_nodes().is_ok_and(|v| v.iter().any(|(name, _)| name == "bridge-spoke"))) {
            bail!("the spoke bridge did not join the hub");
        }
        Some(guard)
    } else {
        None
    };
    let (layout, qos, _) = sizes(config)?;
    let words = layout.words();
    let ipc = RunIpc::new(run)?;
    let node = ipc.node("bench-publisher")?;
    let service = ipc.transitions(&node, &qos)?;
    let publisher = ipc.batch_publisher(&service, &qos)?;
    while service.dynamic_config().number_of_subscribers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    publisher.update_connections()?;
    let source: Vec<f32> = (0..words).map(|i| i as f32).collect();
    let shape = BatchShape { obs_dim: layout.obs as u32, act_dim: layout.act as u32, state_dim: layout.state as u32, skills: 10 };
    let send = |part: u64, seq: u64| -> Result<usize> { publisher.send(BatchHeader::new(0, seq, part, layout.count as u32, shape, Phase::Exploration), &source) };
    // A new connection can form a moment after the first sends: warm up first.
    for b in 0..200 {
        send(0, b)?;
    }
    std::thread::sleep(Duration::from_millis(500));
    for b in 0..n {
        send(1, b as u64)?;
    }
    for _ in 0..n {
        send(2, monotonic_ns())?;
        let until = Instant::now() + Duration::from_millis(1);
        while Instant::now() < until {
            std::hint::spin_loop();
        }
    }
    // Let the bridge carry the last ones before it is stopped.
    std::thread::sleep(Duration::from_secs(2));
    Ok(())
}

struct Carried {
    batches_per_s: f64,
    mb_per_s: f64,
    p50_us: f64,
    p99_us: f64,
    arrived: usize,
}

/// 1. Receive what a publisher process sends, directly or across the bridges.
fn batches(config: &Path, n: usize, across: Option<&Across>) -> Result<Carried> {
    let run = format!("bench-hosts-{}-{}", std::process::id(), monotonic_ns() % 1_000_000);
    let _files = cdp_shared::ipc::RunFilesGuard(run.clone());
    let _hub = across.map(|a| a.hub(config, &run)).transpose()?;
    let (layout, qos, queue) = sizes(config)?;
    let ipc = RunIpc::new(&run)?;
    let node = ipc.node("bench-subscriber")?;
    let sub = ipc.batch_subscriber(&node, &qos, Some(queue))?;
    let me = std::env::current_exe()?;
    let mut args = vec!["--publish".to_string(), config.display().to_string(), run.clone(), n.to_string()];
    let mut cmd = match across {
        Some(_) => {
            args.push("--bridge".into());
            cdp_tests::private_memory(&[], &me, &args)
        }
        None => {
            let mut c = Command::new(&me);
            c.args(&args);
            c
        }
    };
    let _publisher = KillOnDrop(cmd.stdout(Stdio::null()).spawn().context("starting the publisher process")?);
    let (mut count, mut first, mut last) = (0usize, None::<Instant>, Instant::now());
    let mut lat = Vec::new();
    let start = Instant::now();
    let mut idle = Instant::now();
    while lat.len() < n && (count + lat.len() == 0 || idle.elapsed() < Duration::from_secs(5)) {
        anyhow::ensure!(start.elapsed() < Duration::from_secs(120), "no batch arrived within 120 s");
        let Some(s) = sub.receive()? else {
            std::thread::sleep(Duration::from_micros(20));
            continue;
        };
        idle = Instant::now();
        match s.header().policy_version {
            1 => {
                first.get_or_insert_with(Instant::now);
                last = Instant::now();
                count += 1;
            }
            2 => lat.push(monotonic_ns().saturating_sub(s.header().seq) as f64 * 1e-3),
            _ => {}
        }
    }
    anyhow::ensure!(count > 1 && lat.len() > 1, "{count} throughput and {} latency batches of {n} arrived", lat.len());
    let secs = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64()).max(1e-9);
    let bytes = layout.words() * 4;
    Ok(Carried {
        batches_per_s: count as f64 / secs,
        mb_per_s: (count * bytes) as f64 / secs / 1e6,
        p50_us: percentile(&mut lat, 0.5),
        p99_us: percentile(&mut lat, 0.99),
        arrived: count + lat.len(),
    })
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--publish") {
        let n: usize = args.get(4).context("--publish CONFIG RUN N")?.parse()?;
        return publish(Path::new(&args[2]), &args[3], n, args.get(5).map(String::as_str) == Some("--bridge"));
    }
    let quick = args.iter().any(|a| a == "--quick");
    let Some(across) = Across::new()? else {
        println!("across-hosts benchmarks: skipped (they make mount namespaces and need root)");
        return Ok(());
    };
    let (n, secs) = if quick { (1_000, 3.0) } else { (10_000, 10.0) };
    println!("across-hosts benchmarks ({} mode, {} CPUs; the bridge over TCP on 127.0.0.1)", if quick { "quick" } else { "full" }, std::thread::available_parallelism().map_or(0, |n| n.get()));
    let dir = std::env::temp_dir();
    for transitions in [10, 160] {
        let config = actor_config(&dir, "half_cheetah", 1, 1, transitions, Some(&across))?;
        let shm = batches(&config, n, None)?;
        let bridged = batches(&config, n, Some(&across))?;
        println!(
            "transition batches of {transitions} HalfCheetah transitions: shared memory {:.0} batches/s ({:.0} MB/s), latency median {:.1} us p99 {:.1} us | \
             across the bridge {:.0} batches/s ({:.0} MB/s, {:.3}x), latency median {:.1} us p99 {:.1} us | arrived {} and {} of {}",
            shm.batches_per_s,
            shm.mb_per_s,
            shm.p50_us,
            shm.p99_us,
            bridged.batches_per_s,
            bridged.mb_per_s,
            bridged.batches_per_s / shm.batches_per_s,
            bridged.p50_us,
            bridged.p99_us,
            shm.arrived,
            bridged.arrived,
            2 * n
        );
        let _ = std::fs::remove_file(config);
    }
    for env in ["nav2d", "half_cheetah"] {
        let here = actors_steps_per_s(env, 2, 1, secs, None, None)?.steps_per_s;
        let remote = actors_steps_per_s(env, 2, 1, secs, None, Some((&across, 1)))?.steps_per_s;
        println!("{env}, 2 actors: on this host {here:.0} env steps/s, on another host through the bridge {remote:.0} ({:.2}x)", remote / here);
    }
    // 3. Scaling: n actors on n other hosts (one `cdp join` each) against n here.
    for n in [1, 2, 4, 8] {
        let here = actors_steps_per_s("nav2d", n, 1, secs, None, None)?.steps_per_s;
        let spread = actors_steps_per_s("nav2d", n, 1, secs, None, Some((&across, n)))?;
        println!(
            "nav2d, {n} actor host(s) of one actor each: {:.0} env steps/s at the learner, {n} actors here {here:.0} ({:.2}x); the hub's bridge {:.0} us of CPU per batch",
            spread.steps_per_s,
            spread.steps_per_s / here,
            spread.hub_cpu_us_per_batch.unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
