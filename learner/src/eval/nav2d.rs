//! Nav2D's figures of the skills' evaluation episodes against the true
//! preferred region, beside the null baselines that any claim must beat.
//!
//! From the start and final state of every evaluation episode:
//!
//! ```text
//! in_region            share of the skills' final states inside the true region
//! start_in_region      whether the start (0, 0) lies inside it: then a skill that never moves scores in_region 1
//! null_still_*         a policy that does not move: its final states are its starts
//! null_random_*        uniform-random actions, NULL_EPISODES episodes from the same starts
//! coverage             share of the region's cells (a COVER_GRID x COVER_GRID grid over the room)
//!                      within COVER_RADIUS of some final state
//! coverage_ideal       the same for K points placed greedily to cover the most cells:
//!                      what K skills that spread through the region could reach
//! distinct_in_region   the most skills with their centroid inside the region and
//!                      pairwise more than DISTINCT apart
//! distance_moved       each episode's distance from its start to its final state
//! ```
//!
//! None of these needs the learner, so a run without preferences (EDL) can be
//! scored against any task's region from its report alone
//! (`cdp-learner rescore`).

use cdp_shared::env::nav2d::{TrueRegion, REGION_GRID};
use cdp_shared::env::{EnvConfig, Nav2dConfig, Nav2dTask, StepBatch};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{max_separated, Nav2dMetrics, DISTINCT};

/// Points per side of the grid over the room on which coverage is counted.
pub const COVER_GRID: usize = 51;
/// A region cell counts as covered within this distance of a final state.
pub const COVER_RADIUS: f64 = 0.2;
/// Episodes of the uniform-random null policy.
pub const NULL_EPISODES: usize = 1000;

/// The start and final (x, y) of every evaluation episode, skill-major:
/// episode `i` has skill `i / episodes_per_skill`.
#[derive(Debug, Clone)]
pub struct Nav2dEpisodes {
    pub skills: usize,
    pub episodes_per_skill: usize,
    pub starts: Vec<[f64; 2]>,
    pub finals: Vec<[f64; 2]>,
}

/// One skill's Nav2D figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Nav2dSkill {
    pub centroid: [f64; 2],
    pub in_region: f64,
    /// Mean and sample sd over its episodes of the distance from start to final state.
    pub distance_moved: (f64, f64),
}

impl Nav2dSkill {
    /// Put these figures (in-region fraction, distance moved) into the skill's report.
    pub fn put_into(&self, skill: &mut super::SkillEval) {
        skill.in_region = Some(self.in_region);
        skill.distance_moved = Some(self.distance_moved);
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Mean and sample standard deviation (0 for fewer than two values).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    let sd = if v.len() > 1 { (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
    (m, sd)
}

/// The cells of the true region on the coverage grid.
struct Cover {
    cells: Vec<[f64; 2]>,
}

impl Cover {
    fn of(region: &TrueRegion) -> Self {
        Self { cells: Nav2dTask::grid(COVER_GRID).filter(|&(x, y)| region.contains(x, y)).map(|(x, y)| [x, y]).collect() }
    }

    /// Share of the region's cells within COVER_RADIUS of one of `points` (None for an empty region).
    fn of_points(&self, points: &[[f64; 2]]) -> Option<f64> {
        (!self.cells.is_empty()).then(|| self.cells.iter().filter(|&&c| points.iter().any(|&p| dist(c, p) <= COVER_RADIUS)).count() as f64 / self.cells.len() as f64)
    }

    /// The coverage of `k` points placed greedily on the region's cells, each
    /// covering the most cells not yet covered (within 1 - 1/e of the best
    /// placement, and close to it in practice).
    fn ideal(&self, k: usize) -> Option<f64> {
        let n = self.cells.len();
        if n == 0 {
            return None;
        }
        let words = n.div_ceil(64);
        let reach: Vec<Vec<u64>> = self
            .cells
            .iter()
            .map(|&c| {
                let mut bits = vec![0u64; words];
                for (j, &d) in self.cells.iter().enumerate() {
                    if dist(c, d) <= COVER_RADIUS {
                        bits[j / 64] |= 1 << (j % 64);
                    }
                }
                bits
            })
            .collect();
        let mut covered = vec![0u64; words];
        for _ in 0..k {
            let gain = |r: &Vec<u64>| r.iter().zip(&covered).map(|(a, b)| (a & !b).count_ones()).sum::<u32>();
            let best = reach.iter().max_by_key(|r| gain(r)).expect("a non-empty region");
            if gain(best) == 0 {
                break;
            }
            for (c, b) in covered.iter_mut().zip(best) {
                *c |= b;
            }
        }
        Some(covered.iter().map(|w| w.count_ones()).sum::<u32>() as f64 / n as f64)
    }
}

/// `NULL_EPISODES` evaluation envs seeded by `seed`, reset: the envs and their starts.
fn null_envs(config: &Nav2dConfig, seed: u64) -> anyhow::Result<(Box<dyn cdp_shared::env::VecEnv>, Vec<f32>)> {
    let mut env = EnvConfig::Nav2d(config.clone()).build(NULL_EPISODES, seed)?;
    env.set_evaluation(true);
    let mut obs = vec![0.0; NULL_EPISODES * 2];
    env.reset_all(&mut obs)?;
    Ok((env, obs))
}

fn points(flat: &[f32]) -> Vec<[f64; 2]> {
    flat.chunks(2).map(|p| [f64::from(p[0]), f64::from(p[1])]).collect()
}

/// `NULL_EPISODES` evaluation starts (the env's `eval_start_noise`) seeded by
/// `seed`: where a policy that never moves ends.
pub fn evaluation_starts(config: &Nav2dConfig, seed: u64) -> anyhow::Result<Vec<[f64; 2]>> {
    Ok(points(&null_envs(config, seed)?.1))
}

/// The final states of `NULL_EPISODES` uniform-random episodes from the
/// evaluation's starts (the env's `eval_start_noise`), seeded by `seed`.
pub fn random_policy_finals(config: &Nav2dConfig, seed: u64) -> anyhow::Result<Vec<[f64; 2]>> {
    let n = NULL_EPISODES;
    let (mut env, _) = null_envs(config, seed)?;
    let spec = env.spec().clone();
    let mut out = StepBatch::new(&spec, n);
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5EED_0F_4A11);
    for _ in 0..spec.episode_len {
        let actions: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
        env.step(&actions, &mut out)?;
    }
    Ok(points(&out.next_obs))
}

/// Every figure above for `episodes` against `region`, and per skill.
/// `random_finals` are the null random policy's final states
/// ([`random_policy_finals`]). Region precision, recall and r_hat's rank
/// correlation need the learner's model and are left `None`.
pub fn score(episodes: &Nav2dEpisodes, region: &TrueRegion, random_finals: &[[f64; 2]]) -> (Nav2dMetrics, Vec<Nav2dSkill>) {
    let (k, e) = (episodes.skills, episodes.episodes_per_skill);
    let inside = |p: &[f64; 2]| region.contains(p[0], p[1]);
    let share = |ps: &[[f64; 2]]| ps.iter().filter(|p| inside(p)).count() as f64 / ps.len().max(1) as f64;
    let skills: Vec<Nav2dSkill> = (0..k)
        .map(|s| {
            let rows = s * e..(s + 1) * e;
            let finals = &episodes.finals[rows.clone()];
            let centroid = [0, 1].map(|j| finals.iter().map(|p| p[j]).sum::<f64>() / e as f64);
            let moved: Vec<f64> = rows.map(|i| dist(episodes.starts[i], episodes.finals[i])).collect();
            Nav2dSkill { centroid, in_region: share(finals), distance_moved: mean_sd(&moved) }
        })
        .collect();
    let cents: Vec<Vec<f64>> = skills.iter().map(|s| s.centroid.to_vec()).collect();
    let cents_inside: Vec<Vec<f64>> = skills.iter().filter(|s| inside(&s.centroid)).map(|s| s.centroid.to_vec()).collect();
    let mut pair_sum = 0.0;
    for i in 0..k {
        for j in i + 1..k {
            pair_sum += dist(skills[i].centroid, skills[j].centroid);
        }
    }
    let cover = Cover::of(region);
    // The random policy's coverage with K points at a time, averaged over its episodes in groups of K.
    let groups: Vec<f64> = random_finals.chunks_exact(k.max(1)).filter_map(|g| cover.of_points(g)).collect();
    let metrics = Nav2dMetrics {
        in_region: skills.iter().map(|s| s.in_region).sum::<f64>() / k.max(1) as f64,
        skill_spread: if k > 1 { pair_sum / (k * (k - 1) / 2) as f64 } else { 0.0 },
        distinct_skills: max_separated(&cents, DISTINCT),
        true_region_fraction: region.area_fraction(REGION_GRID),
        region_precision: None,
        region_recall: None,
        region_f1: None,
        reward_rank_correlation: None,
        mean_distance_from_start: Some(skills.iter().map(|s| s.centroid[0].hypot(s.centroid[1])).sum::<f64>() / k.max(1) as f64),
        start_in_region: Some(region.contains(0.0, 0.0)),
        null_still_in_region: Some(share(&episodes.starts)),
        null_random_in_region: Some(share(random_finals)),
        coverage: cover.of_points(&episodes.finals),
        coverage_ideal: cover.ideal(k),
        null_still_coverage: cover.of_points(&episodes.starts),
        null_random_coverage: (!groups.is_empty()).then(|| groups.iter().sum::<f64>() / groups.len() as f64),
        distinct_in_region: Some(max_separated(&cents_inside, DISTINCT)),
        mean_distance_moved: Some(skills.iter().map(|s| s.distance_moved.0).sum::<f64>() / k.max(1) as f64),
    };
    (metrics, skills)
}

/// The region's nearest and farthest cells from the start (on the coverage
/// grid): how far a skill must go to enter it and how far it reaches.
pub fn reach(region: &TrueRegion) -> Option<(f64, f64)> {
    let cells = Cover::of(region).cells;
    let d: Vec<f64> = cells.iter().map(|c| c[0].hypot(c[1])).collect();
    (!d.is_empty()).then(|| (d.iter().copied().fold(f64::INFINITY, f64::min), d.iter().copied().fold(0.0, f64::max)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::region::RegionRule;

    fn corner() -> (Nav2dConfig, TrueRegion) {
        let c = Nav2dConfig::default();
        let r = c.task().region(0.9, RegionRule::Quantile);
        (c, r)
    }

    /// A policy that stays at the start scores 0 on a region that leaves the start out, and so do the null baselines' figures.
    #[test]
    fn standing_still_fails_a_region_without_the_start() {
        let (c, region) = corner();
        let starts = vec![[0.01, -0.02]; 20];
        let eps = Nav2dEpisodes { skills: 10, episodes_per_skill: 2, starts: starts.clone(), finals: starts };
        let random = random_policy_finals(&c, 7).unwrap();
        let (m, per_skill) = score(&eps, &region, &random);
        assert_eq!(m.start_in_region, Some(false));
        assert_eq!(m.in_region, 0.0);
        assert_eq!(m.null_still_in_region, Some(0.0));
        assert!(m.null_random_in_region.unwrap() < 0.05, "{:?}", m.null_random_in_region);
        assert_eq!(m.coverage, Some(0.0));
        assert_eq!(m.distinct_in_region, Some(0));
        assert_eq!(m.distinct_skills, 1);
        assert!(per_skill.iter().all(|s| s.distance_moved == (0.0, 0.0)));
    }

    /// Skills spread through the region cover most of what K points can; skills
    /// huddled at its near edge are inside it but cover little, which in_region alone hides.
    #[test]
    fn coverage_tells_spread_skills_from_huddled_ones() {
        let (c, region) = corner();
        let random = random_policy_finals(&c, 7).unwrap();
        let (near, far) = reach(&region).unwrap();
        assert!(near > 0.6 && far > 1.3, "{near} {far}");
        // Ten points on a grid through the corner region, and ten along its near edge.
        let spread: Vec<[f64; 2]> = [0.55, 0.7, 0.85, 1.0].iter().flat_map(|&x| [0.55, 0.7, 0.85, 1.0].map(move |y| [x, y])).filter(|p| region.contains(p[0], p[1])).take(10).collect();
        assert_eq!(spread.len(), 10);
        // The region is a disc around the goal: the huddled skills sit on an arc
        // of it just inside its edge, on the side that faces the start.
        let g = 0.75f64;
        let edge = g.hypot(g) - near - 0.04;
        let huddled: Vec<[f64; 2]> = (0..10)
            .map(|i| {
                let a = 1.25 * std::f64::consts::PI + (f64::from(i) - 4.5) * 0.12;
                [g + edge * a.cos(), g + edge * a.sin()]
            })
            .collect();
        let eps = |finals: Vec<[f64; 2]>| Nav2dEpisodes { skills: 10, episodes_per_skill: 1, starts: vec![[0.0, 0.0]; 10], finals };
        let (s, _) = score(&eps(spread), &region, &random);
        let (h, _) = score(&eps(huddled), &region, &random);
        assert_eq!((s.in_region, h.in_region), (1.0, 1.0));
        let ideal = s.coverage_ideal.unwrap();
        assert!(ideal > 0.95, "{ideal}");
        assert!(s.coverage.unwrap() > 0.8 * ideal, "{s:?}");
        assert!(h.coverage.unwrap() < 0.5 * s.coverage.unwrap(), "{h:?}");
        assert!(h.distinct_in_region.unwrap() < s.distinct_in_region.unwrap());
        assert!(s.null_random_coverage.unwrap() < 0.2, "{s:?}");
    }

    /// A region with the start inside: the null policies score in_region 1 (and the report says so).
    #[test]
    fn a_region_with_the_start_inside_is_passed_by_standing_still() {
        let c = Nav2dConfig::default();
        let region = c.task().region(0.5, RegionRule::Quantile);
        let starts: Vec<[f64; 2]> = (0..10).map(|i| [0.004 * f64::from(i), 0.0]).collect();
        let eps = Nav2dEpisodes { skills: 10, episodes_per_skill: 1, starts: starts.clone(), finals: starts };
        let (m, _) = score(&eps, &region, &random_policy_finals(&c, 1).unwrap());
        assert_eq!(m.start_in_region, Some(true));
        assert_eq!(m.in_region, 1.0);
        assert_eq!(m.null_still_in_region, Some(1.0));
        assert!(m.null_random_in_region.unwrap() > 0.5);
    }

    #[test]
    fn random_finals_follow_the_seed_and_start_around_the_origin() {
        let c = Nav2dConfig::default();
        let (a, b) = (random_policy_finals(&c, 3).unwrap(), random_policy_finals(&c, 3).unwrap());
        assert_eq!(a, b);
        assert_ne!(a, random_policy_finals(&c, 4).unwrap());
        let (m, _) = mean_sd(&a.iter().map(|p| p[0]).collect::<Vec<_>>());
        assert!(m.abs() < 0.05, "{m}");
        assert_eq!(mean_sd(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
    }
}
