//! How beta reads a reward: the rule that the learner's preferred region
//! S_hat, the evaluation's true region and the figures all share.
//!
//! A region at beta holds the states whose reward, normalised over a set of
//! reference states, exceeds beta (paper eq. 6). The normalisation is one of:
//!
//! ```text
//! min_max:   norm(r) = (r - min_R r) / (max_R r - min_R r)            the paper's eq. 6
//! quantile:  norm(r) = |{ s in R : r(s) <= r }| / |R|                the fraction of R ranked at or below
//! ```
//!
//! `quantile` at beta is "the best (1 - beta) of the reference states",
//! whatever the reward's shape: it depends only on how the reward orders
//! states, which is all that a rational teacher's preferences reveal.
//! `min_max` at beta is "at least beta of the way from the worst state to
//! the best", which depends on the shape.

use serde::{Deserialize, Serialize};

/// How beta reads a reward (`preference.region`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RegionRule {
    /// The fraction of the reference states with a lower reward.
    #[default]
    Quantile,
    /// Min-max normalisation over the reference states (the paper's eq. 6).
    MinMax,
}

/// The reference states R that the learner's S_hat normalises r_hat over (`preference.reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RegionReference {
    /// `uniform` where the env has an observation box (Nav2D), `buffer` otherwise.
    #[default]
    Auto,
    /// The states in the exploration buffer (the paper's).
    Buffer,
    /// States drawn uniformly over the env's observation box (fixed for the run).
    Uniform,
}
