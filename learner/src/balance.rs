//! Balanced draws for discovery (`discovery.balance`): the discriminator's
//! training states spread over where the states lie, not over how often
//! exploration visited each place.
//!
//! The VQ-VAE (eq. 2) places its K codes where its data is dense. Exploration
//! visits some parts of S_hat far more often than others (HalfCheetah spends
//! most steps at low speed), so codes crowd there and several skills become
//! one skill a person cannot tell apart. Flattening the density first gives
//! every part of the region its share of codes:
//!
//! ```text
//! cell(x)   = floor((x - mean) / (CELL * std))      per input component, stats over the data
//! p(cell)   ~ min(|cell|, median occupancy)          dense cells capped, sparse cells as they are
//! a draw    = a cell by p, then one of its states uniformly
//! ```
//!
//! Capping at the median occupancy (rather than weighting every occupied cell
//! equally) keeps a state visited once from weighing as much as a place
//! visited a thousand times. In many dimensions almost every state has a
//! cell of its own, and the draw is the plain uniform one.

use std::collections::HashMap;

use rand::Rng;
use tch::{Device, Kind, Tensor};

/// Width of a cell, in standard deviations of its component.
pub const CELL: f64 = 0.1;

/// `n` rows of `x` (`[N, d]`, N > 0) drawn with replacement, balanced as above.
pub fn balanced_rows(x: &Tensor, n: usize, rng: &mut impl Rng) -> Vec<i64> {
    let (rows, d) = (x.size()[0] as usize, x.size()[1] as usize);
    let x = x.to_device(Device::Cpu).to_kind(Kind::Double);
    let mean = x.mean_dim(0, false, Kind::Double);
    let std = x.std_dim(0, false, false).clamp_min(1e-8);
    let cells = ((x - mean) / (std * CELL)).floor().to_kind(Kind::Int64).contiguous();
    let keys: Vec<i64> = Vec::try_from(cells.flatten(0, -1)).expect("cell indices");
    let mut by_cell: HashMap<&[i64], Vec<i64>> = HashMap::new();
    for (row, key) in keys.chunks(d.max(1)).enumerate().take(rows) {
        by_cell.entry(key).or_default().push(row as i64);
    }
    let members: Vec<Vec<i64>> = by_cell.into_values().collect();
    let mut sizes: Vec<usize> = members.iter().map(Vec::len).collect();
    sizes.sort_unstable();
    let cap = sizes[sizes.len() / 2] as f64;
    // Cumulative cell weights min(|cell|, cap), then inverse-CDF draws.
    let mut cumulative = Vec::with_capacity(members.len());
    let mut total = 0.0;
    for m in &members {
        total += (m.len() as f64).min(cap);
        cumulative.push(total);
    }
    (0..n)
        .map(|_| {
            let u = rng.random_range(0.0..total);
            let cell = cumulative.partition_point(|&c| c <= u).min(members.len() - 1);
            let m = &members[cell];
            m[rng.random_range(0..m.len())]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn a_dense_cluster_no_longer_outweighs_a_sparse_stretch() {
        // 9,000 states piled at 0 and 1,000 spread evenly over [1, 4] (1-d).
        let mut v: Vec<f32> = vec![0.0; 9000];
        v.extend((0..1000).map(|i| 1.0 + 3.0 * i as f32 / 1000.0));
        let x = Tensor::from_slice(&v).unsqueeze(1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let rows = balanced_rows(&x, 20_000, &mut rng);
        let pile = rows.iter().filter(|&&r| r < 9000).count() as f64 / rows.len() as f64;
        // Uniform draws would take the pile 90% of the time; balanced, the pile
        // is one cell, capped at the stretch's occupancy, among ~ 40.
        assert!(pile < 0.06, "the pile still takes {pile:.3} of the draws");
        // The stretch itself is drawn evenly: its halves get about the same share.
        let low = rows.iter().filter(|&&r| (9000..9500).contains(&r)).count() as f64;
        let high = rows.iter().filter(|&&r| r >= 9500).count() as f64;
        assert!((low / high - 1.0).abs() < 0.15, "{low} vs {high}");
    }

    #[test]
    fn a_lone_outlier_keeps_its_small_weight() {
        // 999 states evenly in [0, 1], one far out at 100: its cell holds 1 state,
        // so it keeps about its uniform share, 1 draw in 1,000.
        let mut v: Vec<f32> = (0..999).map(|i| i as f32 / 999.0).collect();
        v.push(100.0);
        let x = Tensor::from_slice(&v).unsqueeze(1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let rows = balanced_rows(&x, 50_000, &mut rng);
        let out = rows.iter().filter(|&&r| r == 999).count() as f64 / rows.len() as f64;
        assert!(out < 0.01, "{out}");
    }
}
