//! How many libtorch threads a served learner computes with.
//!
//! The actors share the machine, so the learner should leave them the cores
//! they use, and no more: a Nav2D actor needs about 1% of a core, a
//! HalfCheetah actor with 16 envs can need a whole one. Each actor reports its
//! CPU use in its status (CPU seconds per second); every few seconds the
//! learner sums the latest figures and takes the cores left over:
//!
//! ```text
//! threads = clamp(cores - ceil(sum of the actors' cores - 0.25), 1, cores)
//! ```
//!
//! (a quarter core of actors fits in the gaps of the learner's threads). A
//! configured `threads > 0` is used as it is. The choice is in the learner's
//! status and `runtime.json`, and logged when it changes.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Actors' CPU that fits beside the learner's threads without taking a core from them.
const SLACK_CORES: f64 = 0.25;

/// The threads for `cores` cores when the actors use `actor_cores` of them.
pub fn threads_for(cores: usize, actor_cores: f64) -> i32 {
    let cores = cores.max(1);
    let taken = (actor_cores - SLACK_CORES).ceil().max(0.0) as usize;
    cores.saturating_sub(taken).clamp(1, cores) as i32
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
}

impl ThreadPlan {
    /// How often the choice is made again.
    pub const EVERY: Duration = Duration::from_secs(5);
    /// An actor's figure older than this is left out (the actor is gone).
    const FRESH: Duration = Duration::from_secs(10);

    /// `configured` is the run's `threads` (0: choose). Starts on every core
    /// (the actors have reported nothing yet) and sets libtorch's threads.
    pub fn new(configured: i32, cores: usize) -> Self {
        let fixed = (configured > 0).then_some(configured);
        let threads = fixed.unwrap_or(cores.max(1) as i32);
        tch::set_num_threads(threads);
        Self { cores, fixed, actors: HashMap::new(), threads, last_choice: Instant::now() }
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
        let used = self.actor_cores(now);
        let threads = threads_for(self.cores, used);
        if threads != self.threads {
            tracing::info!(from = self.threads, to = threads, actor_cores = used, cores = self.cores, "libtorch threads changed for the actors' CPU use");
            tch::set_num_threads(threads);
            self.threads = threads;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let before = tch::get_num_threads();
        let mut plan = ThreadPlan::new(3, 2);
        plan.actor_used(0, 0, 1.5);
        plan.last_choice -= ThreadPlan::EVERY;
        plan.update();
        assert_eq!(plan.threads(), 3);
        let mut plan = ThreadPlan::new(0, 4);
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
