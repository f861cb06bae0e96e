//! How many libtorch threads the learner computes with.
//!
//! The learner shares the machine with its actors (a Nav2D actor needs about
//! 1% of a core, a HalfCheetah actor with 16 envs can need a whole one) and
//! with whatever else runs there (another run, a compiler), so it should take
//! the cores the others leave, and no more. A libtorch thread that finishes
//! its share of an op spins for the next one; with a thread on every core,
//! one busy process beside them leaves a working thread waiting for a core a
//! spinning one holds. Measured on the 2-core development VM
//! (`cargo bench --profile release --workspace --bench omp_wait`, docs/performance.md): SAC
//! updates at Nav2D's shapes, 133/s on two threads and 100/s on one on free
//! cores, but 25-56/s on two threads beside one busy process against 105/s on
//! one; making the waiting threads sleep instead (`OMP_WAIT_POLICY=PASSIVE`)
//! costs 28% on free cores and still trails one thread beside a busy one.
//!
//! So every few seconds the learner measures the CPU the rest of the machine
//! used since the last look (all cores' busy time in `/proc/stat` less this
//! process's own, from getrusage(2)) and takes the cores left over:
//!
//! ```text
//! threads = clamp(cores - ceil(others' cores - 0.25), 1, cores)
//! ```
//!
//! (a quarter core of others fits in the gaps of the learner's threads).
//! Without `/proc/stat` (not Linux) the others are the actors alone, from the
//! CPU use each reports in its status. A configured `threads > 0` is used as
//! it is. The choice is in the learner's status and `runtime.json`, and logged
//! when it changes.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Actors' CPU that fits beside the learner's threads without taking a core from them.
const SLACK_CORES: f64 = 0.25;

/// The threads for `cores` cores when other processes use `other_cores` of them.
pub fn threads_for(cores: usize, other_cores: f64) -> i32 {
    let cores = cores.max(1);
    let taken = (other_cores - SLACK_CORES).ceil().max(0.0) as usize;
    cores.saturating_sub(taken).clamp(1, cores) as i32
}

/// CPU seconds so far: every core's busy time (`/proc/stat`) and this process's.
#[derive(Debug, Clone, Copy)]
struct CpuTimes {
    all_busy: f64,
    own: f64,
    at: Instant,
}

impl CpuTimes {
    /// None where `/proc/stat` cannot be read or parsed (not Linux).
    fn now() -> Option<Self> {
        let stat = std::fs::read_to_string("/proc/stat").ok()?;
        // SAFETY: sysconf and getrusage only write the struct we hand them.
        let (tick, own) = unsafe {
            let tick = libc::sysconf(libc::_SC_CLK_TCK);
            let mut u: libc::rusage = std::mem::zeroed();
            if tick <= 0 || libc::getrusage(libc::RUSAGE_SELF, &mut u) != 0 {
                return None;
            }
            let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
            (tick as f64, secs(u.ru_utime) + secs(u.ru_stime))
        };
        Some(Self { all_busy: busy_ticks(&stat)? / tick, own, at: Instant::now() })
    }

    /// The cores the rest of the machine kept busy from `self` to `later`.
    fn others_until(&self, later: &Self) -> f64 {
        let wall = later.at.duration_since(self.at).as_secs_f64();
        if wall <= 0.0 {
            return 0.0;
        }
        ((later.all_busy - self.all_busy) - (later.own - self.own)).max(0.0) / wall
    }
}

/// Busy ticks of all cores from `/proc/stat`'s first line: user, nice,
/// system, irq, softirq and steal (idle and iowait are not busy; guest time
/// is inside user already).
fn busy_ticks(stat: &str) -> Option<f64> {
    let line = stat.lines().next()?;
    let mut fields = line.split_whitespace();
    (fields.next()? == "cpu").then_some(())?;
    let v: Vec<f64> = fields.take(8).map(|f| f.parse().ok()).collect::<Option<_>>()?;
    (v.len() == 8).then(|| v[0] + v[1] + v[2] + v[5] + v[6] + v[7])
}

/// The learner's thread choice over a run.
pub struct ThreadPlan {
    cores: usize,
    /// A configured thread count: never changed.
    fixed: Option<i32>,
    /// Latest CPU use per (actor, incarnation), and when it came.
    actors: HashMap<(u32, u32), (f64, Instant)>,
    threads: i32,
    last_choice: Instant,
    /// CPU times at the last choice (None without `/proc/stat`).
    last_times: Option<CpuTimes>,
    /// The other processes' cores the last choice was made from.
    others: f64,
}

impl ThreadPlan {
    /// How often the choice is made again.
    pub const EVERY: Duration = Duration::from_secs(5);
    /// An actor's figure older than this is left out (the actor is gone).
    const FRESH: Duration = Duration::from_secs(10);

    /// `configured` is the run's `threads` (0: choose). Starts on every core
    /// (nothing is measured yet) and sets libtorch's threads.
    pub fn new(configured: i32, cores: usize) -> Self {
        let fixed = (configured > 0).then_some(configured);
        let threads = fixed.unwrap_or(cores.max(1) as i32);
        tch::set_num_threads(threads);
        Self { cores, fixed, actors: HashMap::new(), threads, last_choice: Instant::now(), last_times: CpuTimes::now(), others: 0.0 }
    }

    /// The other processes' cores the last choice was made from.
    pub fn other_cores(&self) -> f64 {
        self.others
    }

    pub fn threads(&self) -> i32 {
        self.threads
    }

    /// The actors' CPU use the choice is made from (fresh figures only).
    pub fn actor_cores(&self, now: Instant) -> f64 {
        self.actors.values().filter(|(_, at)| now.duration_since(*at) < Self::FRESH).map(|(c, _)| c).sum()
    }

    /// An actor's status arrived.
    pub fn actor_used(&mut self, actor: u32, incarnation: u32, cores: f64) {
        if cores.is_finite() && cores >= 0.0 {
            self.actors.insert((actor, incarnation), (cores, Instant::now()));
        }
    }

    /// Choose again if it is time; sets libtorch's threads when the choice changes.
    pub fn update(&mut self) {
        let now = Instant::now();
        if self.fixed.is_some() || now.duration_since(self.last_choice) < Self::EVERY {
            return;
        }
        self.last_choice = now;
        let times = CpuTimes::now();
        self.others = match (&self.last_times, &times) {
            (Some(before), Some(after)) => before.others_until(after),
            _ => self.actor_cores(now),
        };
        self.last_times = times;
        let threads = threads_for(self.cores, self.others);
        if threads != self.threads {
            tracing::info!(from = self.threads, to = threads, other_cores = self.others, cores = self.cores, "libtorch threads changed for the other processes' CPU use");
            tch::set_num_threads(threads);
            self.threads = threads;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn busy_time_is_read_from_proc_stat() {
        let stat = "cpu  100 20 30 400 50 6 7 8 9 10\ncpu0 1 2 3 4 5 6 7 8 9 10\n";
        assert_eq!(busy_ticks(stat), Some(100.0 + 20.0 + 30.0 + 6.0 + 7.0 + 8.0));
        assert_eq!(busy_ticks("cpu0 1 2 3 4 5 6 7 8\n"), None, "not the all-cores line");
        assert_eq!(busy_ticks("cpu 1 2 3\n"), None, "too few fields");
        let a = CpuTimes { all_busy: 10.0, own: 4.0, at: Instant::now() };
        let b = CpuTimes { all_busy: 20.0, own: 9.0, at: a.at + Duration::from_secs(5) };
        assert!((a.others_until(&b) - 1.0).abs() < 1e-9, "10 s busy, 5 of them ours, over 5 s: one core");
    }

    /// A process spinning on one core beside the learner takes a thread from it.
    #[test]
    fn a_busy_process_beside_takes_a_thread() {
        let cores = crate::cpu::cores();
        if CpuTimes::now().is_none() || cores < 2 {
            panic!("this test needs /proc/stat and 2 cores or more ({cores} here)");
        }
        let before = tch::get_num_threads();
        let mut busy = std::process::Command::new("sh").args(["-c", "while :; do :; done"]).spawn().unwrap();
        let mut plan = ThreadPlan::new(0, cores);
        std::thread::sleep(Duration::from_millis(1500));
        plan.last_choice -= ThreadPlan::EVERY;
        plan.update();
        let (threads, others) = (plan.threads(), plan.other_cores());
        busy.kill().unwrap();
        busy.wait().unwrap();
        tch::set_num_threads(before);
        assert!(others >= 0.5, "the spinning shell used {others:.2} cores");
        assert!(threads < cores as i32, "{threads} threads on {cores} cores beside a busy process");
    }

    #[test]
    fn the_learner_leaves_the_actors_the_cores_they_use() {
        assert_eq!(threads_for(2, 0.02), 2, "two Nav2D actors take almost nothing");
        assert_eq!(threads_for(2, 0.25), 2);
        assert_eq!(threads_for(2, 0.3), 1);
        assert_eq!(threads_for(2, 1.0), 1, "a HalfCheetah actor with 16 envs takes a core");
        assert_eq!(threads_for(2, 3.5), 1, "at least one thread");
        assert_eq!(threads_for(16, 2.1), 14);
        assert_eq!(threads_for(0, 0.0), 1);
    }

    #[test]
    fn a_configured_count_is_kept_and_stale_actors_are_left_out() {
        // Without /proc/stat the actors' reports are the others' CPU use.
        let before = tch::get_num_threads();
        let mut plan = ThreadPlan::new(3, 2);
        plan.actor_used(0, 0, 1.5);
        plan.last_choice -= ThreadPlan::EVERY;
        plan.update();
        assert_eq!(plan.threads(), 3);
        let mut plan = ThreadPlan::new(0, 4);
        plan.last_times = None;
        plan.actor_used(0, 0, 0.9);
        plan.actor_used(1, 0, 0.9);
        plan.actors.insert((2, 0), (5.0, Instant::now() - ThreadPlan::FRESH));
        assert!((plan.actor_cores(Instant::now()) - 1.8).abs() < 1e-9);
        plan.last_choice -= ThreadPlan::EVERY;
        plan.update();
        assert_eq!(plan.threads(), 2);
        tch::set_num_threads(before); // leave the test process as it was
    }
}
