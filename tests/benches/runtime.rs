//! Runtime benchmarks, side by side in one run:
//!
//! 1. transition-batch throughput and one-way latency over iceoryx2 (a
//!    publisher thread and a subscriber thread, the shared-memory path the
//!    processes use) against memcpy of the same bytes;
//! 2. total env steps/s with 1, 2 and 4 `cdp-actor run` processes (acting
//!    with a published 2 x 300 policy) against the single-process loop doing
//!    the same work (env step + the same policy forward, no IPC);
//! 3. SAC updates/s (batch 256, 2 x 300) while 2 actors run, against the
//!    updates alone;
//! 4. the recorder (`cdp record`) beside 1, 2 and 4 actors: the
//!    transition stream's rate with it against without it, and what it
//!    writes (messages/s, MB/s before compression, batches missed).
//!
//! `cargo bench --profile release --workspace --bench runtime [-- --quick]`.
//! Needs the workspace binaries (`cargo build --release --workspace`).
//! Figures only; nothing here asserts on time.

use std::time::{Duration, Instant};

use anyhow::Result;
use cdp_learner::sac::{Sac, SacBatch};
use cdp_shared::schema::SacConfig;
use cdp_shared::env::{EnvConfig, StepBatch};
use cdp_shared::ipc::RunIpc;
use cdp_shared::policy::Policy;
use cdp_shared::runtime::RuntimeConfig;
use cdp_shared::wire::{BatchHeader, BatchLayout, BatchShape, Phase};
use iceoryx2::prelude::PortFactory;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

mod common;
use common::{actors_steps_per_s, monotonic_ns, percentile, random_policy};


/// 1. Batches of `transitions` HalfCheetah transitions: iceoryx2 vs memcpy.
fn ipc_vs_memcpy(run: &str, transitions: usize, batches: usize) -> Result<()> {
    let layout = BatchLayout { count: transitions, obs: 17, act: 6, state: 18 };
    let words = layout.words();
    let bytes = words * 4;
    let rt = RuntimeConfig { actors: 1, queue_batches: 8, ..Default::default() };
    let qos = rt.qos(words, 0);
    let _files = cdp_shared::ipc::RunFilesGuard(run.to_string());
    let ipc = RunIpc::new(run)?;
    let source: Vec<f32> = (0..words).map(|i| i as f32).collect();

    // Baseline: copy the same bytes, batch after batch.
    let mut dest = vec![0.0f32; words];
    let t0 = Instant::now();
    for b in 0..batches {
        dest.copy_from_slice(&source);
        dest[0] = b as f32;
        std::hint::black_box(&mut dest);
    }
    let memcpy_s = t0.elapsed().as_secs_f64();

    // Throughput: the publisher writes each batch into a loaned slice (one
    // copy, as an actor writes rows) and sends; the subscriber reads one word.
    // The header's actor field says which part a batch belongs to (0 warm-up,
    // 1 throughput, 2 latency); the reader stops after 3 s without a batch, so
    // a batch lost while the connection forms cannot hang the benchmark.
    let reader = {
        let ipc = ipc.clone();
        std::thread::spawn(move || -> Result<(usize, f64, Vec<f64>)> {
            let node = ipc.node("bench-sub")?;
            let sub = ipc.batch_subscriber(&node, &qos, Some(8))?;
            let (mut count, mut first, mut last) = (0usize, None::<Instant>, Instant::now());
            let mut lat = Vec::new();
            let mut idle = Instant::now();
            while lat.len() < batches && idle.elapsed() < Duration::from_secs(3) {
                let Some(s) = sub.receive()? else {
                    std::hint::spin_loop();
                    continue;
                };
                idle = Instant::now();
                std::hint::black_box(s.payload()[words - 1]);
                match s.header().actor {
                    1 => {
                        first.get_or_insert_with(Instant::now);
                        last = Instant::now();
                        count += 1;
                    }
                    2 => lat.push((monotonic_ns().saturating_sub(s.header().seq)) as f64 * 1e-3),
                    _ => {}
                }
            }
            let secs = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64());
            Ok((count, secs, lat))
        })
    };
    let node = ipc.node("bench-pub")?;
    let service = ipc.transitions(&node, &qos)?;
    let publisher = ipc.batch_publisher(&service, &qos)?;
    while service.dynamic_config().number_of_subscribers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    publisher.update_connections()?;
    let shape = BatchShape { obs_dim: 17, act_dim: 6, state_dim: 18, skills: 10 };
    let send = |part: u32, seq: u64| -> Result<usize> { publisher.send(BatchHeader::new(part, seq, 0, transitions as u32, shape, Phase::Exploration), &source) };
    // Warm up until the subscriber takes batches (a new publisher's connection
    // can form a moment after its first sends; those reach nobody).
    let mut b = 0;
    loop {
        let reached = send(0, b)?;
        b += 1;
        if reached > 0 && b > 100 {
            break;
        }
    }
    for b in 0..batches {
        send(1, b as u64)?;
    }
    // Latency: one batch at a time, 200 us apart (no queueing); the send time
    // travels in the header's seq field.
    for _ in 0..batches {
        send(2, monotonic_ns())?;
        let until = Instant::now() + Duration::from_micros(200);
        while Instant::now() < until {
            std::hint::spin_loop();
        }
    }
    let (count, ipc_s, mut lat) = reader.join().expect("reader thread")?;
    anyhow::ensure!(count > 1 && lat.len() > 1, "the subscriber received {count} throughput and {} latency batches of {batches}", lat.len());
    if count < batches || lat.len() < batches {
        println!("(note: {count} of {batches} throughput and {} of {batches} latency batches arrived)", lat.len());
    }
    let batches_got = count;
    let mb = (bytes * batches_got) as f64 / 1e6;
    println!(
        "transition batches of {transitions} HalfCheetah transitions ({:.1} KB): iceoryx2 {:.0} batches/s = {:.0} MB/s; memcpy {:.0} MB/s; iceoryx2 / memcpy = {:.3}; one-way latency median {:.1} us, p99 {:.1} us",
        bytes as f64 / 1e3,
        batches_got as f64 / ipc_s,
        mb / ipc_s,
        (bytes * batches) as f64 / 1e6 / memcpy_s,
        (memcpy_s / batches as f64) / (ipc_s / batches_got as f64),
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99),
    );
    Ok(())
}

/// 2 (baseline). The same work in one process: `envs` envs stepped with the same policy forward.
fn single_process_steps_per_s(env: &str, envs: usize, secs: f64) -> Result<f64> {
    let mut e = EnvConfig::by_name(env)?.build(envs, 1)?;
    let spec = e.spec().clone();
    let (shape, weights) = random_policy(spec.obs_dim + 10, spec.act_dim, &mut ChaCha8Rng::seed_from_u64(3));
    let policy = Policy::from_flat(shape, &weights, Device::Cpu)?;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut obs = vec![0.0; envs * spec.obs_dim];
    let mut out = StepBatch::new(&spec, envs);
    e.reset_all(&mut obs)?;
    let (d, k, a) = (spec.obs_dim, 10, spec.act_dim);
    let t0 = Instant::now();
    let mut steps = 0u64;
    while t0.elapsed().as_secs_f64() < secs {
        let mut x = vec![0.0f32; envs * (d + k)];
        for i in 0..envs {
            x[i * (d + k)..i * (d + k) + d].copy_from_slice(&obs[i * d..(i + 1) * d]);
            x[i * (d + k) + d + i % k] = 1.0;
        }
        let noise: Vec<f32> = (0..envs * a).map(|_| rng.sample(rand_distr::StandardNormal)).collect();
        let act = policy.act(&Tensor::from_slice(&x).reshape([envs as i64, (d + k) as i64]), Some(&Tensor::from_slice(&noise).reshape([envs as i64, a as i64])));
        let act: Vec<f32> = Vec::try_from(act.flatten(0, -1))?;
        e.step(&act, &mut out)?;
        obs.copy_from_slice(&out.obs);
        steps += envs as u64;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

/// 3. SAC updates/s at HalfCheetah's shapes for `secs`.
fn sac_updates_per_s(secs: f64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (in_dim, act) = (27, 6);
    let mut sac = Sac::new(in_dim, act, SacConfig::skills(), Device::Cpu, &mut rng);
    let batch = SacBatch::random(256, in_dim, act);
    for _ in 0..5 {
        sac.update(&batch, &mut rng);
    }
    let t0 = Instant::now();
    let mut n = 0;
    while t0.elapsed().as_secs_f64() < secs {
        sac.update(&batch, &mut rng);
        n += 1;
    }
    n as f64 / t0.elapsed().as_secs_f64()
}

fn main() -> Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let secs = if quick { 1.5 } else { 5.0 };
    cdp_learner::cpu::tune_for_tensors();
    tch::set_num_threads(1);
    println!("runtime benchmarks ({} mode, {} CPUs, libtorch threads 1)", if quick { "quick" } else { "full" }, std::thread::available_parallelism().map_or(0, |n| n.get()));
    let run = format!("bench-ipc-{}", std::process::id());
    ipc_vs_memcpy(&run, 10, if quick { 2_000 } else { 20_000 })?;
    ipc_vs_memcpy(&format!("{run}-big"), 160, if quick { 2_000 } else { 20_000 })?;

    for env in ["nav2d", "half_cheetah"] {
        let base = single_process_steps_per_s(env, 1, secs)?;
        let mut line = format!("{env}: single-process loop (1 env, policy forward) {base:.0} steps/s");
        for actors in [1, 2, 4] {
            let rate = actors_steps_per_s(env, actors, 1, secs, None, None)?.steps_per_s;
            line += &format!(" | {actors} actor(s) {rate:.0} steps/s ({:.2}x)", rate / base);
        }
        println!("{line}");
    }

    // 4. The recorder beside the actors.
    let log = std::env::temp_dir().join(format!("bench-record-{}.mcap", std::process::id()));
    for env in ["nav2d", "half_cheetah"] {
        let spec = EnvConfig::by_name(env)?.spec()?;
        let bytes_per_step = 4.0 * (4 + 2 * spec.obs_dim + spec.act_dim + spec.state_dim + 1) as f64;
        for actors in [1, 2, 4] {
            let plain = actors_steps_per_s(env, actors, 1, secs, None, None)?.steps_per_s;
            let d = actors_steps_per_s(env, actors, 1, secs, Some(&log), None)?;
            let (with, rec) = (d.steps_per_s, d.recorded);
            println!(
                "recorder, {env}, {actors} actor(s): transitions {with:.0} steps/s = {:.1} MB/s with it, {plain:.0} without ({:.2}x); it wrote {:.0} messages/s, {:.1} MB/s ({:.2}x the transition stream), batches missed {}",
                with * bytes_per_step / 1e6,
                with / plain,
                rec.messages_per_s,
                rec.mb_per_s,
                rec.mb_per_s / (with * bytes_per_step / 1e6).max(1e-9),
                rec.batches_missed
            );
        }
    }
    let _ = std::fs::remove_file(&log);

    let alone = sac_updates_per_s(secs);
    // Two HalfCheetah actors stepping as fast as they can while the updates run.
    let handle = std::thread::spawn(move || actors_steps_per_s("half_cheetah", 2, 1, secs + 3.0, None, None).map(|r| r.steps_per_s));
    std::thread::sleep(Duration::from_secs(2));
    let with_actors = sac_updates_per_s(secs);
    let actor_rate = handle.join().expect("actor thread")?;
    println!(
        "SAC updates/s (batch 256, 2x300, HalfCheetah shapes, 1 thread): alone {alone:.0}, with 2 actors running ({actor_rate:.0} env steps/s) {with_actors:.0} ({:.2}x)",
        with_actors / alone
    );
    Ok(())
}
