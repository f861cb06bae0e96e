//! SAC update benchmark: our tch update against the same update in PyTorch
//! eager from Python, and against this machine's matmul throughput.
//!
//! `cargo bench --profile release --workspace --bench sac [-- --quick]` prints, for batch 256
//! and 2 x 300 networks, at Nav2D's shapes (s ++ onehot(z): 2 + 10 inputs, 2
//! actions) and HalfCheetah's (17 + 10, 6):
//! 1. updates/s of `Sac::update` and of `benches/sac_reference.py` (PyTorch
//!    eager, the same thread count), and their ratio (target > 1);
//! 2. the update's matmul FLOPs divided by its time, against the time the same
//!    matmuls take alone (target >= 60%);
//! each with float32 matmuls, then (on a CPU with bfloat16 hardware) with
//! their inputs in bfloat16 on both sides (`matmul = "bf16"`, learner/src/cpu.rs).
//! The PyTorch side needs `deploy/setup.sh --torch-python`; without it that
//! column is skipped with a note.

use std::io::Write;
use std::process::{Command, Stdio};

mod common;

use common::{flops, matmul_seconds, median, update_matmuls, Mm, Updater, BATCH, HIDDEN};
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

fn python_seconds_per_update(in_dim: i64, act: i64, updates: usize, threads: i32, matmul: &str) -> Result<f64, String> {
    let python = std::env::var("CDP_TORCH_PYTHON")
        .ok()
        .or_else(|| option_env!("CDP_TORCH_PYTHON").map(String::from))
        .filter(|p| std::path::Path::new(p).exists())
        .ok_or("no PyTorch for Python (run deploy/setup.sh --torch-python)")?;
    let script = cdp_shared::assets::package_dir(env!("CARGO_MANIFEST_DIR")).join("benches/sac_reference.py");
    let mut child = Command::new(&python)
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .envs(cdp_learner::cpu::env_vars())
        .spawn()
        .map_err(|e| format!("starting {python}: {e}"))?;
    let input = serde_json::json!({"in_dim": in_dim, "act_dim": act, "hidden": HIDDEN, "batch": BATCH, "updates": updates, "warmup": 20, "threads": threads, "matmul": matmul});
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
    // float32 matmuls as they are, then in bfloat16 where the CPU has it (learner/src/cpu.rs), both sides alike.
    let precisions: &[&str] = if cdp_learner::cpu::has_bf16_matmul() { &["fp32", "bf16"] } else { &["fp32"] };
    for (matmul, (name, obs, act)) in precisions.iter().flat_map(|&p| [("nav2d", 2i64, 2i64), ("half_cheetah", 17, 6)].map(|s| (p, s))) {
        assert!(cdp_learner::cpu::set_matmul_bf16(matmul == "bf16"), "setting the matmul precision");
        let name = format!("{name} {matmul}");
        let in_dim = obs + 10;
        let mut updater = Updater::new(in_dim, act);
        // Interleave the two sides twice and keep the better of each, so a slow
        // phase of the machine does not favour either.
        let mut ours = f64::INFINITY;
        let mut theirs: Result<f64, String> = Err("not run".into());
        for _ in 0..2 {
            ours = ours.min(updater.seconds_per_update(updates));
            theirs = match (python_seconds_per_update(in_dim, act, updates, threads, matmul), theirs) {
                (Ok(t), Ok(best)) => Ok(t.min(best)),
                (r, _) => r,
            };
        }
        println!("  {name:<18} ours {:>7.1} updates/s ({:.2} ms)", 1.0 / ours, ours * 1e3);
        match &theirs {
            Ok(t) => println!("  {:<18} PyTorch eager {:>7.1} updates/s ({:.2} ms): ours is {:.2}x (target > 1)", "", 1.0 / t, t * 1e3, t / ours),
            Err(why) => println!("  {:<18} PyTorch eager skipped: {why}", ""),
        }
        let mm = update_matmuls(in_dim, act);
        let f = flops(&mm);
        let measured = matmul_rounds(&mut updater, &mm, rounds, (updates / 3).max(5), reps);
        let shares: Vec<f64> = measured.iter().map(|(u, m)| m / u).collect();
        let (lo, hi) = shares.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &s| (lo.min(s), hi.max(s)));
        let (u, m) = (median(measured.iter().map(|x| x.0).collect()), median(measured.iter().map(|x| x.1).collect()));
        println!(
            "  {:<18} {:.1} MFLOP per update: {:.1} GFLOP/s achieved, matmuls alone {:.1} GFLOP/s (medians of {rounds} interleaved rounds)",
            "",
            f / 1e6,
            f / u / 1e9,
            f / m / 1e9,
        );
        println!(
            "  {:<18} share of the matmul limit: median {:.0}%, rounds {:.0}-{:.0}% (target >= 60%)",
            "",
            100.0 * median(shares.clone()),
            100.0 * lo,
            100.0 * hi
        );
    }
}
