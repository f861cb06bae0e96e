//! The preferred region S_hat (paper eq. 6).
//!
//! ```text
//! norm(r) = (r - min_B r_hat) / (max_B r_hat - min_B r_hat)      min-max over the buffer's states
//! S_hat   = { s in buffer : norm(r_hat(s)) > beta }
//! ```
//!
//! The [`Normaliser`] keeps the buffer's min and max so that other states
//! (the evaluation grid, a skill's rollouts) are judged on the same scale.
//! A constant r_hat (no information yet) normalises to 1 everywhere: every
//! state is preferred, so discovery still has data.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// The min and max of r_hat over the states the region was estimated on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normaliser {
    pub min: f64,
    pub max: f64,
}

impl Normaliser {
    /// The range of `rewards` (`[N]`, N > 0).
    pub fn fit(rewards: &Tensor) -> Self {
        Self { min: rewards.min().double_value(&[]), max: rewards.max().double_value(&[]) }
    }

    /// norm(r) in [0, 1] for states inside the fitted range (outside it may leave [0, 1]).
    pub fn apply(&self, rewards: &Tensor) -> Tensor {
        let span = self.max - self.min;
        if span <= 1e-12 {
            return rewards.ones_like().to_kind(Kind::Float);
        }
        (rewards - self.min) / span
    }

    /// Mask of the states whose normalised reward exceeds beta.
    pub fn in_region(&self, rewards: &Tensor, beta: f64) -> Tensor {
        self.apply(rewards).gt(beta)
    }
}

/// S_hat: the positions (into `rewards`) of the states whose normalised
/// reward exceeds beta, and the normaliser it used.
pub fn preferred_region(rewards: &Tensor, beta: f64) -> (Vec<usize>, Normaliser) {
    let norm = Normaliser::fit(rewards);
    let mask = norm.in_region(rewards, beta);
    let idx: Vec<i64> = Vec::try_from(mask.nonzero().squeeze_dim(-1)).expect("indices");
    (idx.into_iter().map(|i| i as usize).collect(), norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_and_threshold_by_hand() {
        // r = (-2, 0, 1, 2): norm = (0, 0.5, 0.75, 1); beta 0.6 keeps the last two.
        let r = Tensor::from_slice(&[-2.0f32, 0.0, 1.0, 2.0]);
        let (idx, n) = preferred_region(&r, 0.6);
        assert_eq!(idx, vec![2, 3]);
        assert_eq!(n, Normaliser { min: -2.0, max: 2.0 });
        let v: Vec<f32> = Vec::try_from(n.apply(&r)).unwrap();
        assert_eq!(v, vec![0.0, 0.5, 0.75, 1.0]);
        // Strictly above beta: a state exactly at 0.75 is out at beta 0.75.
        assert_eq!(preferred_region(&r, 0.75).0, vec![3]);
    }

    #[test]
    fn constant_reward_prefers_everything() {
        let r = Tensor::from_slice(&[0.3f32; 5]);
        assert_eq!(preferred_region(&r, 0.9).0.len(), 5);
    }
}
