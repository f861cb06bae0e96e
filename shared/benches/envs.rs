//! Environment benchmark: raw MuJoCo against our HalfCheetah step, and Nav2D.
//!
//! `cargo bench --profile release --workspace --bench envs [-- --quick]` prints, in one run:
//! 1. raw `mj_step` cost on half_cheetah.xml (the same control sequence, ctrl
//!    written every 5 steps, a reset every 100 env steps, nothing else);
//! 2. our `HalfCheetah::step` per env step (5 mj_steps + clipping, observation,
//!    reward, state, auto-reset) and its ratio to 5 x raw mj_step (target <= 1.10);
//! 3. Nav2D env steps/s, batched.
//! With --quick (as in the test command) it runs shorter and never fails on
//! time; without it, a missed target makes it exit 1.
//! Each figure is the median of interleaved repetitions, so slow phases of the
//! machine hit both sides alike.

use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

use cdp_shared::env::{HalfCheetah, HalfCheetahConfig, Nav2d, Nav2dConfig, StepBatch, VecEnv};
use mujoco_rs::prelude::{MjData, MjModel};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const FRAME_SKIP: usize = 5;
const EPISODE: usize = 100;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Seconds per mj_step, driving MuJoCo directly.
fn raw_mj_step(model: &Arc<MjModel>, actions: &[f32]) -> f64 {
    let mut data = MjData::try_new(model.clone()).expect("MjData");
    let steps = actions.len() / 6;
    let start = Instant::now();
    for t in 0..steps {
        if t % EPISODE == 0 {
            data.reset();
            data.forward();
        }
        for (c, a) in data.ctrl_mut().iter_mut().zip(&actions[t * 6..t * 6 + 6]) {
            *c = f64::from(*a);
        }
        for _ in 0..FRAME_SKIP {
            data.step();
        }
    }
    black_box(data.qpos()[0]);
    start.elapsed().as_secs_f64() / (steps * FRAME_SKIP) as f64
}

/// Seconds per env step of our HalfCheetah with `n` envs in the batch.
fn env_step(n: usize, actions: &[f32]) -> f64 {
    let config = HalfCheetahConfig { reset_noise_scale: 0.0, episode_len: EPISODE, ..Default::default() };
    let mut env = HalfCheetah::new(config, n, 0).expect("HalfCheetah");
    let mut obs = vec![0.0; n * 17];
    let mut out = StepBatch::new(env.spec(), n);
    env.reset_all(&mut obs).expect("reset");
    let batches = actions.len() / (6 * n);
    let start = Instant::now();
    for b in 0..batches {
        env.step(&actions[b * 6 * n..(b + 1) * 6 * n], &mut out).expect("step");
    }
    black_box(out.reward[0]);
    start.elapsed().as_secs_f64() / (batches * n) as f64
}

/// Nav2D env steps per second with `n` envs in the batch.
fn nav2d_steps_per_second(n: usize, batches: usize, actions: &[f32]) -> f64 {
    let mut env = Nav2d::new(Nav2dConfig::default(), n).expect("Nav2d");
    let mut obs = vec![0.0; n * 2];
    let mut out = StepBatch::new(env.spec(), n);
    env.reset_all(&mut obs).expect("reset");
    let start = Instant::now();
    for b in 0..batches {
        let k = (b % (actions.len() / (2 * n))) * 2 * n;
        env.step(&actions[k..k + 2 * n], &mut out).expect("step");
    }
    black_box(out.reward[0]);
    (batches * n) as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let (reps, env_steps) = if quick { (3, 2_000) } else { (9, 20_000) };
    let mut rng = StdRng::seed_from_u64(0);
    let actions: Vec<f32> = (0..env_steps * 6).map(|_| rng.random_range(-1.0..=1.0)).collect();
    let path = HalfCheetahConfig::default().xml_path().expect("half_cheetah.xml (run deploy/setup.sh)");
    let model = Arc::new(MjModel::from_xml(&path).expect("load half_cheetah.xml"));

    let (mut raw, mut one, mut sixteen) = (Vec::new(), Vec::new(), Vec::new());
    raw_mj_step(&model, &actions[..6 * 1000]); // warm caches and the allocator
    for _ in 0..reps {
        raw.push(raw_mj_step(&model, &actions));
        one.push(env_step(1, &actions));
        sixteen.push(env_step(16, &actions));
    }
    let (raw, one, sixteen) = (median(raw), median(one), median(sixteen));
    let nav_actions: Vec<f32> = (0..256 * 2 * 64).map(|_| rng.random_range(-1.0..=1.0)).collect();
    let nav: Vec<f64> = (0..reps).map(|_| nav2d_steps_per_second(256, if quick { 400 } else { 4_000 }, &nav_actions)).collect();
    let nav = median(nav);

    println!("environment benchmark ({reps} interleaved repetitions of {env_steps} env steps, medians)");
    println!("  raw mj_step, half_cheetah.xml          {:>9.2} us", raw * 1e6);
    println!("  5 x raw mj_step                        {:>9.2} us", 5.0 * raw * 1e6);
    println!(
        "  HalfCheetah env step, 1 env            {:>9.2} us   ratio to 5 x mj_step {:.3} (target <= 1.10)",
        one * 1e6,
        one / (5.0 * raw)
    );
    println!(
        "  HalfCheetah env step, 16 envs          {:>9.2} us   ratio to 5 x mj_step {:.3}",
        sixteen * 1e6,
        sixteen / (5.0 * raw)
    );
    println!("  Nav2D, 256 envs                        {:>9.2} M env steps/s", nav / 1e6);
    let ratio = one / (5.0 * raw);
    if ratio > 1.10 && !quick {
        println!("  TARGET MISSED: env step is {ratio:.3} x 5 x raw mj_step");
        std::process::exit(1);
    }
}
