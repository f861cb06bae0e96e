//! libgomp's wait policy for the learner's libtorch threads, on free cores and
//! beside a process that keeps one core busy.
//!
//! `cargo bench --profile release --workspace --bench omp_wait [-- --quick]`
//! measures SAC updates/s (batch 256, 2 x 300 networks, Nav2D's shapes) on
//! every core (unless the case says otherwise), in a child process per case
//! (libgomp reads its settings once, when it is loaded):
//! - `default`: `OMP_WAIT_POLICY` unset, libgomp's own choice (a thread that
//!   finishes its share of an op spins for the next one, some 300 000 turns,
//!   before it sleeps);
//! - `GOMP_SPINCOUNT=N`: a spin of N turns, then sleep;
//! - `OMP_WAIT_POLICY=PASSIVE`: the waiting thread sleeps at once;
//! - one thread (no waiting at all), for reference.
//!
//! Each runs on free cores and beside a busy process (one thread in a spin
//! loop: another run, an actor, a compiler). With every core taken by a libtorch thread, the
//! spinning waiters of `default` take the core the busy process needs, and the
//! thread that has work waits for the scheduler to give it one.
//!
//! Prints updates/s per case and the ratios to `default`. The served learner
//! acts on the answer: it keeps the default wait and sheds a thread when the
//! rest of the machine is busy (learner/src/threads.rs).

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use common::Updater;

/// Nav2D's SAC shapes: s ++ onehot(z) (2 + 10 inputs), 2 actions.
const IN_DIM: i64 = 12;
const ACT_DIM: i64 = 2;

/// The child's work: updates/s over `seconds` of updates after a warm-up, on `threads` threads.
fn child(threads: i32, seconds: f64) -> f64 {
    tch::set_num_threads(threads);
    let mut updater = Updater::new(IN_DIM, ACT_DIM);
    let start = Instant::now();
    let mut updates = 0usize;
    while start.elapsed().as_secs_f64() < seconds {
        updater.update();
        updates += 1;
    }
    updates as f64 / start.elapsed().as_secs_f64()
}

/// A process that keeps one core busy until it is killed.
struct Busy(Child);

impl Busy {
    fn start(me: &str) -> Result<Self> {
        let child = Command::new(me).arg("--spin").stdout(Stdio::null()).spawn().context("starting the busy process")?;
        Ok(Self(child))
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A libgomp setting in the environment: (variable, value).
type Setting = Option<(&'static str, &'static str)>;

/// The cases: a name, the libgomp setting (None: none) and the threads (0: every core).
const CASES: [(&str, Setting, i32); 6] = [
    ("default", None, 0),
    ("GOMP_SPINCOUNT=100000", Some(("GOMP_SPINCOUNT", "100000")), 0),
    ("GOMP_SPINCOUNT=10000", Some(("GOMP_SPINCOUNT", "10000")), 0),
    ("GOMP_SPINCOUNT=1000", Some(("GOMP_SPINCOUNT", "1000")), 0),
    ("OMP_WAIT_POLICY=PASSIVE", Some(("OMP_WAIT_POLICY", "PASSIVE")), 0),
    ("one thread", None, 1),
];

/// Runs the child with the libgomp setting `policy` and returns its updates/s.
fn measure(me: &str, policy: Setting, threads: i32, seconds: f64) -> Result<f64> {
    let mut cmd = Command::new(me);
    cmd.args(["--child", &threads.to_string(), &seconds.to_string()]).env_remove("GOMP_SPINCOUNT").env_remove("OMP_WAIT_POLICY");
    if let Some((key, value)) = policy {
        cmd.env(key, value);
    }
    let out = cmd.stderr(Stdio::inherit()).output().context("running the measuring child")?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        bail!("the measuring child ({policy:?}) failed: {}", out.status);
    }
    text.trim().parse::<f64>().with_context(|| format!("the measuring child printed {text:?}, not updates/s"))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("--spin") => {
            let mut x = 0u64;
            loop {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        }
        Some("--child") => {
            let threads = args[2].parse().context("--child THREADS")?;
            let seconds = args[3].parse().context("--child THREADS SECONDS")?;
            println!("{}", child(threads, seconds));
            return Ok(());
        }
        _ => {}
    }
    let quick = args.iter().any(|a| a == "--quick");
    let seconds = if quick { 3.0 } else { 10.0 };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()) as i32;
    let me = std::env::current_exe().context("finding this benchmark's binary")?;
    let me = me.to_str().context("this benchmark's path is not UTF-8")?;
    println!(
        "libgomp wait policy: SAC updates/s (batch 256, 2 x 300, Nav2D shapes) on {threads} threads, {seconds} s per case{}",
        if quick { " (--quick: a smoke run, figures indicative only)" } else { "" }
    );
    let mut rates = Vec::new();
    for beside in [false, true] {
        let busy = if beside { Some(Busy::start(me)?) } else { None };
        // Let the busy process take its core before the clock starts.
        std::thread::sleep(Duration::from_millis(if beside { 200 } else { 0 }));
        let case_rates = CASES
            .iter()
            .map(|(_, p, t)| measure(me, *p, if *t > 0 { *t } else { threads }, seconds))
            .collect::<Result<Vec<f64>>>()?;
        drop(busy);
        rates.push(case_rates);
    }
    println!("| setting | free cores | / default | one busy process beside | / default |");
    println!("| --- | --- | --- | --- | --- |");
    for (i, (name, _, _)) in CASES.iter().enumerate() {
        let (free, busy) = (rates[0][i], rates[1][i]);
        println!("| {name} | {free:.1} | {:.2}x | {busy:.1} | {:.2}x |", free / rates[0][0], busy / rates[1][0]);
    }
    Ok(())
}
