//! Evaluation: rollouts of every skill with its deterministic policy and the metrics below.
//!
//! Each skill z runs `eval_episodes` episodes with `a = tanh(mu(s, z))`, all
//! in one batch of `K * eval_episodes` envs, in the env's evaluation mode
//! (Nav2D's starts perturbed by `env.eval_start_noise`, so a skill's episodes
//! differ). Then, from those rollouts:
//!
//! - Nav2D (`nav2d.rs`): `in_region` (fraction of final states in the true
//!   preferred region at beta, read by the run's `preference.region` rule over
//!   the whole room: `cdp_shared::env::Nav2dTask::region`) beside what a
//!   policy that never moves and a uniform-random one score on the same
//!   region, whether the start lies in it, how much of it the skills cover,
//!   the distinct skills inside it, each skill's distance moved;
//!   `skill_spread` (mean pairwise distance of the skills' final-state
//!   centroids), `distinct_skills` (the most skills whose centroids are
//!   pairwise more than 0.1 apart), region precision / recall / F1 of S_hat
//!   against the true region on a 101 x 101 grid, and the true region's area fraction.
//! - HalfCheetah: per-skill mean x-velocity, `velocity_var` (variance across
//!   skills of the per-step x-velocity, averaged over steps), the skills
//!   moving backwards, forwards and in the task's direction (mean |v_x| of at
//!   least 0.05 m/s; slower skills stand still), and `distinct_speeds` (the
//!   most skills whose mean x-velocities are pairwise more than 0.3 m/s apart:
//!   skills a person watching can tell apart by speed, where `discrim_acc`
//!   also counts differences of posture).
//! - Both: `discrim_acc`, the accuracy of argmax_z q(s|z) on the skills' final
//!   states (and on every visited state, `discrim_acc_all_steps`), and
//!   `skill_reward` (`skill_reward.rs`): how much of log q(s|z) on the
//!   visited states is the same for every skill.

use anyhow::{ensure, Context, Result};
use cdp_shared::env::nav2d::{TrueRegion, REGION_GRID};
use cdp_shared::env::{EnvConfig, Episodes, Nav2dTask, Starts};
use tch::{Device, Kind, Tensor};

use crate::algorithm::Learner;

/// Centroids at least this far apart count as distinct skills.
const DISTINCT: f64 = 0.1;
/// HalfCheetah: a skill whose mean |x-velocity| is below this stands still (m/s).
pub const STANDING: f64 = 0.05;
/// HalfCheetah: mean x-velocities more than this apart are distinct speeds (m/s).
pub const DISTINCT_SPEED: f64 = 0.3;
/// The most visited states the skill-reward figures are over (evenly strided).
const SKILL_REWARD_STATES: usize = 20_000;
/// States per discriminator pass of those figures (bounded memory: `[chunk, K, units]`).
const SKILL_REWARD_CHUNK: usize = 2048;

pub mod nav2d;
mod report;
mod rescore;
pub mod skill_reward;
mod table;

pub use report::{eval_seed, machine_here, summary};
pub use cdp_shared::schema::report::{CheetahMetrics, EvalReport, Machine, Nav2dMetrics, RunSummary, SkillEval, SkillRewardFigures};
pub use rescore::{rescore, TASK_FIELDS};
pub use table::{comparison, table};

/// The most of `speeds` that are pairwise more than `d` apart: in one
/// dimension, taking each value that clears the last one taken, in sorted
/// order, is optimal.
pub fn distinct_speeds(speeds: &[f64], d: f64) -> usize {
    let mut sorted = speeds.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mut last = f64::NEG_INFINITY;
    let mut count = 0;
    for v in sorted {
        if v - last > d {
            (last, count) = (v, count + 1);
        }
    }
    count
}

/// The most points of `c` that are pairwise more than `d` apart (exact for K <= 16).
pub fn max_separated(c: &[Vec<f64>], d: f64) -> usize {
    let k = c.len();
    let dist = |i: usize, j: usize| c[i].iter().zip(&c[j]).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
    if k > 16 {
        // Greedy for large K.
        let mut kept: Vec<usize> = Vec::new();
        for i in 0..k {
            if kept.iter().all(|&j| dist(i, j) > d) {
                kept.push(i);
            }
        }
        return kept.len();
    }
    (0u32..1 << k)
        .filter(|m| (0..k).all(|i| m & (1 << i) == 0 || (i + 1..k).all(|j| m & (1 << j) == 0 || dist(i, j) > d)))
        .map(|m| m.count_ones() as usize)
        .max()
        .unwrap_or(0)
}

/// Deterministic skill rollouts, `episodes_per_skill` of each skill in order:
/// episode `i` has skill `i / episodes_per_skill`. Flat `[t][i][..]` layouts.
#[derive(Debug, Clone)]
pub struct EvalRollouts {
    pub episodes_per_skill: usize,
    pub episode_len: usize,
    /// Observation each episode started from, `[n][obs_dim]`.
    pub start_obs: Vec<f32>,
    /// Observation after each step, `[episode_len][n][obs_dim]`.
    pub next_obs: Vec<f32>,
    /// Full env state after each step, `[episode_len][n][state_dim]`.
    pub states: Vec<f32>,
    /// The env's reward of each step, `[episode_len][n]`.
    pub rewards: Vec<f32>,
}

/// Roll out every skill deterministically in this process and compute the metrics.
pub fn evaluate(learner: &Learner, seed: u64) -> Result<EvalReport> {
    score(learner, &rollouts_in_process(learner, seed)?)
}

/// The evaluation's skills: env `i` runs skill `i / per_skill` (every skill
/// `per_skill` episodes side by side), one episode each.
struct EachSkill {
    per_skill: usize,
    episodes: u64,
}

impl Starts for EachSkill {
    fn skill(&mut self, env: usize) -> usize {
        env / self.per_skill
    }

    fn episode_id(&mut self) -> u64 {
        self.episodes += 1;
        self.episodes - 1
    }
}

/// The evaluation episodes, stepped here with the learner's skill policy.
pub fn rollouts_in_process(learner: &Learner, seed: u64) -> Result<EvalRollouts> {
    let config = learner.config();
    let (k, e) = (config.skills, config.schedule.eval_episodes);
    let n = k * e;
    let mut env = config.env.build(n, seed).context("building the evaluation envs")?;
    let spec = env.spec().clone();
    env.set_evaluation(true);
    let mut episodes = Episodes::new(env);
    let mut skills = EachSkill { per_skill: e, episodes: 0 };
    episodes.reset_all(&mut skills)?;
    let start_obs = episodes.obs.clone();
    let mut visited: Vec<f32> = Vec::with_capacity(spec.episode_len * n * spec.obs_dim);
    let mut states: Vec<f32> = Vec::with_capacity(spec.episode_len * n * spec.state_dim);
    let mut rewards: Vec<f32> = Vec::with_capacity(spec.episode_len * n);
    for _ in 0..spec.episode_len {
        let actions = learner.act_deterministic(&episodes.obs, &episodes.slots.z);
        episodes.step(&actions).context("evaluation step")?;
        let out = &episodes.out;
        visited.extend_from_slice(&out.next_obs);
        states.extend_from_slice(&out.state);
        rewards.extend_from_slice(&out.reward);
        episodes.advance(&mut skills);
    }
    Ok(EvalRollouts { episodes_per_skill: e, episode_len: spec.episode_len, start_obs, next_obs: visited, states, rewards })
}

/// The metrics of `rollouts` under the learner's models.
pub fn score(learner: &Learner, rollouts: &EvalRollouts) -> Result<EvalReport> {
    let config = learner.config();
    let spec = learner.spec().clone();
    let (k, e) = (config.skills, rollouts.episodes_per_skill);
    let n = k * e;
    ensure!(
        rollouts.episode_len == spec.episode_len
            && rollouts.start_obs.len() == n * spec.obs_dim
            && rollouts.next_obs.len() == n * spec.episode_len * spec.obs_dim
            && rollouts.states.len() == n * spec.episode_len * spec.state_dim
            && rollouts.rewards.len() == n * spec.episode_len,
        "evaluation rollouts of {} steps with {} / {} values do not fit {k} skills x {e} episodes of {} steps",
        rollouts.episode_len, rollouts.next_obs.len(), rollouts.states.len(), spec.episode_len
    );
    let z: Vec<usize> = (0..n).map(|i| i / e).collect();
    let (visited, states) = (&rollouts.next_obs, &rollouts.states);
    let l = spec.episode_len;
    let d = spec.obs_dim;
    let last = &visited[(l - 1) * n * d..];
    let final_t = Tensor::from_slice(last).reshape([n as i64, d as i64]).to_device(learner.device());
    let z_t = Tensor::from_slice(&z.iter().map(|&z| z as i64).collect::<Vec<_>>()).to_device(learner.device());
    let pred: Vec<i64> = Vec::try_from(learner.classify(&final_t).to_device(Device::Cpu))?;
    let all_t = Tensor::from_slice(&visited).reshape([(l * n) as i64, d as i64]).to_device(learner.device());
    let all_z = z_t.repeat([l as i64]);
    let all_acc = learner.classify(&all_t).eq_tensor(&all_z).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    let skill_reward = skill_reward_figures(learner, &all_t, &z, n)?;

    let targets: Option<Vec<f64>> = learner.skill_targets().map(|t| Vec::try_from(t.to_device(Device::Cpu).to_kind(Kind::Double).flatten(0, -1))).transpose()?;
    let mut per_skill = Vec::with_capacity(k);
    for s in 0..k {
        let rows: Vec<usize> = (s * e..(s + 1) * e).collect();
        let centroid: Vec<f64> = (0..d).map(|j| rows.iter().map(|&i| f64::from(last[i * d + j])).sum::<f64>() / e as f64).collect();
        let acc = rows.iter().filter(|&&i| pred[i] == s as i64).count() as f64 / e as f64;
        let ret = rows.iter().map(|&i| (0..l).map(|t| f64::from(rollouts.rewards[t * n + i])).sum::<f64>()).sum::<f64>() / e as f64;
        let sd = spec.state_dim;
        let round = |v: f32| (v * 1000.0).round() / 1000.0;
        let path = (0..l).map(|t| config.env.drawn(&states[(t * n + s * e) * sd..(t * n + s * e + 1) * sd]).into_iter().map(round).collect()).collect();
        per_skill.push(SkillEval {
            skill: s,
            final_centroid: centroid,
            discrim_acc: acc,
            in_region: None,
            mean_x_velocity: None,
            mean_return: Some(ret),
            target: None,
            path: Some(path),
            distance_moved: None,
            starts: None,
            finals: None,
        });
        if let Some(t) = &targets {
            let w = t.len() / k;
            per_skill[s].target = Some(t[s * w..(s + 1) * w].to_vec());
        }
    }
    let discrim_acc = pred.iter().zip(&z).filter(|(p, z)| **p == **z as i64).count() as f64 / n as f64;

    let (mut nav2d, mut half_cheetah) = (None, None);
    match &config.env {
        EnvConfig::Nav2d(c) => nav2d = Some(nav2d_figures(learner, c, rollouts, last, &mut per_skill)?),
        EnvConfig::HalfCheetah(c) => half_cheetah = Some(cheetah_figures(c, &spec, states, n, e, &mut per_skill)),
    }
    Ok(EvalReport {
        method: serde_json::to_value(config.method)?.as_str().unwrap_or("?").to_string(),
        env: spec.name.clone(),
        skills: k,
        episodes_per_skill: e,
        skill_steps: learner.progress().skill_steps,
        discrim_acc,
        discrim_acc_all_steps: all_acc,
        explore_oracle_return: learner.progress().explore_oracle_return,
        eval_return: Some(per_skill.iter().filter_map(|s| s.mean_return).sum::<f64>() / k as f64),
        per_skill,
        nav2d,
        half_cheetah,
        skill_reward,
    })
}

/// Nav2D's figures (`nav2d.rs`: in_region, the null baselines, coverage,
/// distinct skills, distances) from each episode's start and final
/// observation `last`, each skill's starts and finals into `per_skill`, and
/// how well the learned reward knows the true region.
fn nav2d_figures(learner: &Learner, c: &cdp_shared::env::Nav2dConfig, rollouts: &EvalRollouts, last: &[f32], per_skill: &mut [SkillEval]) -> Result<Nav2dMetrics> {
    let config = learner.config();
    let (k, e, d) = (config.skills, rollouts.episodes_per_skill, learner.spec().obs_dim);
    let n = k * e;
    let region = c.task().region(config.preference.beta, config.preference.region);
    let xy = |v: &[f32], i: usize| [f64::from(v[i * d]), f64::from(v[i * d + 1])];
    let episodes = nav2d::Nav2dEpisodes {
        skills: k,
        episodes_per_skill: e,
        starts: (0..n).map(|i| xy(&rollouts.start_obs, i)).collect(),
        finals: (0..n).map(|i| xy(last, i)).collect(),
    };
    let random = nav2d::random_policy_finals(c, eval_seed(config))?;
    let (mut metrics, skills) = nav2d::score(&episodes, &region, &random);
    for (s, figures) in per_skill.iter_mut().zip(&skills) {
        let rows = s.skill * e..(s.skill + 1) * e;
        figures.put_into(s);
        s.starts = Some(episodes.starts[rows.clone()].to_vec());
        s.finals = Some(episodes.finals[rows].to_vec());
    }
    (metrics.region_precision, metrics.region_recall, metrics.region_f1) = region_scores(learner, &region, config.preference.beta);
    metrics.reward_rank_correlation = reward_rank_correlation(learner, &c.task());
    Ok(metrics)
}

/// HalfCheetah's figures from the x velocity of every step (`states`, `n`
/// episodes side by side, `e` per skill): each skill's mean speed into
/// `per_skill`, the variance of the skills' speeds (the paper's velocity
/// variance), the skills moving each way, distinct speeds, distance covered.
fn cheetah_figures(c: &cdp_shared::env::HalfCheetahConfig, spec: &cdp_shared::env::EnvSpec, states: &[f32], n: usize, e: usize, per_skill: &mut [SkillEval]) -> CheetahMetrics {
    let (k, l, sd) = (per_skill.len(), spec.episode_len, spec.state_dim);
    let vx = |t: usize, i: usize| f64::from(states[(t * n + i) * sd + cdp_shared::env::half_cheetah::STATE_VX]);
    for s in per_skill.iter_mut() {
        let v: f64 = (0..l).flat_map(|t| (s.skill * e..(s.skill + 1) * e).map(move |i| (t, i))).map(|(t, i)| vx(t, i)).sum();
        s.mean_x_velocity = Some(v / (l * e) as f64);
    }
    let mut var_sum = 0.0;
    for t in 0..l {
        let means: Vec<f64> = (0..k).map(|s| (s * e..(s + 1) * e).map(|i| vx(t, i)).sum::<f64>() / e as f64).collect();
        let mu = means.iter().sum::<f64>() / k as f64;
        var_sum += means.iter().map(|m| (m - mu) * (m - mu)).sum::<f64>() / k as f64;
    }
    let speeds: Vec<f64> = per_skill.iter().filter_map(|s| s.mean_x_velocity).collect();
    let back = speeds.iter().filter(|&&v| v < -STANDING).count();
    let fwd = speeds.iter().filter(|&&v| v > STANDING).count();
    CheetahMetrics {
        velocity_var: var_sum / l as f64,
        backwards_fraction: back as f64 / k as f64,
        skills_backwards: back,
        skills_forwards: Some(fwd),
        skills_preferred_direction: Some(if c.task.direction() > 0.0 { fwd } else { back }),
        distinct_speeds: Some(distinct_speeds(&speeds, DISTINCT_SPEED)),
        mean_distance_covered: Some(speeds.iter().map(|v| v.abs() * l as f64 * spec.dt).sum::<f64>() / k as f64),
    }
}

/// The skill-reward figures over the visited states `[L * n, obs_dim]` (step
/// by step, episode `i` with skill `z[i]`), at most [`SKILL_REWARD_STATES`]
/// of them, evenly strided; none before a discriminator is trained.
fn skill_reward_figures(learner: &Learner, visited: &Tensor, z: &[usize], n: usize) -> Result<Option<skill_reward::SkillRewardFigures>> {
    let total = visited.size()[0] as usize;
    let stride = total.div_ceil(SKILL_REWARD_STATES).max(1);
    let rows: Vec<usize> = (0..total).step_by(stride).collect();
    let mut log_q = Vec::with_capacity(rows.len());
    for block in rows.chunks(SKILL_REWARD_CHUNK) {
        let index = Tensor::from_slice(&block.iter().map(|&r| r as i64).collect::<Vec<_>>()).to_device(visited.device());
        let Some(all) = learner.log_q_all(&visited.index_select(0, &index)) else { return Ok(None) };
        let all: Vec<Vec<f64>> = Vec::try_from(all.to_device(Device::Cpu).to_kind(Kind::Double)).context("log q of the visited states")?;
        log_q.extend(all);
    }
    let own: Vec<usize> = rows.iter().map(|&r| z[r % n]).collect();
    Ok(skill_reward::figures(&log_q, &own, learner.disc_units() as usize))
}

/// Precision, recall and F1 of the estimated region against the true one on a 101 x 101 grid.
fn region_scores(learner: &Learner, truth: &TrueRegion, beta: f64) -> (Option<f64>, Option<f64>, Option<f64>) {
    let (grid, pts) = room_grid(learner);
    let Some(norm) = learner.normalised_reward(&pts) else { return (None, None, None) };
    let predicted: Vec<bool> = Vec::try_from(norm.gt(beta).to_device(Device::Cpu)).expect("mask");
    let truth: Vec<bool> = grid.iter().map(|&(x, y)| truth.contains(x, y)).collect();
    let tp = predicted.iter().zip(&truth).filter(|(p, t)| **p && **t).count() as f64;
    let pp = predicted.iter().filter(|p| **p).count() as f64;
    let tt = truth.iter().filter(|t| **t).count() as f64;
    let precision = if pp > 0.0 { tp / pp } else { 0.0 };
    let recall = if tt > 0.0 { tp / tt } else { 0.0 };
    let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
    (Some(precision), Some(recall), Some(f1))
}

/// The room's grid points, and as a tensor `[n, 2]` on the learner's device.
fn room_grid(learner: &Learner) -> (Vec<(f64, f64)>, Tensor) {
    let grid: Vec<(f64, f64)> = Nav2dTask::grid(REGION_GRID).collect();
    let flat: Vec<f32> = grid.iter().flat_map(|&(x, y)| [x as f32, y as f32]).collect();
    let pts = Tensor::from_slice(&flat).reshape([grid.len() as i64, 2]).to_device(learner.device());
    (grid, pts)
}

/// Spearman's rank correlation of r_hat with the true reward on the grid.
fn reward_rank_correlation(learner: &Learner, task: &Nav2dTask) -> Option<f64> {
    let (grid, pts) = room_grid(learner);
    let rhat: Vec<f64> = Vec::try_from(learner.rhat(&pts)?.to_device(Device::Cpu).to_kind(Kind::Double)).ok()?;
    let truth: Vec<f64> = grid.iter().map(|&(x, y)| task.reward(x, y)).collect();
    Some(pearson(&ranks(&rhat), &ranks(&truth)))
}

/// The rank of each value (ties share their mean rank).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        for &k in &order[i..=j] {
            r[k] = (i + j) as f64 / 2.0;
        }
        i = j + 1;
    }
    r
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let (va, vb): (f64, f64) = (a.iter().map(|x| (x - ma).powi(2)).sum(), b.iter().map(|y| (y - mb).powi(2)).sum());
    if va <= 0.0 || vb <= 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithm::Progress;

    /// A figure that does not exist yet (NaN, written as null) reads back as NaN.
    #[test]
    fn reports_with_missing_figures_read_back() {
        let p = Progress { skill_return: f64::NAN, explore_oracle_return: -5.0, ..Default::default() };
        let text = serde_json::to_string(&p).unwrap();
        assert!(text.contains("\"skill_return\":null"), "{text}");
        let back: Progress = serde_json::from_str(&text).unwrap();
        assert!(back.skill_return.is_nan() && back.explore_oracle_return == -5.0);
    }

    /// Exploration returns of different envs are averaged apart.
    #[test]
    fn the_comparison_averages_per_env_and_method() {
        let run = |env: &str, method: &str, ret: f64| {
            let eval = EvalReport {
                method: method.into(),
                env: env.into(),
                skills: 10,
                episodes_per_skill: 1,
                skill_steps: 0,
                discrim_acc: 1.0,
                discrim_acc_all_steps: 1.0,
                explore_oracle_return: ret,
                eval_return: None,
                per_skill: Vec::new(),
                nav2d: None,
                half_cheetah: None,
                skill_reward: None,
            };
            (format!("{env}_{method}"), RunSummary { eval, progress: Default::default(), events: Vec::new(), wall_seconds: 0.0, returns: Default::default(), config: None, machine: None, rescored_from: None })
        };
        let runs = [run("nav2d", "cdp", -50.0), run("nav2d", "cdp", -60.0), run("half_cheetah", "cdp", 80.0), run("nav2d", "smm", -140.0)];
        let text = comparison(&runs);
        let last = text.lines().last().unwrap();
        assert!(last.contains("nav2d cdp -55.00 (n=2)"), "{last}");
        assert!(last.contains("half_cheetah cdp 80.00 (n=1)"), "{last}");
        assert!(last.contains("nav2d smm -140.00 (n=1)"), "{last}");
    }

    #[test]
    fn rank_correlation_by_hand() {
        assert_eq!(ranks(&[3.0, 1.0, 2.0, 2.0]), vec![3.0, 0.0, 1.5, 1.5]);
        // Any increasing transform keeps the ranks: a perfect rank correlation.
        let x = [0.1, 0.5, 0.2, 0.9, 0.3];
        let y: Vec<f64> = x.iter().map(|v: &f64| (20.0 * v).exp()).collect();
        assert!((pearson(&ranks(&x), &ranks(&y)) - 1.0).abs() < 1e-12);
        let rev: Vec<f64> = x.iter().map(|v| -v).collect();
        assert!((pearson(&ranks(&x), &ranks(&rev)) + 1.0).abs() < 1e-12);
    }

    #[test]
    fn distinct_speeds_by_hand() {
        // -2.47 twice counts once; -2.0 is 0.47 from it; -1.8 is only 0.2 from -2.0;
        // 0.0 and 0.31 clear each other.
        assert_eq!(distinct_speeds(&[-2.47, 0.0, -2.47, -2.0, -1.8, 0.31], DISTINCT_SPEED), 4);
        assert_eq!(distinct_speeds(&[1.0; 5], DISTINCT_SPEED), 1);
        assert_eq!(distinct_speeds(&[], DISTINCT_SPEED), 0);
        // Exactly 0.3 apart is not more than 0.3 apart.
        assert_eq!(distinct_speeds(&[0.0, 0.25, 0.5], 0.25), 2);
    }

    #[test]
    fn separated_subsets_by_hand() {
        // Three points on a line 0.06 apart and one far away: at most 0, 0.12 and the far one.
        let c = vec![vec![0.0, 0.0], vec![0.06, 0.0], vec![0.12, 0.0], vec![1.0, 1.0]];
        assert_eq!(max_separated(&c, 0.1), 3);
        assert_eq!(max_separated(&c, 2.0), 1);
        assert_eq!(max_separated(&c, 0.01), 4);
    }
}
