//! The whole learner step, phase by phase, against the updates that phase must make.
//!
//! `cargo bench --profile release --workspace --bench step [-- --quick] [-- --config FILE]`
//! runs the learning core as the in-process loop does (an env batch, the
//! learner, the oracle teacher) on a run configuration (default
//! `configs/nav2d.toml`, its networks and round cadence, on a shortened
//! schedule), and prints:
//! 1. learner env steps/s per phase against the same phase's updates measured
//!    alone in this process at the same threads, on fixed batches: a SAC
//!    update, in exploration interleaved with the density model's step and
//!    -log rho as the learner runs them (goal: >= 0.8x in every phase);
//! 2. the learner's profile: milliseconds per env step of every part (intake,
//!    sampling, each eq. 12 / eq. 3 term, the density update, SAC, policy
//!    publish, rounds amortised over the phase) and the evaluation;
//! 3. the SAC floor: the matmuls of one update alone (the physical limit at
//!    these shapes), and the full configured schedule's updates times it.
//! Acting and env stepping are the actors' work in a served run; they are
//! timed apart and not counted in the learner's step.

mod common;

use std::time::Instant;

use anyhow::{Context, Result};
use cdp_learner::algorithm::{Learner, Phase};
use cdp_shared::schema::RunConfig;
use cdp_learner::density::Density;
use cdp_learner::inproc::Rollout;
use cdp_learner::profile::Part;
use cdp_shared::teacher::Teacher;
use common::{matmul_seconds, update_matmuls, Updater};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// Seconds per step of the updates a phase must make, alone: SAC on a fixed
/// batch, plus (exploration) the density step and -log rho on a fixed batch.
struct Alone {
    sac: Updater,
    density: Density,
    obs: Tensor,
    z: Tensor,
    rng: ChaCha8Rng,
}

impl Alone {
    fn new(config: &RunConfig, obs_dim: i64, act_dim: i64) -> Self {
        let k = config.skills as i64;
        let b = config.schedule.batch_size as i64;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let density = Density::new(obs_dim, k, &config.density, Device::Cpu, &mut rng);
        Self {
            sac: Updater::with(obs_dim + k, act_dim, config.explore_sac.clone(), b),
            density,
            obs: Tensor::randn([b, obs_dim], (Kind::Float, Device::Cpu)),
            z: Tensor::randint(k, [b], (Kind::Int64, Device::Cpu)),
            rng,
        }
    }

    /// Seconds per exploration step alone: the density's step and -log rho,
    /// then a SAC update, interleaved as the learner runs them (after a few
    /// untimed ones: the learner's work just left the caches cold).
    fn explore_seconds(&mut self, n: usize, density: bool) -> f64 {
        let mut start = Instant::now();
        for i in 0..n + WARM {
            if i == WARM {
                start = Instant::now();
            }
            if density {
                self.density.step(&self.obs, &self.z, &mut self.rng);
                let _ = self.density.neg_log_density(&self.obs, &self.z, &mut self.rng);
            }
            self.sac.update();
        }
        start.elapsed().as_secs_f64() / n as f64
    }

}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// What the loop measured.
struct Run {
    learner: Learner,
    /// Seconds per update of the phase's updates alone, one figure per window
    /// interleaved with the learner's steps (same minutes, same machine state).
    alone: [Vec<f64>; 2],
    /// Seconds of the SAC update's matmuls alone, per interleaved window.
    limit: Vec<f64>,
    /// Seconds of the learner's step (observe + train + publish) per phase.
    step_seconds: [f64; 2],
    env_steps: [u64; 2],
    acting_seconds: f64,
    eval_seconds: f64,
}

/// Env steps between interleaved windows of the updates alone.
const WINDOW_EVERY: u64 = 500;
/// Untimed updates that start each window alone.
const WARM: usize = 5;

fn drive(config: RunConfig, alone: &mut Alone, quick: bool) -> Result<Run> {
    let density = config.reward.c_dens != 0.0;
    let spec = config.env.spec().context("reading the env's shapes")?;
    let mm = update_matmuls(spec.obs_dim as i64 + config.skills as i64, spec.act_dim as i64);
    let (mut windows, mut limit): ([Vec<f64>; 2], Vec<f64>) = ([Vec::new(), Vec::new()], Vec::new());
    let reps = if quick { 5 } else { 30 };
    let mut learner = Learner::new(config.clone(), spec, Device::Cpu)?;
    let mut rollout = Rollout::new(&config)?;
    let mut teacher = Teacher::new(config.teacher.clone());
    rollout.restart(&mut learner)?;
    let (mut step_seconds, mut env_steps, mut acting) = ([0.0; 2], [0u64; 2], 0.0);
    let mut published = 0u64;
    let n = config.schedule.num_envs as u64;
    while learner.phase() != Phase::Evaluation {
        let phase = learner.phase();
        let i = usize::from(phase != Phase::Exploration);
        // The actors' part: act and step the envs (includes observe, timed apart by the learner).
        let start = Instant::now();
        let intake_before = learner.profile().get(phase, Part::Intake).seconds;
        rollout.step(&mut learner)?;
        let intake = learner.profile().get(phase, Part::Intake).seconds - intake_before;
        acting += start.elapsed().as_secs_f64() - intake;
        let start = Instant::now();
        learner.train()?;
        for q in learner.take_queries() {
            let answer = teacher.answer(&q.left.true_rewards, &q.right.true_rewards);
            learner.answer(q.id, answer)?;
        }
        let updates = learner.progress().updates;
        if updates >= published + config.runtime.policy_every && !learner.acting_randomly() {
            let t = Instant::now();
            let weights = learner.policy_weights(learner.phase());
            std::hint::black_box(&weights);
            learner.add_time(Part::Publish, t.elapsed().as_secs_f64());
            published = updates;
        }
        step_seconds[i] += start.elapsed().as_secs_f64() + intake;
        env_steps[i] += n;
        // The same phase's updates alone, now and then (outside the learner's timing).
        if env_steps[i] % WINDOW_EVERY < n && learner.progress().updates > 0 {
            windows[i].push(if i == 0 {
                alone.explore_seconds(reps, density)
            } else {
                alone.sac.seconds_per_update(WARM);
                alone.sac.seconds_per_update(reps)
            });
            if limit.len() < windows.iter().map(Vec::len).sum::<usize>() / 4 + 1 {
                limit.push(matmul_seconds(&mm, if quick { 3 } else { 10 }));
            }
        }
        if learner.phase() == Phase::SkillLearning && phase == Phase::Exploration {
            rollout.restart(&mut learner)?;
        }
    }
    let start = Instant::now();
    let report = cdp_learner::eval::evaluate(&learner, config.seed.wrapping_add(1_000_003))?;
    std::hint::black_box(&report);
    Ok(Run { learner, alone: windows, limit, step_seconds, env_steps, acting_seconds: acting, eval_seconds: start.elapsed().as_secs_f64() })
}

/// Where each phase's time went, per env step, beside what is not the learner's.
fn print_profile(p: &cdp_learner::profile::Profile, run: &Run) {
    println!("  profile, ms per env step (rounds amortised over the phase's steps):");
    println!("  {:<32} {:>12} {:>12}", "part", "exploration", "skills");
    for part in Part::ALL {
        let (e, k) = (p.get(Phase::Exploration, part), p.get(Phase::SkillLearning, part));
        if e.calls + k.calls == 0 {
            continue;
        }
        let ms = |t: f64, i: usize| 1e3 * t / run.env_steps[i].max(1) as f64;
        println!("  {:<32} {:>12.3} {:>12.3}", part.name(), ms(e.seconds, 0), ms(k.seconds, 1));
    }
    let other = |i: usize, phase: Phase| 1e3 * (run.step_seconds[i] - p.total(phase)) / run.env_steps[i].max(1) as f64;
    println!("  {:<32} {:>12.3} {:>12.3}", "other (loop, rounds' bookkeeping)", other(0, Phase::Exploration), other(1, Phase::SkillLearning));
    println!("  {:<32} {:>12.3} {:>12.3}", "whole learner step", 1e3 * run.step_seconds[0] / run.env_steps[0] as f64, 1e3 * run.step_seconds[1] / run.env_steps[1] as f64);
    println!(
        "  not the learner's: acting + env steps {:.3} ms per env step (the actors' work in a served run); evaluation {:.2} s",
        1e3 * run.acting_seconds / (run.env_steps[0] + run.env_steps[1]) as f64,
        run.eval_seconds
    );
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let path = args.windows(2).find(|w| w[0] == "--config").map(|w| w[1].clone()).unwrap_or_else(|| cdp_shared::assets::package_dir(env!("CARGO_MANIFEST_DIR")).join("../configs/nav2d.toml").display().to_string());
    cdp_learner::cpu::tune_for_tensors();
    let full = RunConfig::load(std::path::Path::new(&path))?;
    // The configured networks, envs and round cadence on a shorter schedule:
    // two reward and discovery rounds in full mode, three short ones in quick mode.
    let sets: Vec<String> = if quick {
        ["schedule.explore_steps=2400", "schedule.skill_steps=1200", "schedule.random_steps=400", "schedule.reward_every=800", "schedule.reward_from=800", "schedule.discovery_every=800", "schedule.discovery_from=800", "schedule.num_envs=2"]
    } else {
        ["schedule.explore_steps=10000", "schedule.skill_steps=8000", "schedule.random_steps=2000", "schedule.reward_every=5000", "schedule.reward_from=5000", "schedule.discovery_every=5000", "schedule.discovery_from=5000", "schedule.num_envs=2"]
    }
    .iter()
    .map(|s| s.to_string())
    .collect();
    let config = full.with_overrides(&sets)?;
    let spec = config.env.spec()?;
    let s = &config.schedule;
    let threads = tch::get_num_threads();
    // The run's matmul precision for the learner and its baseline alike.
    let bf16 = cdp_learner::cpu::apply_matmul(config.matmul, tch::Device::Cpu)?;
    println!(
        "Learner step benchmark: {} ({}), {} threads, {} matmuls, batch {}, {} envs{}",
        spec.name,
        path.rsplit('/').next().unwrap_or(&path),
        threads,
        if bf16 { "bf16" } else { "fp32" },
        s.batch_size,
        s.num_envs,
        if quick { " (--quick: a smoke run, figures indicative only)" } else { "" }
    );
    println!("  schedule: explore {} steps (random {}; reward and discovery rounds every {}), skills {} steps", s.explore_steps, s.random_steps, s.reward_every, s.skill_steps);

    let mut alone = Alone::new(&config, spec.obs_dim as i64, spec.act_dim as i64);
    let density = config.reward.c_dens != 0.0;
    let run = drive(config.clone(), &mut alone, quick)?;
    // Medians of the windows interleaved with the run: the baseline under the machine's same minutes.
    let (explore, sac) = (median(run.alone[0].clone()), median(run.alone[1].clone()));
    let p = run.learner.profile();

    println!("  {:<15} {:>16} {:>22} {:>8}", "phase", "learner steps/s", "its updates alone /s", "ratio");
    for (i, phase, name) in [(0, Phase::Exploration, "exploration"), (1, Phase::SkillLearning, "skill learning")] {
        // Updates the phase paid for once warm: SAC per env step, the density with each exploration update.
        let sac_updates = p.get(phase, Part::Sac).calls as f64;
        let per_step_alone = if i == 0 { explore } else { sac } * sac_updates / run.env_steps[i] as f64;
        let ours = run.env_steps[i] as f64 / run.step_seconds[i];
        let theirs = 1.0 / per_step_alone;
        println!("  {name:<15} {ours:>16.1} {theirs:>22.1} {:>7.2}x  (goal >= 0.8x)", ours / theirs);
    }
    println!(
        "  alone, on fixed batches: SAC update {:.2} ms; exploration's {} {:.2} ms (medians of {} and {} windows interleaved with the run)",
        sac * 1e3,
        if density { "density step + -log rho + SAC update" } else { "SAC update" },
        explore * 1e3,
        run.alone[1].len(),
        run.alone[0].len()
    );

    print_profile(p, &run);

    // The limit is the matmuls at their best: the fastest of the interleaved windows.
    let limit = run.limit.iter().copied().fold(f64::INFINITY, f64::min);
    let updates = (full.schedule.explore_steps.saturating_sub(full.schedule.random_steps) + full.schedule.skill_steps) as f64 * full.schedule.updates_per_step;
    println!(
        "  SAC floor: the update's matmuls alone {:.2} ms (fastest of {} windows; ours {:.2} ms alone, {:.0}% of the limit); the configured schedule's {:.0} updates x {:.2} ms = {:.0} s",
        limit * 1e3,
        run.limit.len(),
        sac * 1e3,
        100.0 * limit / sac,
        updates,
        limit * 1e3,
        updates * limit
    );
    Ok(())
}
