//! Simulated teachers (B-Pref, Lee et al. 2021): scripted stand-ins
//! for a person answering "which of these two segments is better?".
//!
//! Each sees the env's true reward of both segments (never the learner's
//! models) and returns one of the four answers a person has:
//!
//! ```text
//! R_i = sum_t gamma^(H-1-t) r_t                    gamma = 1, or 0.9 for `myopic`
//! oracle      left if R0 > R1, right if R1 > R0, equal on a tie
//! stochastic  left with probability sigmoid(beta_t (R0 - R1))           beta_t = 1
//! myopic      oracle on the discounted returns (recent steps weigh more)
//! skip        skip if max(R0, R1) < eps * typical, else oracle           eps = 0.1
//! equal       equal if |R0 - R1| < eps * typical, else oracle            eps = 0.1
//! mistake     oracle, flipped with probability 0.1
//! ```
//!
//! `typical` is the configured `typical_return`, or else the running mean of
//! |R| over every segment this teacher has seen (including the current two).
//! `skip` compares returns with a positive threshold, so it is meant for
//! non-negative rewards (Nav2D's `gaussian`, HalfCheetah `run`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use crate::config::{ensure, ConfigError};

/// A teacher's (or a person's) answer to one query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Answer {
    Left,
    Right,
    Equal,
    Skip,
}

impl Answer {
    /// The Bradley-Terry target y0 (preference for the left segment), None for skip.
    pub fn target(self) -> Option<f32> {
        match self {
            Self::Left => Some(1.0),
            Self::Right => Some(0.0),
            Self::Equal => Some(0.5),
            Self::Skip => None,
        }
    }

    pub fn flipped(self) -> Self {
        match self {
            Self::Left => Self::Right,
            Self::Right => Self::Left,
            other => other,
        }
    }
}

/// Which scripted teacher.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TeacherKind {
    #[default]
    Oracle,
    Stochastic,
    Myopic,
    Skip,
    Equal,
    Mistake,
}

/// The `[teacher]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherConfig {
    /// oracle (default), stochastic, myopic, skip, equal or mistake.
    pub kind: TeacherKind,
    /// Rationality beta_t of `stochastic`. Default 1.
    pub beta: f64,
    /// Discount of `myopic`. Default 0.9.
    pub myopic_gamma: f64,
    /// eps of `skip` and `equal`, a fraction of the typical return. Default 0.1.
    pub eps: f64,
    /// Flip probability of `mistake`. Default 0.1.
    pub mistake_prob: f64,
    /// The typical segment return for `skip` and `equal`; default: running mean |R|.
    pub typical_return: Option<f64>,
    /// Seed of the random teachers.
    pub seed: u64,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        Self { kind: TeacherKind::Oracle, beta: 1.0, myopic_gamma: 0.9, eps: 0.1, mistake_prob: 0.1, typical_return: None, seed: 0 }
    }
}

impl TeacherConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.beta > 0.0 && self.beta.is_finite(), "teacher.beta", self.beta, "must be a positive number")?;
        ensure((0.0..=1.0).contains(&self.myopic_gamma), "teacher.myopic_gamma", self.myopic_gamma, "must lie in [0, 1]")?;
        ensure((0.0..=1.0).contains(&self.mistake_prob), "teacher.mistake_prob", self.mistake_prob, "must lie in [0, 1]")?;
        ensure(self.eps >= 0.0, "teacher.eps", self.eps, "must be a non-negative number")?;
        if let Some(t) = self.typical_return {
            ensure(t > 0.0, "teacher.typical_return", t, "must be a positive number")?;
        }
        Ok(())
    }
}

/// A scripted teacher with its own seeded generator. It serialises whole
/// (generator state included), so a checkpointed run resumes it exactly.
#[derive(Clone, Serialize, Deserialize)]
pub struct Teacher {
    config: TeacherConfig,
    rng: ChaCha8Rng,
    abs_sum: f64,
    seen: u64,
}

/// `sum_t gamma^(H-1-t) r_t`.
pub fn discounted_return(rewards: &[f32], gamma: f64) -> f64 {
    rewards.iter().fold(0.0, |acc, &r| acc * gamma + f64::from(r))
}

impl Teacher {
    pub fn new(config: TeacherConfig) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Self { config, rng, abs_sum: 0.0, seen: 0 }
    }

    pub fn config(&self) -> &TeacherConfig {
        &self.config
    }

    /// Answer one query from the true rewards of its two segments.
    pub fn answer(&mut self, left: &[f32], right: &[f32]) -> Answer {
        let c = &self.config;
        let gamma = if c.kind == TeacherKind::Myopic { c.myopic_gamma } else { 1.0 };
        let (r0, r1) = (discounted_return(left, gamma), discounted_return(right, gamma));
        self.abs_sum += r0.abs() + r1.abs();
        self.seen += 2;
        let typical = c.typical_return.unwrap_or(self.abs_sum / self.seen as f64);
        let rational = if r0 > r1 {
            Answer::Left
        } else if r1 > r0 {
            Answer::Right
        } else {
            Answer::Equal
        };
        match c.kind {
            TeacherKind::Oracle | TeacherKind::Myopic => rational,
            TeacherKind::Stochastic => {
                let p_left = 1.0 / (1.0 + (-c.beta * (r0 - r1)).exp());
                if self.rng.random::<f64>() < p_left { Answer::Left } else { Answer::Right }
            }
            TeacherKind::Skip if r0.max(r1) < c.eps * typical => Answer::Skip,
            TeacherKind::Equal if (r0 - r1).abs() < c.eps * typical => Answer::Equal,
            TeacherKind::Skip | TeacherKind::Equal => rational,
            TeacherKind::Mistake => {
                if self.rng.random::<f64>() < c.mistake_prob { rational.flipped() } else { rational }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn teacher(kind: TeacherKind) -> Teacher {
        Teacher::new(TeacherConfig { kind, typical_return: Some(10.0), ..Default::default() })
    }

    #[test]
    fn discounted_returns_by_hand() {
        // gamma 0.9, r = (1, 2, 3): 0.81 * 1 + 0.9 * 2 + 3 = 5.61.
        assert!((discounted_return(&[1.0, 2.0, 3.0], 0.9) - 5.61).abs() < 1e-9);
        assert_eq!(discounted_return(&[1.0, 2.0, 3.0], 1.0), 6.0);
    }

    #[test]
    fn oracle_myopic_skip_equal_by_hand() {
        let mut o = teacher(TeacherKind::Oracle);
        assert_eq!(o.answer(&[1.0, 1.0], &[0.0, 1.5]), Answer::Left);
        assert_eq!(o.answer(&[0.0, 1.0], &[1.0, 0.0]), Answer::Equal);
        // Myopic (0.9): left 3 then 0 = 2.7, right 0 then 2.8 = 2.8: right; the oracle says left (3 > 2.8).
        assert_eq!(teacher(TeacherKind::Myopic).answer(&[3.0, 0.0], &[0.0, 2.8]), Answer::Right);
        assert_eq!(o.answer(&[3.0, 0.0], &[0.0, 2.8]), Answer::Left);
        // Skip below 0.1 * 10 = 1.
        let mut s = teacher(TeacherKind::Skip);
        assert_eq!(s.answer(&[0.5], &[0.9]), Answer::Skip);
        assert_eq!(s.answer(&[0.5], &[1.1]), Answer::Right);
        // Equal within 1.
        let mut e = teacher(TeacherKind::Equal);
        assert_eq!(e.answer(&[5.0], &[5.9]), Answer::Equal);
        assert_eq!(e.answer(&[5.0], &[6.1]), Answer::Right);
    }

    #[test]
    fn random_teachers_follow_their_probabilities_and_seeds() {
        // Stochastic with R0 - R1 = 1: P(left) = sigmoid(1) = 0.731.
        let mut st = teacher(TeacherKind::Stochastic);
        let lefts = (0..4000).filter(|_| st.answer(&[1.0], &[0.0]) == Answer::Left).count() as f64 / 4000.0;
        assert!((lefts - 0.731).abs() < 0.03, "{lefts}");
        let mut m = teacher(TeacherKind::Mistake);
        let flips = (0..4000).filter(|_| m.answer(&[1.0], &[0.0]) == Answer::Right).count() as f64 / 4000.0;
        assert!((flips - 0.1).abs() < 0.02, "{flips}");
        let run = || {
            let mut t = teacher(TeacherKind::Stochastic);
            (0..50).map(|_| t.answer(&[0.2], &[0.0])).collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn unknown_teacher_names_the_valid_ones() {
        let err = serde_json::from_str::<TeacherConfig>(r#"{"kind":"lazy"}"#).unwrap_err().to_string();
        assert!(err.contains("oracle") && err.contains("mistake"), "{err}");
    }
}
