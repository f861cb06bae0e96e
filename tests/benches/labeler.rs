//! Web labeler latency: from a person's answer (the page's POST
//! /api/answer returning) to the learner receiving it over iceoryx2.
//!
//! The bench plays the learner: it starts `cdp-labeler run --human` on a
//! run of its own, publishes queries one at a time, answers each over HTTP
//! as the page does, and times the answer's arrival on the labels stream.
//! Baseline in the same run: the same HTTP round trip to /api/state alone.
//!
//! `cargo bench --profile release --workspace --bench labeler [-- --quick]`.
//! Needs the workspace binaries. Figures only; nothing here asserts on time.

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::RunIpc;
use cdp_shared::wire::{Control, LabelerMsg, Phase, Query, Segment};
use cdp_tests::{bin, config_file, http};

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() -> Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let n = if quick { 30 } else { 300 };
    let run = format!("bench-labeler-{}", std::process::id());
    let config = config_file("nav2d_smoke.toml");
    let _files = cdp_shared::ipc::RunFilesGuard(run.clone());
    let ipc = RunIpc::new(&run)?;
    let node = ipc.node("bench-learner")?;
    let qos = cdp_shared::runtime::ProcessSettings::from_file(&config)?.runtime.qos(0, 0);
    let control = ipc.publisher::<Control>(&node, &qos)?;
    let queries = ipc.publisher::<Query>(&node, &qos)?;
    let labels = ipc.subscribe::<LabelerMsg>(&node, &qos)?;
    control.send(&Control { phase: Phase::Exploration, stop: false, eval_seed: 0 })?;

    let mut child = Command::new(bin("cdp-labeler")?)
        .args(["run", "--config", config.to_str().unwrap(), "--run-id", &run, "--human", "--bind", "127.0.0.1:0"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting cdp-labeler --human")?;
    // Its log, read to the end (a closed pipe would end it), the address sent on.
    let stderr = child.stderr.take().context("the labeler's stderr")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            // The log line (maybe coloured) holds `url=http://HOST:PORT/`.
            if let Some(i) = line.find("http://") {
                let _ = tx.send(line[i + 7..].split('/').next().unwrap_or_default().to_string());
            }
        }
    });
    let addr = rx.recv_timeout(Duration::from_secs(30)).context("the labeler never printed its address")?;
    // The labeler's Hello first.
    let waited = Instant::now();
    while labels.next()?.is_none() {
        if waited.elapsed() > Duration::from_secs(10) {
            bail!("no Hello from the labeler");
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    let seg = |x: f32| Segment { obs: vec![x; 50], states: vec![x; 50], true_rewards: vec![0.0; 25] };
    let (mut to_learner, mut round_trip) = (Vec::new(), Vec::new());
    for id in 0..n {
        queries.send(&Query { id, asked_at: id, left: seg(0.1), right: seg(-0.1) })?;
        // Until the page shows it.
        loop {
            let (_, state) = http(&addr, "GET", "/api/state", "")?;
            if state.contains(&format!("\"id\":{id},")) {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let t = Instant::now();
        let (_, _) = http(&addr, "GET", "/api/state", "")?;
        round_trip.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let (code, body) = http(&addr, "POST", "/api/answer", &format!("{{\"query\": {id}, \"answer\": \"left\"}}"))?;
        if code != 200 {
            bail!("answer refused: {code} {body}");
        }
        loop {
            if let Some(s) = labels.next()? {
                if let Ok(LabelerMsg::Answer { query, .. }) = s {
                    if query == id {
                        break;
                    }
                }
            }
            if t.elapsed() > Duration::from_secs(5) {
                bail!("answer {id} never reached the learner");
            }
            std::thread::sleep(Duration::from_micros(100));
        }
        to_learner.push(t.elapsed().as_secs_f64() * 1e3);
    }
    control.send(&Control { phase: Phase::Exploration, stop: true, eval_seed: 0 })?;
    let _ = child.wait();
    println!(
        "web labeler, {n} answers: POST /api/answer -> the learner has it: median {:.2} ms, p99 {:.2} ms, max {:.2} ms (target < 50 ms); baseline GET /api/state round trip median {:.2} ms",
        percentile(&mut to_learner.clone(), 0.5),
        percentile(&mut to_learner.clone(), 0.99),
        percentile(&mut to_learner, 1.0),
        percentile(&mut round_trip, 0.5)
    );
    Ok(())
}
