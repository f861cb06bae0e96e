//! A model's value at every replay row, computed once per model version.
//!
//! r_hat(s') changes only when the reward model is refitted, and log q(s'|z)
//! only when the discriminator is retrained (or, with the preferred-latent
//! input, when f_psi is refitted). SAC samples each row many times in between,
//! so recomputing both for every minibatch repeats the same arithmetic: the
//! reward ensemble alone costs about a quarter of a SAC update.
//!
//! A [`RowCache`] keeps one value per buffer row. The learner clears it exactly
//! when the model changes ([`RowCache::clear`], then fills every stored row in
//! blocks) and forgets a row when the buffer writes it ([`RowCache::forget`]).
//! A row asked for while not current is computed then, together with the other
//! rows written since the last computation, so the blocks are full of real
//! rows: each new row costs its share of one block, not a padded block.
//!
//! Cached values are bit for bit what a fresh evaluation gives, which keeps the
//! relabelling defect (a reward that belongs to an older model or another row)
//! impossible. That needs one more rule: every evaluation goes through
//! [`blocked`], which feeds the rows to the network in blocks of exactly
//! [`ROW_BLOCK`] rows (padded). A matmul's result for one row can change in the
//! last bits with the number of rows it is computed among, but at a fixed
//! number a row's result depends on that row alone, not on its block-mates or
//! its place in the block (this file's tests check it). So a row's value does
//! not depend on which minibatch or chunk it was computed in.

use anyhow::{Context, Result};
use tch::{Device, Tensor};

/// Rows per evaluation block: the default SAC minibatch, so a batch of fresh
/// rows costs one network pass.
pub const ROW_BLOCK: usize = 256;

/// `eval` applied to `rows` in blocks of exactly [`ROW_BLOCK`] rows: the last
/// block is padded with copies of its first row, and only the real rows'
/// values are kept. `eval` maps a block of row indices to a `[ROW_BLOCK]` tensor.
pub fn blocked(rows: &[usize], mut eval: impl FnMut(&[usize]) -> Result<Tensor>) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(rows.len());
    let mut block = Vec::with_capacity(ROW_BLOCK);
    for chunk in rows.chunks(ROW_BLOCK) {
        block.clear();
        block.extend_from_slice(chunk);
        block.resize(ROW_BLOCK, chunk[0]);
        let values = eval(&block)?;
        let values: Vec<f32> = Vec::try_from(values.to_device(Device::Cpu).flatten(0, -1)).context("reading a block of row values")?;
        anyhow::ensure!(values.len() == ROW_BLOCK, "a block of {ROW_BLOCK} rows gave {} values", values.len());
        out.extend_from_slice(&values[..chunk.len()]);
    }
    Ok(out)
}

/// One value per buffer row, with which rows are current.
#[derive(Debug, Clone)]
pub struct RowCache {
    values: Vec<f32>,
    current: Vec<bool>,
    /// Rows forgotten since the last computation (may repeat, may be current again).
    written: Vec<usize>,
    /// Rows computed since the cache was made (for the profile and tests).
    computed: u64,
}

impl RowCache {
    /// A cache for a buffer of `rows` rows, all unknown.
    pub fn new(rows: usize) -> Self {
        Self { values: vec![0.0; rows], current: vec![false; rows], written: Vec::new(), computed: 0 }
    }

    /// The model changed: no value is current.
    pub fn clear(&mut self) {
        self.current.fill(false);
        self.written.clear();
    }

    /// The buffer wrote `row`: its value is no longer current.
    pub fn forget(&mut self, row: usize) {
        self.current[row] = false;
        self.written.push(row);
    }

    /// Rows computed so far.
    pub fn computed(&self) -> u64 {
        self.computed
    }

    /// The values at `rows` (repeats allowed). Rows not current are computed
    /// by [`blocked`] with `eval` (each once) and kept; with them, rows written
    /// since, up to the end of the last block.
    pub fn values(&mut self, rows: &[usize], eval: impl FnMut(&[usize]) -> Result<Tensor>) -> Result<Vec<f32>> {
        let mut missing: Vec<usize> = Vec::new();
        for &row in rows {
            if !self.current[row] {
                self.current[row] = true; // taken once, even if asked for twice
                missing.push(row);
            }
        }
        if !missing.is_empty() {
            // Fill the last block with rows written since (the newest first).
            let full = missing.len().div_ceil(ROW_BLOCK) * ROW_BLOCK;
            while missing.len() < full {
                let Some(row) = self.written.pop() else { break };
                if !self.current[row] {
                    self.current[row] = true;
                    missing.push(row);
                }
            }
            match blocked(&missing, eval) {
                Ok(fresh) => missing.iter().zip(fresh).for_each(|(&row, v)| self.values[row] = v),
                Err(e) => {
                    missing.iter().for_each(|&row| self.current[row] = false);
                    return Err(e);
                }
            }
            self.computed += missing.len() as u64;
        }
        Ok(rows.iter().map(|&r| self.values[r]).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, EnsembleMlp};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tch::{nn::VarStore, Kind};

    /// The reward ensemble's shape (3 x 256-256-256, leaky ReLU, tanh head).
    fn ensemble(obs_dim: i64) -> (VarStore, EnsembleMlp) {
        let vs = VarStore::new(Device::Cpu);
        let net = EnsembleMlp::new(&(vs.root() / "r"), 3, &[obs_dim, 256, 256, 256, 1], Activation::LeakyRelu, Activation::Tanh, &mut ChaCha8Rng::seed_from_u64(3));
        (vs, net)
    }

    fn eval_on<'a>(net: &'a EnsembleMlp, data: &'a Tensor) -> impl FnMut(&[usize]) -> Result<Tensor> + 'a {
        move |rows: &[usize]| {
            let idx = Tensor::from_slice(&rows.iter().map(|&r| r as i64).collect::<Vec<_>>());
            Ok(tch::no_grad(|| net.forward_shared(&data.index_select(0, &idx)).squeeze_dim(-1).mean_dim(0, false, Kind::Float)))
        }
    }

    /// The property the cache rests on: at a fixed block size, a row's value
    /// depends on nothing but the row. Every row of 2000 is computed in blocks
    /// of random others at random places, and always gives the same bits.
    #[test]
    fn a_rows_value_does_not_depend_on_its_block() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for obs_dim in [2, 17] {
            let (_vs, net) = ensemble(obs_dim);
            let data = Tensor::randn([2000, obs_dim], (Kind::Float, Device::Cpu));
            let all: Vec<usize> = (0..2000).collect();
            let reference = blocked(&all, eval_on(&net, &data)).unwrap();
            for _ in 0..6 {
                let n = rng.random_range(1..700);
                let rows: Vec<usize> = (0..n).map(|_| rng.random_range(0..2000)).collect();
                let got = blocked(&rows, eval_on(&net, &data)).unwrap();
                for (&r, v) in rows.iter().zip(&got) {
                    assert_eq!(v.to_bits(), reference[r].to_bits(), "row {r} among {n} rows");
                }
            }
            // And a plain pass over exactly ROW_BLOCK rows (a default minibatch) agrees too.
            let batch: Vec<usize> = (0..ROW_BLOCK).map(|_| rng.random_range(0..2000)).collect();
            let plain: Vec<f32> = Vec::try_from(eval_on(&net, &data)(&batch).unwrap()).unwrap();
            for (&r, v) in batch.iter().zip(&plain) {
                assert_eq!(v.to_bits(), reference[r].to_bits(), "row {r} in a plain batch");
            }
        }
    }

    /// Rows written since the last computation fill the block a sampled row
    /// needs, so a block is computed for 256 real rows, not one and padding.
    #[test]
    fn written_rows_fill_the_block_of_a_missing_row() {
        let (_vs, net) = ensemble(2);
        let data = Tensor::randn([1000, 2], (Kind::Float, Device::Cpu));
        let mut cache = RowCache::new(1000);
        let all: Vec<usize> = (0..1000).collect();
        cache.values(&all, eval_on(&net, &data)).unwrap();
        (0..300).for_each(|r| cache.forget(r));
        cache.values(&[299], eval_on(&net, &data)).unwrap();
        assert_eq!(cache.computed(), 1000 + 256, "one block of the newest written rows");
        let current = cache.current.iter().filter(|&&c| c).count();
        assert_eq!(current, 700 + 256);
        assert!(cache.current[299] && cache.current[44] && !cache.current[43], "the newest written rows are taken first");
        let reference = blocked(&all, eval_on(&net, &data)).unwrap();
        for r in 0..1000 {
            if cache.current[r] {
                assert_eq!(cache.values[r].to_bits(), reference[r].to_bits(), "row {r}");
            }
        }
    }

    #[test]
    fn rows_are_computed_once_until_cleared_or_rewritten() {
        let (_vs, net) = ensemble(2);
        let data = Tensor::randn([600, 2], (Kind::Float, Device::Cpu));
        let mut cache = RowCache::new(600);
        let first = cache.values(&[5, 9, 5, 300], eval_on(&net, &data)).unwrap();
        assert_eq!(first[0].to_bits(), first[2].to_bits());
        assert_eq!(cache.computed(), 3, "a repeated row is computed once");
        cache.values(&[9, 300], eval_on(&net, &data)).unwrap();
        assert_eq!(cache.computed(), 3, "current rows are not computed again");
        // The buffer rewrites row 9; only it is computed again, from its new contents.
        let _ = data.get(9).fill_(0.7);
        cache.forget(9);
        let again = cache.values(&[5, 9], eval_on(&net, &data)).unwrap();
        assert_eq!(cache.computed(), 4);
        assert_eq!(again[0].to_bits(), first[0].to_bits());
        let fresh = blocked(&[9], eval_on(&net, &data)).unwrap()[0];
        assert_eq!(again[1].to_bits(), fresh.to_bits());
        assert_ne!(again[1].to_bits(), first[1].to_bits(), "row 9 kept its old value");
        cache.clear();
        cache.values(&[5, 9, 300], eval_on(&net, &data)).unwrap();
        assert_eq!(cache.computed(), 7, "a cleared cache computes every row again");
    }
}
