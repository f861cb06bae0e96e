//! The reward model alone on a simulated teacher's labels, in seconds rather
//! than the hour a whole run takes: how well r_hat recovers Nav2D's true reward
//! when the teacher errs, with and without the guard against contradicting
//! labels (`reward_model.holdout`, learner/src/reward_model.rs).
//!
//! ```text
//! cargo run --release -p cdp-learner --example teacher_noise -- --teacher mistake --mistake-prob 0.1
//! cargo run --release -p cdp-learner --example teacher_noise -- --teacher mistake --holdout 0
//! ```
//!
//! Each round draws `--queries` pairs of 50-step segments from smooth random
//! walks that start at the room's centre (as Nav2D's episodes do), has the
//! teacher label them from the true reward, and fits the model on every label
//! so far, warm-started as the learner does. After each round it prints the
//! fit, r_hat's rank correlation with the true reward over the room's 101 x 101
//! grid, and the F1 of the region S_hat at beta (the quantile rule) against the
//! true region.

use anyhow::{Context, Result};
use cdp_learner::reward_model::{PreferenceData, RewardModel};
use cdp_shared::schema::RewardModelConfig;
use cdp_shared::env::nav2d::{Nav2dConfig, Nav2dRewardShape, Nav2dTask, REGION_GRID};
use cdp_shared::region::RegionRule;
use cdp_shared::teacher::{Teacher, TeacherConfig, TeacherKind};
use clap::Parser;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

#[derive(Parser)]
#[command(about = "The preference reward model on a simulated teacher's Nav2D labels: rank correlation and region F1 per round")]
struct Args {
    /// oracle, stochastic, myopic, skip, equal or mistake.
    #[arg(long, default_value = "mistake")]
    teacher: String,
    /// Flip probability of the `mistake` teacher.
    #[arg(long, default_value_t = 0.1)]
    mistake_prob: f64,
    /// reward_model.holdout: labels held out once they contradict (0: no guard).
    #[arg(long, default_value_t = RewardModelConfig::default().holdout)]
    holdout: f64,
    /// reward_model.patience.
    #[arg(long, default_value_t = RewardModelConfig::default().patience)]
    patience: usize,
    /// The true reward's shape: distance or gaussian.
    #[arg(long, default_value = "distance")]
    reward: String,
    /// The goal, "x,y".
    #[arg(long, default_value = "0.75,0.75")]
    goal: String,
    /// Preferred-region threshold beta (quantile rule).
    #[arg(long, default_value_t = 0.75)]
    beta: f64,
    #[arg(long, default_value_t = 10)]
    rounds: usize,
    #[arg(long, default_value_t = 128)]
    queries: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

const SEGMENT: usize = 50;
const EPISODE: usize = 100;

/// One segment of a smooth random walk from the centre (step 0.05, clipped to the room).
fn segment(rng: &mut impl Rng) -> Vec<[f32; 2]> {
    let (mut x, mut y) = (0.0f64, 0.0f64);
    let mut heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let mut walk = Vec::with_capacity(EPISODE);
    for _ in 0..EPISODE {
        heading += rng.random_range(-0.6..0.6);
        x = (x + 0.05 * heading.cos()).clamp(-1.0, 1.0);
        y = (y + 0.05 * heading.sin()).clamp(-1.0, 1.0);
        walk.push([x as f32, y as f32]);
    }
    let start = rng.random_range(0..=EPISODE - SEGMENT);
    walk[start..start + SEGMENT].to_vec()
}

fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    for (rank, &i) in order.iter().enumerate() {
        r[i] = rank as f64;
    }
    r
}

/// Spearman's rank correlation (ties broken by position).
fn rank_correlation(a: &[f64], b: &[f64]) -> f64 {
    let (a, b) = (ranks(a), ranks(b));
    let n = a.len() as f64;
    let mean = (n - 1.0) / 2.0;
    let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - mean) * (y - mean)).sum();
    let var: f64 = a.iter().map(|x| (x - mean).powi(2)).sum();
    cov / var
}

fn parse<T: serde::de::DeserializeOwned>(what: &str, value: &str) -> Result<T> {
    serde_json::from_value(serde_json::Value::String(value.into())).with_context(|| format!("--{what} {value:?} is not one of the accepted names"))
}

fn main() -> Result<()> {
    let args = Args::parse();
    let kind: TeacherKind = parse("teacher", &args.teacher)?;
    let shape: Nav2dRewardShape = parse("reward", &args.reward)?;
    let goal: Vec<f64> = args.goal.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<_, _>>().with_context(|| format!("--goal {:?} is not \"x,y\"", args.goal))?;
    anyhow::ensure!(goal.len() == 2, "--goal {:?} needs two numbers, x,y", args.goal);
    let env = Nav2dConfig { goal: [goal[0], goal[1]], reward: shape, ..Default::default() };
    env.validate()?;
    let teacher_config = TeacherConfig { kind, mistake_prob: args.mistake_prob, seed: args.seed, ..Default::default() };
    teacher_config.validate()?;
    let config = RewardModelConfig { holdout: args.holdout, patience: args.patience, ..Default::default() };
    config.validate()?;
    anyhow::ensure!(args.beta > 0.0 && args.beta < 1.0, "--beta {} must lie in (0, 1)", args.beta);

    tch::set_num_threads(1);
    let task: Nav2dTask = env.task();
    let mut teacher = Teacher::new(teacher_config);
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut model = RewardModel::new(2, config, Device::Cpu, &mut rng);
    let grid: Vec<(f64, f64)> = Nav2dTask::grid(REGION_GRID).collect();
    let grid_states = Tensor::from_slice(&grid.iter().flat_map(|&(x, y)| [x as f32, y as f32]).collect::<Vec<_>>()).reshape([-1, 2]);
    let truth: Vec<f64> = grid.iter().map(|&(x, y)| task.reward(x, y)).collect();
    let region = task.region(args.beta, RegionRule::Quantile);
    let mut data = PreferenceData::default();
    let (mut guarded, start) = (false, std::time::Instant::now());
    println!("{kind:?} teacher, holdout {}, patience {}: round, labels, held out, epochs, train accuracy, rank correlation, region F1", args.holdout, args.patience);
    for round in 1..=args.rounds {
        for _ in 0..args.queries {
            let (a, b) = (segment(&mut rng), segment(&mut rng));
            let rewards = |s: &[[f32; 2]]| s.iter().map(|p| task.reward(f64::from(p[0]), f64::from(p[1])) as f32).collect::<Vec<_>>();
            if let Some(y0) = teacher.answer(&rewards(&a), &rewards(&b)).target() {
                data.push(a.as_flattened(), b.as_flattened(), y0);
            }
        }
        let report = model.fit(&data, SEGMENT, guarded, &mut rng)?;
        guarded |= report.guarded();
        let r_hat: Vec<f64> = Vec::<f32>::try_from(model.reward(&grid_states))?.into_iter().map(f64::from).collect();
        // S_hat: the grid's best (1 - beta) by r_hat, against the true region.
        let mut sorted = r_hat.clone();
        sorted.sort_by(f64::total_cmp);
        let threshold = sorted[((args.beta * sorted.len() as f64) as usize).min(sorted.len() - 1)];
        let (mut both, mut learned, mut true_only) = (0.0, 0.0, 0.0);
        for (&r, &(x, y)) in r_hat.iter().zip(&grid) {
            match (r > threshold, region.contains(x, y)) {
                (true, true) => both += 1.0,
                (true, false) => learned += 1.0,
                (false, true) => true_only += 1.0,
                _ => {}
            }
        }
        let f1 = 2.0 * both / (2.0 * both + learned + true_only);
        println!(
            "{round:3} {:5} {:4} {:4} {:.3} {:.3} {:.3}   ({:.0} s)",
            report.labels,
            report.held_out,
            report.epochs,
            report.accuracy,
            rank_correlation(&r_hat, &truth),
            f1,
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
