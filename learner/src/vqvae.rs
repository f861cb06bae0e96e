//! The VQ-VAE skill discriminator q_phi (paper section 3.2, eq. 2; EDL).
//!
//! ```text
//! x_n   = clamp((x - mean) / std, -5, 5)          dataset normalisation (stats of the round's data)
//!         or clamp(((x - mean) / std) P, -5, 5)    with `project = n`: P [d, n] the round's top n
//!                                                  principal axes, whitened (units of variance 1)
//!         with `scale = "shared"`, (x - mean) / std is replaced by
//!         clamp((x - mean) / std, -5, 5) std / rms(std): each unit clamped in its own
//!         units, then one scale for all, so the units keep their relative spread
//! z_e   = enc(x_n)                                 d (or n) -> 32 -> 32 -> code_dim
//! k     = argmin_k || z_e - e_k ||^2               nearest of K codes
//! z_q   = z_e + sg[e_k - z_e]                      straight-through estimator
//! L     = || x_n - dec(z_q) ||^2 + || sg[z_e] - e_k ||^2 + beta || z_e - sg[e_k] ||^2     (eq. 2)
//! log q(x | z) = -|| x_n - dec(e_z) ||^2          fixed-variance Gaussian decoder
//! ```
//!
//! What the rewards (eq. 3, eq. 12 c) take of q is `reward`: log q(x|z) as
//! above (the reference code), the same per unit of x_n (divided by its
//! dimension), or the skill posterior log q(z|x) - log p(z) = log q(x|z) -
//! log sum_z' q(x|z') + log K (uniform p(z)), which drops the part of log q
//! that is the same for every skill.
//!
//! Codes that no sample picked during a chunk of iterations are restarted at a
//! random encoded sample of the current batch, so all K skills get a region
//! (a standard VQ-VAE remedy for codebook collapse; set `restart_dead_codes =
//! false` for the plain method). Weights persist across discovery rounds; with
//! `keep_units`, a round's new normalisation is taken as a change of units,
//! under which the encoder's first and the decoder's last layer are
//! re-expressed, so that a code still decodes to the same state when the
//! round's training begins.

use cdp_shared::schema::{QReward, UnitScale, VqVaeConfig};
use std::collections::HashMap;

use anyhow::{ensure, Result};
use rand::Rng;
pub use cdp_shared::schema::report::VqReport;
use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::{get, load_trained, save_trained};
use crate::nn::{Activation, Mlp};

const DEAD_CODE_WINDOW: usize = 100;

pub struct VqVae {
    config: VqVaeConfig,
    codes: i64,
    vs: VarStore,
    enc: Mlp,
    dec: Mlp,
    codebook: Tensor,
    mean: Tensor,
    std: Tensor,
    /// The whitened principal axes `[input_dim, project]` (with `project > 0`).
    axes: Option<Tensor>,
    opt: Adam,
    initialised: bool,
}

impl VqVae {
    /// K = `codes` skills over inputs of `input_dim`.
    pub fn new(input_dim: i64, codes: i64, config: VqVaeConfig, device: Device, rng: &mut impl Rng) -> Result<Self> {
        ensure!(
            config.project <= input_dim,
            "discriminator.project = {} asks for more principal axes than the discriminator's input has units ({input_dim})",
            config.project
        );
        let vs = VarStore::new(device);
        let units = if config.project > 0 { config.project } else { input_dim };
        let enc_dims = [&[units][..], &config.hidden, &[config.code_dim]].concat();
        let dec_dims: Vec<i64> = enc_dims.iter().rev().copied().collect();
        let enc = Mlp::new(&(vs.root() / "enc"), &enc_dims, Activation::Relu, Activation::Identity, rng);
        let dec = Mlp::new(&(vs.root() / "dec"), &dec_dims, Activation::Relu, Activation::Identity, rng);
        let codebook = vs.root().var_copy("codebook", &crate::nn::gaussian(rng, &[codes, config.code_dim], device));
        let mean = vs.root().zeros_no_train("mean", &[input_dim]);
        let std = vs.root().ones_no_train("std", &[input_dim]);
        let axes = (config.project > 0).then(|| vs.root().zeros_no_train("axes", &[input_dim, config.project]));
        let opt = Adam::new(&vs, config.lr);
        Ok(Self { config, codes, vs, enc, dec, codebook, mean, std, axes, opt, initialised: false })
    }

    pub fn codes(&self) -> i64 {
        self.codes
    }

    /// The units x_n has, the space log q is a distance in.
    pub fn units(&self) -> i64 {
        self.axes.as_ref().map_or(self.mean.size()[0], |a| a.size()[1])
    }

    /// The one scale of `scale = "shared"` relative to each unit's own:
    /// std / rms(std), `[d]`.
    fn shared_factor(&self) -> Tensor {
        &self.std / self.std.square().mean(Kind::Float).sqrt()
    }

    /// The input in the units the codes (or the principal axes) see.
    fn standardise(&self, x: &Tensor) -> Tensor {
        let x = (x - &self.mean) / &self.std;
        match self.config.scale {
            UnitScale::PerUnit => x,
            UnitScale::Shared => x.clamp(-self.config.clamp, self.config.clamp) * self.shared_factor(),
        }
    }

    fn normalise(&self, x: &Tensor) -> Tensor {
        let x = self.standardise(x);
        match (&self.axes, self.config.scale) {
            (Some(axes), _) => x.matmul(axes).clamp(-self.config.clamp, self.config.clamp),
            (None, UnitScale::PerUnit) => x.clamp(-self.config.clamp, self.config.clamp),
            // Each unit was clamped in its own deviations already.
            (None, UnitScale::Shared) => x,
        }
    }

    /// The round's top `project` principal axes of the standardised data
    /// `[N, d]`, each scaled to give its component variance 1, and signed to
    /// point the way the last round's axis did (so that weights carried over
    /// from that round see the same directions, where the axes stay put).
    fn fit_axes(&mut self, data: &Tensor) {
        if self.axes.is_none() {
            return;
        }
        let x = tch::no_grad(|| self.standardise(data));
        let Some(axes) = &mut self.axes else { return };
        tch::no_grad(|| {
            let n = x.size()[0].max(2) as f64;
            let cov = x.tr().matmul(&x) / (n - 1.0);
            let (values, vectors) = cov.to_kind(Kind::Double).linalg_eigh("L"); // ascending
            let p = axes.size()[1];
            let d = values.size()[0];
            let top = vectors.narrow(1, d - p, p).flip([1]).to_kind(Kind::Float);
            let scale = values.narrow(0, d - p, p).flip([0]).clamp_min(1e-6).sqrt().reciprocal().to_kind(Kind::Float);
            let mut new = top * scale.unsqueeze(0);
            if self.initialised {
                let sign = (&new * &*axes).sum_dim_intlist(0, true, Kind::Float).sign();
                let sign = sign.where_self(&sign.ne(0.0), &sign.ones_like());
                new *= sign;
            }
            axes.copy_(&new);
        });
    }

    /// Index of the nearest code for each encoded row `[N, code_dim]`.
    pub fn nearest(codebook: &Tensor, z_e: &Tensor) -> Tensor {
        let d = z_e.square().sum_dim_intlist(-1, true, Kind::Float) - z_e.matmul(&codebook.tr()) * 2.0
            + codebook.square().sum_dim_intlist(-1, false, Kind::Float);
        d.argmin(-1, false)
    }

    /// The loss of eq. 2 on normalised inputs, and the codes they chose.
    fn loss(&self, x_n: &Tensor) -> (Tensor, Tensor, Tensor) {
        let z_e = self.enc.forward(x_n);
        let k = tch::no_grad(|| Self::nearest(&self.codebook, &z_e));
        let e = self.codebook.index_select(0, &k);
        let z_q = &z_e + (&e - &z_e).detach(); // straight-through
        let recon = (self.dec.forward(&z_q) - x_n).square().sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
        let codebook_loss = (z_e.detach() - &e).square().sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
        let commit = (&z_e - e.detach()).square().sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
        (&recon + codebook_loss + commit * self.config.commitment, recon, k)
    }

    /// One discovery round on `data` (`[N, input_dim]`): set the normalisation
    /// from it, then `iterations` steps on random batches.
    pub fn fit(&mut self, data: &Tensor, rng: &mut impl Rng) -> Result<VqReport> {
        let n = data.size()[0];
        ensure!(n > 0, "no states to train the discriminator on");
        let (mean, std) = tch::no_grad(|| (data.mean_dim(0, false, Kind::Float), data.std_dim(0, false, false) + 1e-6));
        if self.initialised && self.config.keep_units {
            // The weights persist across rounds, but this round's statistics
            // change the units they work in: re-express the encoder's input
            // and the decoder's output in the new units, so each state encodes
            // and each code decodes to the same state as at the end of the
            // last round (up to the clamp), and training continues from there
            // instead of from codes moved by the change of units.
            //   x_old = (x - m0) / s0 = x_new * s1 / s0 + (m1 - m0) / s0
            //   y_new = (y_old * s0 + m0 - m1) / s1
            let (m0, s0) = (&self.mean, &self.std);
            self.enc.change_input_units(&(&std / s0), &((&mean - m0) / s0));
            self.dec.change_output_units(&(s0 / &std), &((m0 - &mean) / &std));
        }
        tch::no_grad(|| {
            self.mean.copy_(&mean);
            self.std.copy_(&std);
        });
        self.fit_axes(data);
        let x_all = self.normalise(data);
        let device = data.device();
        let bs = self.config.batch_size as i64;
        if !self.initialised {
            // Start the codes at encoded data points (random rows).
            let rows: Vec<i64> = (0..self.codes).map(|_| rng.random_range(0..n)).collect();
            let z = tch::no_grad(|| self.enc.forward(&x_all.index_select(0, &Tensor::from_slice(&rows).to_device(device))));
            tch::no_grad(|| self.codebook.copy_(&z));
            self.initialised = true;
        }
        let mut used = vec![false; self.codes as usize];
        let (mut recon_sum, mut restarts) = (0.0, 0);
        for it in 0..self.config.iterations {
            let rows: Vec<i64> = (0..bs).map(|_| rng.random_range(0..n)).collect();
            let x = x_all.index_select(0, &Tensor::from_slice(&rows).to_device(device));
            let (loss, recon, k) = self.loss(&x);
            self.opt.minimise(&loss);
            recon_sum += recon.double_value(&[]);
            for c in Vec::<i64>::try_from(k)? {
                used[c as usize] = true;
            }
            if self.config.restart_dead_codes && (it + 1) % DEAD_CODE_WINDOW == 0 && it + 1 < self.config.iterations {
                let z = tch::no_grad(|| self.enc.forward(&x));
                for (c, u) in used.iter_mut().enumerate() {
                    if !*u {
                        let r = rng.random_range(0..bs);
                        tch::no_grad(|| self.codebook.get(c as i64).copy_(&z.get(r)));
                        restarts += 1;
                    }
                    *u = false;
                }
            }
        }
        let k_all = tch::no_grad(|| Self::nearest(&self.codebook, &self.enc.forward(&x_all)));
        let codes_used = Vec::<i64>::try_from(k_all.bincount::<Tensor>(None, self.codes))?.iter().filter(|&&c| c > 0).count();
        Ok(VqReport { samples: n as usize, recon_loss: recon_sum / self.config.iterations.max(1) as f64, codes_used, restarts })
    }

    /// What the rewards take of q (`reward`) for inputs `[N, d]` and skills
    /// `[N]` (int64): `[N]`, no gradients.
    pub fn reward(&self, x: &Tensor, z: &Tensor) -> Tensor {
        match self.config.reward {
            QReward::LogQ => self.log_q(x, z),
            QReward::LogQPerUnit => self.log_q(x, z) / self.units() as f64,
            QReward::LogPosterior => tch::no_grad(|| {
                let all = self.log_q_all(x);
                all.gather(1, &z.unsqueeze(1), false).squeeze_dim(1) - all.logsumexp([1], false) + (self.codes as f64).ln()
            }),
        }
    }

    /// log q(x | z) for inputs `[N, d]` and skills `[N]` (int64): `[N]`, no gradients.
    pub fn log_q(&self, x: &Tensor, z: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let decoded = self.dec.forward(&self.codebook.index_select(0, z));
            -(self.normalise(x) - decoded).square().sum_dim_intlist(-1, false, Kind::Float)
        })
    }

    /// log q(x | z) for every z: `[N, K]`.
    pub fn log_q_all(&self, x: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let decoded = self.dec.forward(&self.codebook); // [K, d]
            -(self.normalise(x).unsqueeze(1) - decoded.unsqueeze(0)).square().sum_dim_intlist(-1, false, Kind::Float)
        })
    }

    /// argmax_z log q(x | z): which skill each input looks like, `[N]`.
    pub fn classify(&self, x: &Tensor) -> Tensor {
        self.log_q_all(x).argmax(-1, false)
    }

    /// The decoded centre dec(e_z) of every skill, in input units: `[K, d]`
    /// (with principal axes, the centre's place along them, back in input units).
    pub fn centres(&self) -> Tensor {
        tch::no_grad(|| {
            let decoded = self.dec.forward(&self.codebook);
            let standardised = match &self.axes {
                // Components c = x P back to the standardised input: c P^+.
                Some(axes) => decoded.matmul(&axes.pinverse(1e-10)),
                None => decoded,
            };
            let standardised = match self.config.scale {
                UnitScale::PerUnit => standardised,
                UnitScale::Shared => standardised / self.shared_factor(),
            };
            standardised * &self.std + &self.mean
        })
    }

    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = save_trained(prefix, &self.vs, &self.opt);
        out.push((format!("{prefix}.initialised"), Tensor::from(self.initialised as i64)));
        out
    }

    pub fn load_state(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> Result<()> {
        load_trained(prefix, &self.vs, &mut self.opt, saved)?;
        self.initialised = get(saved, &format!("{prefix}.initialised"))?.int64_value(&[]) != 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn nearest_code_by_hand() {
        let codebook = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 1.0, -1.0, 2.0]).reshape([3, 2]);
        let z = Tensor::from_slice(&[0.1f32, -0.2, 0.9, 1.2, -0.6, 1.9, 0.6, 0.6]).reshape([4, 2]);
        let k: Vec<i64> = Vec::try_from(VqVae::nearest(&codebook, &z)).unwrap();
        assert_eq!(k, vec![0, 1, 2, 1]);
    }

    #[test]
    fn straight_through_passes_the_decoder_gradient_to_the_encoder() {
        // z_q = z_e + sg[e - z_e] has value e and d z_q / d z_e = identity.
        let z_e = Tensor::from_slice(&[0.3f32, -0.2]).set_requires_grad(true);
        let e = Tensor::from_slice(&[1.0f32, 1.0]);
        let z_q = &z_e + (&e - &z_e).detach();
        assert!(z_q.allclose(&e, 0.0, 0.0, false));
        (&z_q * Tensor::from_slice(&[2.0f32, 3.0])).sum(Kind::Float).backward();
        let g: Vec<f32> = Vec::try_from(z_e.grad()).unwrap();
        assert_eq!(g, vec![2.0, 3.0]);
    }

    /// Four well-separated clusters and eight codes: every cluster gets a
    /// skill, no skill straddles two clusters, every decoded centre sits in a
    /// cluster, and log q is highest for the skill a sample is classified as.
    /// With keep_units, a round on data of other statistics changes the
    /// units, not the discriminator: before its first step every code decodes to the same
    /// state and every state gets the same skill as after the last round.
    #[test]
    fn a_new_rounds_normalisation_keeps_what_the_codes_decode_to() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<f32> = (0..1000).flat_map(|_| [rng.random_range(-1.0..1.0f32), rng.random_range(-0.5..0.5f32)]).collect();
        let data = Tensor::from_slice(&pts).reshape([1000, 2]);
        let mut vq = VqVae::new(2, 6, VqVaeConfig { iterations: 300, keep_units: true, ..Default::default() }, Device::Cpu, &mut rng).unwrap();
        vq.fit(&data, &mut rng).unwrap();
        // States well inside the clamp of both normalisations below.
        let inner = data.narrow(0, 0, 200) * 0.3;
        let (centres, encoded) = (vq.centres(), vq.enc.forward(&vq.normalise(&inner)));
        // The next round's data: a corner of the first, so its mean and std differ.
        let corner = data.narrow(0, 0, 400) * 0.5 + 0.3;
        vq.config.iterations = 0;
        vq.fit(&corner, &mut rng).unwrap();
        assert!(!vq.mean.allclose(&data.mean_dim(0, false, Kind::Float), 1e-2, 1e-2, false), "the statistics changed: {}", vq.mean);
        assert!(vq.centres().allclose(&centres, 1e-4, 1e-4, false), "{} vs {}", vq.centres(), centres);
        assert!(vq.enc.forward(&vq.normalise(&inner)).allclose(&encoded, 1e-4, 1e-4, false), "a state encodes elsewhere in the new units");
        // Without keep_units the same round moves the codes.
        let mut plain = VqVae::new(2, 6, VqVaeConfig { iterations: 300, ..Default::default() }, Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        plain.fit(&data, &mut ChaCha8Rng::seed_from_u64(4)).unwrap();
        let before = plain.centres();
        plain.config.iterations = 0;
        plain.fit(&corner, &mut rng).unwrap();
        assert!(!plain.centres().allclose(&before, 1e-2, 1e-2, false));
    }

    #[test]
    fn discovers_separated_clusters() {
        for seed in [5u64, 6, 7] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let centres = [[-0.8f32, -0.8], [0.8, -0.8], [-0.8, 0.8], [0.8, 0.8]];
            let pts: Vec<f32> = (0..2000)
                .flat_map(|i| {
                    let c = centres[i % 4];
                    [c[0] + rng.random_range(-0.1..0.1), c[1] + rng.random_range(-0.1..0.1)]
                })
                .collect();
            let data = Tensor::from_slice(&pts).reshape([2000, 2]);
            let mut vq = VqVae::new(2, 8, VqVaeConfig::default(), Device::Cpu, &mut rng).unwrap();
            let report = vq.fit(&data, &mut rng).unwrap();
            assert!(report.codes_used >= 4, "seed {seed}: {report:?}");
            let label: Vec<i64> = Vec::try_from(vq.classify(&data)).unwrap();
            let mut cluster_of_skill = [None; 8];
            for (i, &l) in label.iter().enumerate() {
                let c = i % 4;
                let seen = cluster_of_skill[l as usize].get_or_insert(c);
                assert_eq!(*seen, c, "seed {seed}: skill {l} straddles clusters {seen} and {c}");
            }
            for c in 0..4 {
                assert!(cluster_of_skill.contains(&Some(c)), "seed {seed}: cluster {c} has no skill");
            }
            let decoded: Vec<Vec<f32>> = Vec::try_from(vq.centres()).unwrap();
            for (k, d) in decoded.iter().enumerate().filter(|(k, _)| cluster_of_skill[*k].is_some()) {
                let near = centres.iter().map(|c| ((c[0] - d[0]).powi(2) + (c[1] - d[1]).powi(2)).sqrt()).fold(f32::INFINITY, f32::min);
                assert!(near < 0.3, "seed {seed}: decoded centre of skill {k} at {d:?} is between clusters");
            }
            let z = Tensor::from_slice(&label[..8]);
            let lq = vq.log_q(&data.narrow(0, 0, 8), &z);
            let best = vq.log_q_all(&data.narrow(0, 0, 8)).max_dim(-1, false).0;
            assert!(lq.allclose(&best, 1e-5, 1e-5, false));
        }
    }

    /// Four clusters in a plane of a 10-dimensional input, with a little
    /// noise off it: on its top 2 whitened principal axes the codes find the
    /// clusters, log q is a distance over 2 units, and the decoded centres,
    /// mapped back, sit at the clusters in the input's own units.
    #[test]
    fn principal_axes_keep_the_clusters() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let plane = [[0.6f32, -0.2, 0.5, 0.1, 0.3, -0.4, 0.2, 0.1, 0.0, 0.2], [0.1, 0.5, -0.3, 0.4, -0.2, 0.1, 0.5, -0.3, 0.3, 0.0]];
        let corners = [[-1.0f32, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]];
        let embed = |a: f32, b: f32| -> Vec<f32> { (0..10).map(|j| a * plane[0][j] + b * plane[1][j]).collect() };
        let pts: Vec<f32> = (0..2000)
            .flat_map(|i| {
                let c = corners[i % 4];
                let (a, b) = (c[0] + rng.random_range(-0.1..0.1), c[1] + rng.random_range(-0.1..0.1));
                embed(a, b).into_iter().map(|v| v + rng.random_range(-0.01..0.01)).collect::<Vec<_>>()
            })
            .collect();
        let data = Tensor::from_slice(&pts).reshape([2000, 10]);
        let config = VqVaeConfig { project: 2, ..Default::default() };
        let mut vq = VqVae::new(10, 8, config, Device::Cpu, &mut rng).unwrap();
        assert_eq!(vq.units(), 2);
        let report = vq.fit(&data, &mut rng).unwrap();
        assert!(report.codes_used >= 4, "{report:?}");
        // The projected data are white: variance 1 along each axis.
        let x = vq.normalise(&data);
        let var: Vec<f64> = Vec::try_from(x.var_dim(0, true, false).to_kind(Kind::Double)).unwrap();
        assert!(var.iter().all(|v| (v - 1.0).abs() < 0.05), "{var:?}");
        let label: Vec<i64> = Vec::try_from(vq.classify(&data)).unwrap();
        let mut cluster_of_skill = [None; 8];
        for (i, &l) in label.iter().enumerate() {
            let seen = cluster_of_skill[l as usize].get_or_insert(i % 4);
            assert_eq!(*seen, i % 4, "skill {l} straddles clusters");
        }
        let decoded: Vec<Vec<f32>> = Vec::try_from(vq.centres()).unwrap();
        for (k, d) in decoded.iter().enumerate().filter(|(k, _)| cluster_of_skill[*k].is_some()) {
            let c = corners[cluster_of_skill[k].unwrap()];
            let err = embed(c[0], c[1]).iter().zip(d).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
            assert!(err < 0.3, "decoded centre of skill {k} is {err} from its cluster");
        }
        // A wider projection than the input, and one with keep_units, are refused.
        assert!(VqVae::new(10, 8, VqVaeConfig { project: 11, ..Default::default() }, Device::Cpu, &mut rng).is_err());
        assert!(VqVaeConfig { project: 2, keep_units: true, ..Default::default() }.validate().is_err());
    }

    /// One unit holds four clusters and nine units only noise of a
    /// twentieth of its spread. The shared scale keeps that proportion (the
    /// units' mean square is 1, the clustered unit's share of it 8 in 9 parts),
    /// so the codes split the clusters, and the decoded centres map back to
    /// the input's units.
    #[test]
    fn a_shared_scale_keeps_the_units_relative_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let levels = [-3.0f32, -1.0, 1.0, 3.0];
        let pts: Vec<f32> = (0..2000)
            .flat_map(|i| {
                let mut row = vec![levels[i % 4] + rng.random_range(-0.1..0.1)];
                row.extend((0..9).map(|_| rng.random_range(-0.2..0.2f32)));
                row
            })
            .collect();
        let data = Tensor::from_slice(&pts).reshape([2000, 10]);
        let config = VqVaeConfig { scale: UnitScale::Shared, ..Default::default() };
        let mut vq = VqVae::new(10, 8, config, Device::Cpu, &mut rng).unwrap();
        let report = vq.fit(&data, &mut rng).unwrap();
        assert!(report.codes_used >= 4, "{report:?}");
        let var: Vec<f64> = Vec::try_from(vq.normalise(&data).var_dim(0, true, false).to_kind(Kind::Double)).unwrap();
        let mean_var = var.iter().sum::<f64>() / 10.0;
        assert!((mean_var - 1.0).abs() < 0.02, "mean unit variance {mean_var}");
        assert!(var[0] / (mean_var * 10.0) > 0.95, "the clustered unit's share of the variance: {var:?}");
        let label: Vec<i64> = Vec::try_from(vq.classify(&data)).unwrap();
        let mut cluster_of_skill = [None; 8];
        for (i, &l) in label.iter().enumerate() {
            let seen = cluster_of_skill[l as usize].get_or_insert(i % 4);
            assert_eq!(*seen, i % 4, "skill {l} straddles clusters");
        }
        for c in 0..4 {
            assert!(cluster_of_skill.contains(&Some(c)), "cluster {c} has no skill");
        }
        let decoded: Vec<Vec<f32>> = Vec::try_from(vq.centres()).unwrap();
        for (k, d) in decoded.iter().enumerate().filter(|(k, _)| cluster_of_skill[*k].is_some()) {
            let level = levels[cluster_of_skill[k].unwrap()];
            assert!((d[0] - level).abs() < 0.3, "decoded centre of skill {k} at {} for the cluster at {level}", d[0]);
        }
        assert!(VqVaeConfig { scale: UnitScale::Shared, keep_units: true, ..Default::default() }.validate().is_err());
    }

    /// The reward forms: per unit is log q over the units; the posterior is
    /// log q(z|x) + log K, a distribution over z (its exp / K sums to 1).
    #[test]
    fn the_reward_forms_of_q() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let pts: Vec<f32> = (0..500).flat_map(|_| [rng.random_range(-1.0..1.0f32), rng.random_range(-1.0..1.0f32), rng.random_range(-1.0..1.0f32)]).collect();
        let data = Tensor::from_slice(&pts).reshape([500, 3]);
        let mut vq = VqVae::new(3, 5, VqVaeConfig { iterations: 200, ..Default::default() }, Device::Cpu, &mut rng).unwrap();
        vq.fit(&data, &mut rng).unwrap();
        let x = data.narrow(0, 0, 20);
        let z = Tensor::from_slice(&(0..20).map(|i| i % 5).collect::<Vec<i64>>());
        let log_q = vq.log_q(&x, &z);
        assert!(vq.reward(&x, &z).equal(&log_q));
        vq.config.reward = QReward::LogQPerUnit;
        assert!(vq.reward(&x, &z).allclose(&(&log_q / 3.0), 1e-6, 1e-6, false));
        vq.config.reward = QReward::LogPosterior;
        let total = Tensor::zeros([20], (Kind::Float, Device::Cpu));
        let total = (0..5).fold(total, |t, k| t + (vq.reward(&x, &Tensor::full([20], k, (Kind::Int64, Device::Cpu))) - 5f64.ln()).exp());
        assert!(total.allclose(&Tensor::ones([20], (Kind::Float, Device::Cpu)), 1e-5, 1e-5, false), "{total}");
        let all = vq.log_q_all(&x);
        let by_hand = all.gather(1, &z.unsqueeze(1), false).squeeze_dim(1) - all.logsumexp([1], false) + 5f64.ln();
        assert!(vq.reward(&x, &z).allclose(&by_hand, 1e-6, 1e-6, false));
    }
}
