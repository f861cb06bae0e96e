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

/// The matmuls one update needs, as `Sac::update` runs them: the twin critics
/// as one batched matmul of 2 per layer, the actor's two forward passes (a' at
/// x' for the target, a~ at x for its loss) as one over 2B rows. The PyTorch
/// baseline runs two critic networks and two actor passes: the same arithmetic.
fn update_matmuls(in_dim: i64, act: i64) -> Vec<Mm> {
    let (a, q) = (layers(in_dim, 2 * act), layers(in_dim + act, 1));
    let b = BATCH;
    let mut v = Vec::new();
    let fwd = |v: &mut Vec<Mm>, net: &[(i64, i64)], batch: i64, rows: i64| net.iter().for_each(|&(i, o)| v.push(Mm { batch, m: rows, k: i, n: o, count: 1 }));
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
    fwd(&mut v, &a, 1, 2 * b); // a' ~ pi(x') and a~ ~ pi(x)
    fwd(&mut v, &q, 2, b); // target: Q'_1, Q'_2
    fwd(&mut v, &q, 2, b); // critic loss
    bwd(&mut v, &q, 2, true, false);
    fwd(&mut v, &q, 2, b); // actor loss: Q(x, a~)
    bwd(&mut v, &q, 2, false, true); // through Q to a~
    bwd(&mut v, &a, 1, true, false);
    v
}

fn flops(mm: &[Mm]) -> f64 {
    mm.iter().map(|x| 2.0 * (x.batch * x.m * x.k * x.n) as f64 * x.count as f64).sum()
}

/// Seconds the matmuls of one update take alone: each shape run `reps` times
/// on the same inputs (warm caches, the best case), the times summed.
fn matmul_seconds(mm: &[Mm], reps: usize) -> f64 {
    mm.iter()
        .map(|x| {
            let a = Tensor::randn([x.batch, x.m, x.k], (Kind::Float, Device::Cpu));
            let w = Tensor::randn([x.batch, x.k, x.n], (Kind::Float, Device::Cpu));
            let run = || if x.batch == 1 { a.get(0).mm(&w.get(0)) } else { a.bmm(&w) };
            for _ in 0..3 {
                let _ = run();
            }
            let start = Instant::now();
            for _ in 0..reps {
                let _ = run();
            }
            start.elapsed().as_secs_f64() / reps as f64 * x.count as f64
        })
        .sum()
}

/// One SAC learner at the given shapes, updated on one fixed random batch.
struct Updater {
    sac: Sac,
    batch: SacBatch,
    rng: ChaCha8Rng,
}

impl Updater {
    fn new(in_dim: i64, act: i64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let config = SacConfig { hidden: HIDDEN.to_vec(), ..SacConfig::exploration() };
        let sac = Sac::new(in_dim, act, config, Device::Cpu, &mut rng);
        let mut me = Self { sac, batch: SacBatch::random(BATCH, in_dim, act), rng };
        me.seconds_per_update(20);
        me
    }

    fn seconds_per_update(&mut self, updates: usize) -> f64 {
        let start = Instant::now();
        for _ in 0..updates {
            self.sac.update(&self.batch, &mut self.rng);
        }
        start.elapsed().as_secs_f64() / updates as f64
    }
}

/// The share of the matmul limit, measured in interleaved rounds (an update
/// window, then the same matmuls alone), so that a slow phase of the machine
/// slows both sides of a round; each update window starts with untimed
/// updates, as the matmul window leaves the caches and the allocator cold.
/// Returns each round's (update seconds, matmul seconds).
fn matmul_rounds(updater: &mut Updater, mm: &[Mm], rounds: usize, updates: usize, reps: usize) -> Vec<(f64, f64)> {
    (0..rounds)
        .map(|_| {
            updater.seconds_per_update(updates / 2);
            (updater.seconds_per_update(updates), matmul_seconds(mm, reps))
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
        .envs(cdp_learner::cpu::env_vars())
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
    // Both sides run with the same malloc settings (ours by mallopt, Python's by
    // environment) and flush subnormals to zero (Python's by torch.set_flush_denormal).
    let tuned = cdp_learner::cpu::tune_for_tensors();
    let (updates, reps, rounds) = if quick { (30, 5, 3) } else { (300, 50, 9) };
    let threads = tch::get_num_threads();
    println!("SAC update benchmark: batch {BATCH}, hidden {HIDDEN:?}, {threads} threads, {updates} updates per side{}", if quick { " (--quick: a smoke run, figures indicative only)" } else { "" });
    println!("  subnormals flushed and glibc malloc tuned on both sides: {tuned} (learner/src/cpu.rs)");
    for (name, obs, act) in [("nav2d", 2i64, 2i64), ("half_cheetah", 17, 6)] {
        let in_dim = obs + 10;
        let mut updater = Updater::new(in_dim, act);
        // Interleave the two sides twice and keep the better of each, so a slow
        // phase of the machine does not favour either.
        let mut ours = f64::INFINITY;
        let mut theirs: Result<f64, String> = Err("not run".into());
        for _ in 0..2 {
            ours = ours.min(updater.seconds_per_update(updates));
            theirs = match (python_seconds_per_update(in_dim, act, updates, threads), theirs) {
                (Ok(t), Ok(best)) => Ok(t.min(best)),
                (r, _) => r,
            };
        }
        println!("  {name:<13} ours {:>7.1} updates/s ({:.2} ms)", 1.0 / ours, ours * 1e3);
        match &theirs {
            Ok(t) => println!("  {:<13} PyTorch eager {:>7.1} updates/s ({:.2} ms): ours is {:.2}x (target > 1)", "", 1.0 / t, t * 1e3, t / ours),
            Err(why) => println!("  {:<13} PyTorch eager skipped: {why}", ""),
        }
        let mm = update_matmuls(in_dim, act);
        let f = flops(&mm);
        let measured = matmul_rounds(&mut updater, &mm, rounds, (updates / 3).max(5), reps);
        let shares: Vec<f64> = measured.iter().map(|(u, m)| m / u).collect();
        let (lo, hi) = shares.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &s| (lo.min(s), hi.max(s)));
        let (u, m) = (median(measured.iter().map(|x| x.0).collect()), median(measured.iter().map(|x| x.1).collect()));
        println!(
            "  {:<13} {:.1} MFLOP per update: {:.1} GFLOP/s achieved, matmuls alone {:.1} GFLOP/s (medians of {rounds} interleaved rounds)",
            "",
            f / 1e6,
            f / u / 1e9,
            f / m / 1e9,
        );
        println!(
            "  {:<13} share of the matmul limit: median {:.0}%, rounds {:.0}-{:.0}% (target >= 60%)",
            "",
            100.0 * median(shares.clone()),
            100.0 * lo,
            100.0 * hi
        );
    }
}
