//! Running scale of one reward term, so that the terms of eq. 12 can be put
//! on a common footing (`[reward] normalise = true`).
//!
//! On HalfCheetah the SMM term `-log rho(s'|z)` is a 17-d negative ELBO whose
//! spread across states is tens of nats, while `r_hat(s')` lies in [-1, 1]:
//! with all c = 1 the preference is drowned out. Dividing each term by a
//! running estimate of its standard deviation (as RND-style exploration
//! bonuses are scaled) makes the coefficients weigh terms of unit spread.
//! Only the scale changes, never the sign or the ordering of states.
//!
//! The estimate is an exponential moving average over sampled batches of the
//! term's mean and second moment; it is part of the checkpoint.

use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Weight of the newest batch in the moving averages.
const RATE: f64 = 0.01;
/// The smallest standard deviation divided by: a term is amplified at most 10x,
/// so a (nearly) constant one is not blown up.
const MIN_STD: f64 = 0.1;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunningScale {
    mean: f64,
    second: f64,
    batches: u64,
}

impl RunningScale {
    /// Fold a batch of the term into the estimate, then return it divided by
    /// the current standard deviation.
    pub fn normalise(&mut self, term: &Tensor) -> Tensor {
        let m = term.mean(tch::Kind::Double).double_value(&[]);
        let s = term.square().mean(tch::Kind::Double).double_value(&[]);
        // The first batch seeds the averages, so early batches are not shrunk toward 0.
        let rate = if self.batches == 0 { 1.0 } else { RATE };
        self.mean += rate * (m - self.mean);
        self.second += rate * (s - self.second);
        self.batches += 1;
        term / self.std()
    }

    /// The current standard deviation estimate (at least `MIN_STD`).
    pub fn std(&self) -> f64 {
        (self.second - self.mean * self.mean).max(0.0).sqrt().max(MIN_STD)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_batch_is_divided_by_its_own_std() {
        let mut scale = RunningScale::default();
        // mean 2, second moment (1 + 9) / 2 = 5, variance 1.
        let out = scale.normalise(&Tensor::from_slice(&[1.0f32, 3.0]));
        assert_eq!(Vec::<f32>::try_from(&out).unwrap(), vec![1.0, 3.0]);
        let out = RunningScale::default().normalise(&Tensor::from_slice(&[0.0f32, 20.0]));
        // mean 10, variance 100: divided by 10.
        assert_eq!(Vec::<f32>::try_from(&out).unwrap(), vec![0.0, 2.0]);
    }

    #[test]
    fn later_batches_move_the_estimate_by_the_rate() {
        let mut scale = RunningScale::default();
        let _ = scale.normalise(&Tensor::from_slice(&[1.0f32, 3.0])); // mean 2, second 5
        let _ = scale.normalise(&Tensor::from_slice(&[10.0f32, 10.0])); // mean 10, second 100
        let mean = 2.0 + RATE * 8.0;
        let second = 5.0 + RATE * 95.0;
        assert!((scale.std() - (second - mean * mean).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn a_constant_term_is_not_blown_up() {
        let mut scale = RunningScale::default();
        let out = scale.normalise(&Tensor::from_slice(&[0.5f32, 0.5]));
        assert_eq!(scale.std(), MIN_STD);
        assert_eq!(Vec::<f32>::try_from(&out).unwrap(), vec![5.0, 5.0]);
    }
}
