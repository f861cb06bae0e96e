//! The preferred region S_hat (paper eq. 6), and how beta reads r_hat.
//!
//! ```text
//! S_hat = { s in buffer : norm(r_hat(s)) > beta }
//! ```
//!
//! `norm` maps r_hat onto [0, 1] over a set R of reference states, in one of
//! two ways (`preference.region`, [`RegionRule`]):
//!
//! ```text
//! min_max:   norm(r) = (r - min_R r_hat) / (max_R r_hat - min_R r_hat)          (eq. 6)
//! quantile:  norm(r) = |{ s in R : r_hat(s) <= r }| / |R|     the fraction of R ranked at or below r
//! ```
//!
//! and R is either the states in the buffer (the paper's choice) or states
//! drawn uniformly over the env's observation box, where the env has one
//! (`preference.reference`).
//!
//! Why the choice matters. Labels from a rational teacher tell only which of
//! two segments has the larger return; r_hat fitted to them by eqs. 4-5 orders
//! states as the true reward does, but its shape is free: where the true
//! reward is flat (far from a gaussian bump) r_hat still spreads the states
//! apart, so `min_max` of r_hat puts far more states above beta than
//! `min_max` of the true reward would. A quantile needs only the order, so
//! `quantile` at beta means "the best (1 - beta) of the reference states" on
//! any reward shape. And a buffer that exploration has concentrated near the
//! goal moves both its min-max and its quantiles; uniform states do not move.
//!
//! The [`Normaliser`] keeps what `norm` needs (the range, or the reference
//! values in order) so that other states (the evaluation grid, a skill's
//! rollouts) are judged on the same scale. A tie counts as at or below, so
//! the best reference state always normalises to 1: when many buffer states
//! are one state (an agent pinned in a corner for hundreds of steps) and
//! r_hat ranks that state first, S_hat holds it rather than nothing. A constant r_hat (no information
//! yet) normalises to 1 everywhere: every state is preferred, so discovery
//! still has data.

pub use cdp_shared::region::RegionRule;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// The reference values a quantile normaliser keeps at most (evenly spaced ranks).
const KNOTS: usize = 4097;

/// What `norm` needs, fitted on r_hat over the reference states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Normaliser {
    /// The range of r_hat over the reference states.
    MinMax { min: f64, max: f64 },
    /// r_hat over the reference states in ascending order (at most [`KNOTS`]
    /// of them, at evenly spaced ranks).
    Quantile { sorted: Vec<f32> },
}

impl Normaliser {
    /// Fit `rule` on the reference states' rewards `[N]` (N > 0).
    pub fn fit(rule: RegionRule, rewards: &Tensor) -> Self {
        match rule {
            RegionRule::MinMax => Self::MinMax { min: rewards.min().double_value(&[]), max: rewards.max().double_value(&[]) },
            RegionRule::Quantile => {
                let (sorted, _) = rewards.to_kind(Kind::Float).to_device(tch::Device::Cpu).sort(0, false);
                let n = sorted.size()[0];
                let take = (KNOTS as i64).min(n);
                let ranks: Vec<i64> = (0..take).map(|i| if take > 1 { i * (n - 1) / (take - 1) } else { 0 }).collect();
                let knots = sorted.index_select(0, &Tensor::from_slice(&ranks));
                Self::Quantile { sorted: Vec::try_from(knots).expect("f32 values") }
            }
        }
    }

    /// Whether every value the normaliser keeps is finite.
    pub fn is_finite(&self) -> bool {
        match self {
            Self::MinMax { min, max } => min.is_finite() && max.is_finite(),
            Self::Quantile { sorted } => sorted.iter().all(|v| v.is_finite()),
        }
    }

    /// The lowest and highest reference reward.
    pub fn range(&self) -> (f64, f64) {
        match self {
            Self::MinMax { min, max } => (*min, *max),
            Self::Quantile { sorted } => (sorted.first().map_or(0.0, |&v| f64::from(v)), sorted.last().map_or(0.0, |&v| f64::from(v))),
        }
    }

    /// norm(r) (float, on `rewards`' device). min_max: in [0, 1] for rewards
    /// inside the fitted range; quantile: always in [0, 1].
    pub fn apply(&self, rewards: &Tensor) -> Tensor {
        let (lo, hi) = self.range();
        if hi - lo <= 1e-12 {
            return rewards.ones_like().to_kind(Kind::Float);
        }
        match self {
            Self::MinMax { .. } => ((rewards - lo) / (hi - lo)).to_kind(Kind::Float),
            Self::Quantile { sorted } => {
                let knots = Tensor::from_slice(sorted).to_device(rewards.device());
                // How many reference values lie at or below each reward.
                // (tch's receiver is the values searched for, the argument the sorted sequence.)
                let below = rewards.to_kind(Kind::Float).contiguous().searchsorted(&knots, false, false, "right", None::<&Tensor>);
                below.to_kind(Kind::Float) / sorted.len() as f64
            }
        }
    }

    /// Mask of the states whose normalised reward exceeds beta.
    pub fn in_region(&self, rewards: &Tensor, beta: f64) -> Tensor {
        self.apply(rewards).gt(beta)
    }
}

/// S_hat: the positions (into `rewards`, r_hat of the buffer's states) of the
/// states whose normalised reward exceeds beta, with `norm` fitted on
/// `reference` (r_hat of the reference states).
pub fn preferred_region(rewards: &Tensor, reference: &Tensor, rule: RegionRule, beta: f64) -> (Vec<usize>, Normaliser) {
    let norm = Normaliser::fit(rule, reference);
    let mask = norm.in_region(rewards, beta);
    let idx: Vec<i64> = Vec::try_from(mask.nonzero().squeeze_dim(-1)).expect("indices");
    (idx.into_iter().map(|i| i as usize).collect(), norm)
}

/// `n` states drawn uniformly over the box `bounds` (one (low, high) per
/// observation component), row-major `[n * d]`.
pub fn uniform_states(bounds: &[(f64, f64)], n: usize, rng: &mut impl rand::Rng) -> Vec<f32> {
    (0..n).flat_map(|_| bounds.iter().map(|&(lo, hi)| rng.random_range(lo..=hi) as f32).collect::<Vec<_>>()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_and_threshold_by_hand() {
        // r = (-2, 0, 1, 2): norm = (0, 0.5, 0.75, 1); beta 0.6 keeps the last two.
        let r = Tensor::from_slice(&[-2.0f32, 0.0, 1.0, 2.0]);
        let (idx, n) = preferred_region(&r, &r, RegionRule::MinMax, 0.6);
        assert_eq!(idx, vec![2, 3]);
        assert_eq!(n, Normaliser::MinMax { min: -2.0, max: 2.0 });
        let v: Vec<f32> = Vec::try_from(n.apply(&r)).unwrap();
        assert_eq!(v, vec![0.0, 0.5, 0.75, 1.0]);
        // Strictly above beta: a state exactly at 0.75 is out at beta 0.75.
        assert_eq!(preferred_region(&r, &r, RegionRule::MinMax, 0.75).0, vec![3]);
    }

    #[test]
    fn quantile_counts_the_reference_states_below() {
        // Reference 0..10 (in any order); the buffer's 4.5 has 5 of 10 below it: 0.5;
        // 7.0 has 8 at or below it (a tie counts as below): 0.8.
        let reference = Tensor::from_slice(&[9.0f32, 1.0, 2.0, 0.0, 4.0, 3.0, 8.0, 5.0, 7.0, 6.0]);
        let buffer = Tensor::from_slice(&[4.5f32, -1.0, 100.0, 7.0, 6.5]);
        let n = Normaliser::fit(RegionRule::Quantile, &reference);
        let v: Vec<f32> = Vec::try_from(n.apply(&buffer)).unwrap();
        assert_eq!(v, vec![0.5, 0.0, 1.0, 0.8, 0.7]);
        // beta 0.6: above the 6th of 10 reference values.
        assert_eq!(preferred_region(&buffer, &reference, RegionRule::Quantile, 0.6).0, vec![2, 3, 4]);
        // Any increasing transform of r_hat (here exp, the flat-tail shape) keeps the region.
        let (a, _) = preferred_region(&buffer, &reference, RegionRule::Quantile, 0.45);
        let (b, _) = preferred_region(&buffer.exp(), &reference.exp(), RegionRule::Quantile, 0.45);
        assert_eq!(a, b);
        // ... where min-max does not.
        let (a, _) = preferred_region(&buffer, &reference, RegionRule::MinMax, 0.45);
        let (b, _) = preferred_region(&buffer.exp(), &reference.exp(), RegionRule::MinMax, 0.45);
        assert_ne!(a, b);
    }

    #[test]
    fn quantile_keeps_at_most_knots_values_and_survives_json() {
        let reference = Tensor::arange(20_000, (Kind::Float, tch::Device::Cpu));
        let n = Normaliser::fit(RegionRule::Quantile, &reference);
        let Normaliser::Quantile { sorted } = &n else { panic!("{n:?}") };
        assert_eq!((sorted.len(), sorted[0], *sorted.last().unwrap()), (KNOTS, 0.0, 19_999.0));
        let v = f64::from(n.apply(&Tensor::from_slice(&[10_000.5f32])).double_value(&[0]));
        assert!((v - 0.5).abs() < 1e-3, "{v}");
        let back: Normaliser = serde_json::from_str(&serde_json::to_string(&n).unwrap()).unwrap();
        assert_eq!(back, n);
        // A checkpoint of an older version holds {min, max}: read as min-max.
        let old: Normaliser = serde_json::from_str(r#"{"min": -1.0, "max": 2.0}"#).unwrap();
        assert_eq!(old, Normaliser::MinMax { min: -1.0, max: 2.0 });
    }

    /// Half the buffer is one state, the one r_hat ranks first: at beta 0.75
    /// S_hat is that state's copies (strictly-below counting gave none).
    #[test]
    fn a_tied_best_state_is_preferred() {
        let r = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4, 0.9, 0.9, 0.9, 0.9]);
        let (idx, norm) = preferred_region(&r, &r, RegionRule::Quantile, 0.75);
        assert_eq!(idx, vec![4, 5, 6, 7]);
        let v: Vec<f32> = Vec::try_from(norm.apply(&r)).unwrap();
        assert_eq!(v, vec![0.125, 0.25, 0.375, 0.5, 1.0, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn constant_reward_prefers_everything() {
        let r = Tensor::from_slice(&[0.3f32; 5]);
        for rule in [RegionRule::MinMax, RegionRule::Quantile] {
            assert_eq!(preferred_region(&r, &r, rule, 0.9).0.len(), 5, "{rule:?}");
        }
    }

    #[test]
    fn uniform_states_fill_the_box() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let s = uniform_states(&[(-1.0, 1.0), (0.0, 0.5)], 1000, &mut rng);
        assert_eq!(s.len(), 2000);
        let (xs, ys): (Vec<f32>, Vec<f32>) = s.chunks(2).map(|p| (p[0], p[1])).unzip();
        assert!(xs.iter().all(|x| (-1.0..=1.0).contains(x)) && ys.iter().all(|y| (0.0..=0.5).contains(y)));
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(mean(&xs).abs() < 0.1 && (mean(&ys) - 0.25).abs() < 0.05);
    }
}
