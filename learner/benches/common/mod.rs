//! What the learner's benchmarks share: the SAC shapes, the matmuls one
//! update runs (for the physical limit), and a SAC updater on a fixed batch.

#![allow(dead_code)] // each bench uses its own part

use std::time::Instant;

use cdp_learner::sac::{Sac, SacBatch};
use cdp_shared::schema::SacConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

pub const BATCH: i64 = 256;
pub const HIDDEN: [i64; 2] = [300, 300];

pub fn layers(i: i64, o: i64) -> Vec<(i64, i64)> {
    let dims = [&[i][..], &HIDDEN, &[o]].concat();
    dims.windows(2).map(|w| (w[0], w[1])).collect()
}

/// One matmul shape: `batch` independent (m x k) . (k x n) products, run `count` times per update.
#[derive(Clone, Copy)]
pub struct Mm {
    pub batch: i64,
    pub m: i64,
    pub k: i64,
    pub n: i64,
    pub count: usize,
}

/// The matmuls one update needs, as `Sac::update` runs them: the twin critics
/// as one batched matmul of 2 per layer, the actor's two forward passes (a' at
/// x' for the target, a~ at x for its loss) as one over 2B rows. The PyTorch
/// baseline runs two critic networks and two actor passes: the same arithmetic.
pub fn update_matmuls(in_dim: i64, act: i64) -> Vec<Mm> {
    let (a, q) = (layers(in_dim, 2 * act), layers(in_dim + act, 1));
    let b = BATCH;
    let mut v = Vec::new();
    let fwd = |v: &mut Vec<Mm>, net: &[(i64, i64)], batch: i64, rows: i64| net.iter().for_each(|&(i, o)| v.push(Mm { batch, m: rows, k: i, n: o, count: 1 }));
    // Backward: grads of the weights being trained (o x b x i), grads of the inputs
    // (b x o x i) of every layer whose input needs one. The actor's loss needs no
    // critic weight gradients.
    let bwd = |v: &mut Vec<Mm>, net: &[(i64, i64)], batch: i64, weights: bool, first_input: bool| {
        for (k, &(i, o)) in net.iter().enumerate() {
            if weights {
                v.push(Mm { batch, m: o, k: b, n: i, count: 1 });
            }
            if k > 0 || first_input {
                v.push(Mm { batch, m: b, k: o, n: i, count: 1 });
            }
        }
    };
    fwd(&mut v, &a, 1, 2 * b); // a' ~ pi(x') and a~ ~ pi(x)
    fwd(&mut v, &q, 2, b); // target: Q'_1, Q'_2
    fwd(&mut v, &q, 2, b); // critic loss
    bwd(&mut v, &q, 2, true, false);
    fwd(&mut v, &q, 2, b); // actor loss: Q(x, a~)
    bwd(&mut v, &q, 2, false, true); // through Q to a~
    bwd(&mut v, &a, 1, true, false);
    v
}

pub fn flops(mm: &[Mm]) -> f64 {
    mm.iter().map(|x| 2.0 * (x.batch * x.m * x.k * x.n) as f64 * x.count as f64).sum()
}

/// Seconds the matmuls of one update take alone: each shape run `reps` times
/// on the same inputs (warm caches, the best case), the times summed.
pub fn matmul_seconds(mm: &[Mm], reps: usize) -> f64 {
    mm.iter()
        .map(|x| {
            let a = Tensor::randn([x.batch, x.m, x.k], (Kind::Float, Device::Cpu));
            let w = Tensor::randn([x.batch, x.k, x.n], (Kind::Float, Device::Cpu));
            let run = || if x.batch == 1 { a.get(0).mm(&w.get(0)) } else { a.bmm(&w) };
            for _ in 0..3 {
                let _ = run();
            }
            let start = Instant::now();
            for _ in 0..reps {
                let _ = run();
            }
            start.elapsed().as_secs_f64() / reps as f64 * x.count as f64
        })
        .sum()
}

/// One SAC learner at the given shapes, updated on one fixed random batch.
pub struct Updater {
    sac: Sac,
    batch: SacBatch,
    rng: ChaCha8Rng,
}

impl Updater {
    pub fn new(in_dim: i64, act: i64) -> Self {
        Self::with(in_dim, act, SacConfig { hidden: HIDDEN.to_vec(), ..SacConfig::exploration() }, BATCH)
    }

    /// A learner of `config` updated on a fixed random batch of `batch` rows.
    pub fn with(in_dim: i64, act: i64, config: SacConfig, batch: i64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let sac = Sac::new(in_dim, act, config, Device::Cpu, &mut rng);
        let mut me = Self { sac, batch: SacBatch::random(batch, in_dim, act), rng };
        me.seconds_per_update(20);
        me
    }

    /// One update on the fixed batch.
    pub fn update(&mut self) {
        self.sac.update(&self.batch, &mut self.rng);
    }

    pub fn seconds_per_update(&mut self, updates: usize) -> f64 {
        let start = Instant::now();
        for _ in 0..updates {
            self.sac.update(&self.batch, &mut self.rng);
        }
        start.elapsed().as_secs_f64() / updates as f64
    }
}

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

