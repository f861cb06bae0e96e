//! SAC update benchmark: our tch update against the same update in PyTorch
//! eager from Python, and against this machine's matmul throughput.
//!
//! `cargo bench --profile release -p cdp-learner --bench sac [-- --quick]` prints, for batch 256
//! and 2 x 300 networks, at Nav2D's shapes (s ++ onehot(z): 2 + 10 inputs, 2
//! actions) and HalfCheetah's (17 + 10, 6):
//! 1. updates/s of `Sac::update` and of `benches/sac_reference.py` (PyTorch
//!    eager, the same thread count), and their ratio (target > 1);
//! 2. the update's matmul FLOPs divided by its time, against the time the same
//!    matmuls take alone (target >= 60%).
//! The PyTorch side needs `deploy/setup.sh --torch-python`; without it that
//! column is skipped with a note.

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::Instant;

use cdp_learner::sac::{Sac, SacBatch, SacConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

const BATCH: i64 = 256;
const HIDDEN: [i64; 2] = [300, 300];

fn layers(i: i64, o: i64) -> Vec<(i64, i64)> {
    let dims = [&[i][..], &HIDDEN, &[o]].concat();
    dims.windows(2).map(|w| (w[0], w[1])).collect()
}

/// One matmul shape: `batch` independent (m x k) . (k x n) products, run `count` times per update.
#[derive(Clone, Copy)]
struct Mm {
    batch: i64,
    m: i64,
    k: i64,
    n: i64,
    count: usize,
}

/// The matmuls one update needs. The actor's layers are plain matmuls; the twin
/// critics run as one batched matmul of 2 per layer (as `Sac` runs them; the
/// PyTorch baseline runs two networks, the same arithmetic).
fn update_matmuls(in_dim: i64, act: i64) -> Vec<Mm> {
    let (a, q) = (layers(in_dim, 2 * act), layers(in_dim + act, 1));
    let b = BATCH;
    let mut v = Vec::new();
    let fwd = |v: &mut Vec<Mm>, net: &[(i64, i64)], batch: i64| net.iter().for_each(|&(i, o)| v.push(Mm { batch, m: b, k: i, n: o, count: 1 }));
    // Backward: grads of the weights being trained (o x b x i), grads of the inputs
    // (b x o x i) of every layer whose input needs one. The actor's loss needs no
    // critic weight gradients.
    let bwd = |v: &mut Vec<Mm>, net: &[(i64, i64)], batch: i64, weights: bool, first_input: bool| {
        for (k, &(i, o)) in net.iter().enumerate() {
            if weights {
                v.push(Mm { batch, m: o, k: b, n: i, count: 1 });
            }
            if k > 0 || first_input {
                v.push(Mm { batch, m: b, k: o, n: i, count: 1 });
            }
        }
    };
    fwd(&mut v, &a, 1); // target: a' ~ pi(x')
    fwd(&mut v, &q, 2); // target: Q'_1, Q'_2
    fwd(&mut v, &q, 2); // critic loss
    bwd(&mut v, &q, 2, true, false);
    fwd(&mut v, &a, 1); // actor loss: a~ ~ pi(x)
    fwd(&mut v, &q, 2);
    bwd(&mut v, &q, 2, false, true); // through Q to a~
    bwd(&mut v, &a, 1, true, false);
    v
}

fn flops(mm: &[Mm]) -> f64 {
    mm.iter().map(|x| 2.0 * (x.batch * x.m * x.k * x.n) as f64 * x.count as f64).sum()
}

/// Seconds the matmuls of one update take alone (each shape timed on its own, best of 3).
fn matmul_seconds(mm: &[Mm], reps: usize) -> f64 {
    mm.iter()
        .map(|x| {
            let a = Tensor::randn([x.batch, x.m, x.k], (Kind::Float, Device::Cpu));
            let w = Tensor::randn([x.batch, x.k, x.n], (Kind::Float, Device::Cpu));
            let run = || if x.batch == 1 { a.get(0).mm(&w.get(0)) } else { a.bmm(&w) };
            for _ in 0..10 {
                let _ = run();
            }
            let best = (0..3)
                .map(|_| {
                    let start = Instant::now();
                    for _ in 0..reps {
                        let _ = run();
                    }
                    start.elapsed().as_secs_f64() / reps as f64
                })
                .fold(f64::INFINITY, f64::min);
            best * x.count as f64
        })
        .sum()
}

fn rust_seconds_per_update(in_dim: i64, act: i64, updates: usize) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let config = SacConfig { hidden: HIDDEN.to_vec(), ..SacConfig::exploration() };
    let mut sac = Sac::new(in_dim, act, config, Device::Cpu, &mut rng);
    let batch = SacBatch::random(BATCH, in_dim, act);
    for _ in 0..20 {
        sac.update(&batch, &mut rng);
    }
    let start = Instant::now();
    for _ in 0..updates {
        sac.update(&batch, &mut rng);
    }
    start.elapsed().as_secs_f64() / updates as f64
}

fn python_seconds_per_update(in_dim: i64, act: i64, updates: usize, threads: i32) -> Result<f64, String> {
    let python = std::env::var("CDP_TORCH_PYTHON")
        .ok()
        .or_else(|| option_env!("CDP_TORCH_PYTHON").map(String::from))
        .filter(|p| std::path::Path::new(p).exists())
        .ok_or("no PyTorch for Python (run deploy/setup.sh --torch-python)")?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/sac_reference.py");
    let mut child = Command::new(&python)
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .envs(cdp_learner::alloc::env_vars())
        .spawn()
        .map_err(|e| format!("starting {python}: {e}"))?;
    let input = serde_json::json!({"in_dim": in_dim, "act_dim": act, "hidden": HIDDEN, "batch": BATCH, "updates": updates, "warmup": 20, "threads": threads});
    child.stdin.take().unwrap().write_all(input.to_string().as_bytes()).map_err(|e| e.to_string())?;
    let out = child.wait_with_output().map_err(|e| e.to_string())?;
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).map_err(|e| format!("reading the Python result: {e}"))?;
    Ok(v["seconds"].as_f64().ok_or("no seconds")? / updates as f64)
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    // Both sides run with the same malloc settings (ours by mallopt, Python's by environment).
    let tuned = cdp_learner::alloc::tune_for_tensors();
    let (updates, reps) = if quick { (30, 5) } else { (300, 50) };
    let threads = tch::get_num_threads();
    println!("SAC update benchmark: batch {BATCH}, hidden {HIDDEN:?}, {threads} threads, {updates} updates per side{}", if quick { " (--quick: a smoke run, figures indicative only)" } else { "" });
    println!("  glibc malloc tuned for tensors on both sides: {tuned} (learner/src/alloc.rs)");
    for (name, obs, act) in [("nav2d", 2i64, 2i64), ("half_cheetah", 17, 6)] {
        let in_dim = obs + 10;
        // Interleave the two sides twice and keep the better of each, so a slow
        // phase of the machine does not favour either.
        let mut ours = f64::INFINITY;
        let mut theirs: Result<f64, String> = Err("not run".into());
        for _ in 0..2 {
            ours = ours.min(rust_seconds_per_update(in_dim, act, updates));
            theirs = match (python_seconds_per_update(in_dim, act, updates, threads), theirs) {
                (Ok(t), Ok(best)) => Ok(t.min(best)),
                (r, _) => r,
            };
        }
        let mm = update_matmuls(in_dim, act);
        let (f, limit) = (flops(&mm), matmul_seconds(&mm, reps));
        println!("  {name:<13} ours {:>7.1} updates/s ({:.2} ms)", 1.0 / ours, ours * 1e3);
        match &theirs {
            Ok(t) => println!("  {:<13} PyTorch eager {:>7.1} updates/s ({:.2} ms): ours is {:.2}x (target > 1)", "", 1.0 / t, t * 1e3, t / ours),
            Err(why) => println!("  {:<13} PyTorch eager skipped: {why}", ""),
        }
        println!(
            "  {:<13} {:.1} MFLOP per update: {:.1} GFLOP/s achieved, matmuls alone {:.1} GFLOP/s: {:.0}% of the matmul limit (target >= 60%)",
            "",
            f / 1e6,
            f / ours / 1e9,
            f / limit / 1e9,
            100.0 * limit / ours
        );
    }
}
