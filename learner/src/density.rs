//! The SMM density model rho(s | z): a conditional VAE whose negative ELBO
//! stands in for -log rho (SMM, Lee et al. 2019).
//!
//! ```text
//! x      = norm(s)                     running mean / std of every state it was stepped on
//! mu, lv = enc([x, onehot z])          150 -> 150 -> 2 x 128
//! h      = mu + exp(lv / 2) * eps       eps ~ N(0, I)
//! -log rho(s|z) ~ NELBO = || x - dec([h, onehot z]) ||^2 + KL(N(mu, e^lv) || N(0, I))
//! ```
//!
//! It is stepped (one Adam step) on each exploration batch before that
//! batch's reward is computed, as the reference does. The step's gradients
//! are written by hand (like SAC's; checked against autograd in the tests):
//!
//! ```text
//! L        = mean_rows NELBO,  d = x_hat - x,  sd = exp(lv / 2),  B rows
//! dL/dx_hat = 2 d / B                                   -> decoder backward -> dL/dh
//! dL/dmu    = dL/dh + mu / B
//! dL/dlv    = dL/dh * eps * sd / 2 + (e^lv - 1) / (2 B)  (0 where lv is clamped)
//! ```

use cdp_shared::schema::{DensityConfig};
use std::collections::HashMap;

use anyhow::Result;
use rand::Rng;

use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::{load_trained, save_trained};
use crate::nn::{gaussian, Activation, Mlp, Need};

pub struct Density {
    codes: i64,
    latent: i64,
    vs: VarStore,
    enc: Mlp,
    dec: Mlp,
    opt: Adam,
    /// Running statistics of the states seen (count, mean, M2), for normalisation.
    count: Tensor,
    mean: Tensor,
    m2: Tensor,
}

impl Density {
    pub fn new(obs_dim: i64, codes: i64, config: &DensityConfig, device: Device, rng: &mut impl Rng) -> Self {
        let vs = VarStore::new(device);
        let enc_dims = [&[obs_dim + codes][..], &config.hidden, &[2 * config.latent]].concat();
        let dec_dims = [&[config.latent + codes][..], &config.hidden, &[obs_dim]].concat();
        let enc = Mlp::new(&(vs.root() / "enc"), &enc_dims, Activation::Relu, Activation::Identity, rng);
        let dec = Mlp::new(&(vs.root() / "dec"), &dec_dims, Activation::Relu, Activation::Identity, rng);
        let count = vs.root().zeros_no_train("count", &[1]);
        let mean = vs.root().zeros_no_train("mean", &[obs_dim]);
        let m2 = vs.root().zeros_no_train("m2", &[obs_dim]);
        let opt = Adam::new(&vs, config.lr);
        Self { codes, latent: config.latent, vs, enc, dec, opt, count, mean, m2 }
    }

    /// Merge a batch into the running mean and variance (Chan et al.'s parallel update).
    fn observe(&mut self, s: &Tensor) {
        tch::no_grad(|| {
            let nb = s.size()[0] as f64;
            let bm = s.mean_dim(0, false, Kind::Float);
            let bm2 = (s - &bm).square().sum_dim_intlist(0, false, Kind::Float);
            let na = self.count.double_value(&[0]);
            let n = na + nb;
            let delta = &bm - &self.mean;
            let new_mean = &self.mean + &delta * (nb / n);
            let new_m2 = &self.m2 + bm2 + delta.square() * (na * nb / n);
            self.mean.copy_(&new_mean);
            self.m2.copy_(&new_m2);
            let _ = self.count.fill_(n);
        })
    }

    fn normalise(&self, s: &Tensor) -> Tensor {
        let n = self.count.double_value(&[0]).max(1.0);
        let std = (&self.m2 / n).sqrt() + 1e-3;
        ((s - &self.mean) / std).clamp(-10.0, 10.0)
    }

    /// The negative ELBO per row `[N]` for states `[N, d]` and skills `[N]` (int64).
    fn nelbo(&self, s: &Tensor, z: &Tensor, noise: &Tensor) -> Tensor {
        let x = self.normalise(s);
        let onehot = z.one_hot(self.codes).to_kind(Kind::Float);
        let out = self.enc.forward(&Tensor::cat(&[&x, &onehot], -1));
        let parts = out.split(self.latent, -1);
        let (mu, logvar) = (&parts[0], parts[1].clamp(-10.0, 10.0));
        let h = mu + (&logvar * 0.5).exp() * noise;
        let recon = (self.dec.forward(&Tensor::cat(&[&h, &onehot], -1)) - &x).square().sum_dim_intlist(-1, false, Kind::Float);
        let kl = ((&logvar.exp() + mu.square() - 1.0 - &logvar) * 0.5).sum_dim_intlist(-1, false, Kind::Float);
        recon + kl
    }

    /// One Adam step on the batch (after folding it into the normalisation);
    /// returns the batch's mean negative ELBO before the step.
    pub fn step(&mut self, s: &Tensor, z: &Tensor, rng: &mut impl Rng) -> f64 {
        self.observe(s);
        let noise = gaussian(rng, &[s.size()[0], self.latent], s.device());
        let (loss, grads) = tch::no_grad(|| self.loss_and_grads(s, z, &noise));
        self.opt.step_with(&grads);
        loss
    }

    /// The batch's mean NELBO and its gradients in the VarStore's order
    /// (encoder w0, b0, .., then decoder), by hand: the module's formulas.
    fn loss_and_grads(&self, s: &Tensor, z: &Tensor, noise: &Tensor) -> (f64, Vec<Tensor>) {
        let (b, l) = (s.size()[0] as f64, self.latent);
        let x = self.normalise(s);
        let onehot = z.one_hot(self.codes).to_kind(Kind::Float);
        let enc = self.enc.forward_taped(&Tensor::cat(&[&x, &onehot], -1));
        let (mu, raw) = (enc.output().narrow(-1, 0, l), enc.output().narrow(-1, l, l));
        let logvar = raw.clamp(-10.0, 10.0);
        let sd = (&logvar * 0.5).exp();
        let h = &mu + &sd * noise;
        let dec = self.dec.forward_taped(&Tensor::cat(&[&h, &onehot], -1));
        let d = dec.output() - &x;
        let var = sd.square();
        let kl = (&var + mu.square() - 1.0 - &logvar).sum(Kind::Float) * 0.5;
        let loss = (d.square().sum(Kind::Float) + kl).double_value(&[]) / b;
        let mut dec_grads = self.dec.backward(&dec, &(d * (2.0 / b)), Need::ParamsAndInput);
        let dh = dec_grads.remove(0).narrow(-1, 0, l);
        let d_mu = &dh + &mu * (1.0 / b);
        let inside = raw.ge(-10.0).logical_and(&raw.le(10.0)).to_kind(Kind::Float);
        let d_lv = (&dh * noise * &sd * 0.5 + (var - 1.0) * (0.5 / b)) * inside;
        let mut grads = self.enc.backward(&enc, &Tensor::cat(&[d_mu, d_lv], -1), Need::Params);
        grads.extend(dec_grads);
        (loss, grads)
    }

    /// -log rho(s | z) ~ NELBO, `[N]`, no gradients (one posterior sample).
    pub fn neg_log_density(&self, s: &Tensor, z: &Tensor, rng: &mut impl Rng) -> Tensor {
        let noise = gaussian(rng, &[s.size()[0], self.latent], s.device());
        tch::no_grad(|| self.nelbo(s, z, &noise))
    }

    /// Networks, Adam and the running statistics (non-trainable variables).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        save_trained(prefix, &self.vs, &self.opt)
    }

    pub fn load_state(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> Result<()> {
        load_trained(prefix, &self.vs, &mut self.opt, saved)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn running_statistics_match_the_whole_data() {
        let mut d = Density::new(2, 2, &DensityConfig::default(), Device::Cpu, &mut ChaCha8Rng::seed_from_u64(0));
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
        let b = Tensor::from_slice(&[5.0f32, 6.0, 7.0, 8.0, 9.0, 10.0]).reshape([3, 2]);
        d.observe(&a);
        d.observe(&b);
        // Column 0: 1, 3, 5, 7, 9: mean 5, sum of squared deviations 40.
        let mean: Vec<f32> = Vec::try_from(&d.mean).unwrap();
        let m2: Vec<f32> = Vec::try_from(&d.m2).unwrap();
        assert_eq!(mean, vec![5.0, 6.0]);
        assert!((m2[0] - 40.0).abs() < 1e-4 && (m2[1] - 40.0).abs() < 1e-4, "{m2:?}");
    }

    /// The hand-written step gradients equal autograd's on the NELBO as
    /// written in `nelbo`, parameter by parameter in the VarStore's order,
    /// with some log-variances pushed past the clamp.
    #[test]
    fn hand_written_gradients_match_autograd() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut d = Density::new(3, 4, &DensityConfig { hidden: vec![20, 16], latent: 6, lr: 1e-3 }, Device::Cpu, &mut rng);
        let s = Tensor::randn([32, 3], (Kind::Float, Device::Cpu));
        let z = Tensor::randint(4, [32], (Kind::Int64, Device::Cpu));
        d.observe(&s);
        // Half the log-variance units start at 12, past the clamp at 10.
        tch::no_grad(|| {
            let last_bias = d.enc.params().pop().unwrap();
            let _ = last_bias.narrow(0, 6, 3).fill_(12.0);
        });
        let noise = gaussian(&mut rng, &[32, 6], Device::Cpu);
        let (loss, ours) = tch::no_grad(|| d.loss_and_grads(&s, &z, &noise));
        let params = d.vs.trainable_variables();
        let auto_loss = d.nelbo(&s, &z, &noise).mean(Kind::Float);
        let theirs = Tensor::run_backward(&[&auto_loss], &params, false, false);
        assert!((loss - auto_loss.double_value(&[])).abs() < 1e-5 * loss.abs().max(1.0), "loss {loss} vs {}", auto_loss.double_value(&[]));
        assert_eq!(ours.len(), theirs.len());
        for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            assert_eq!(a.size(), b.size(), "parameter {i}: the VarStore's order");
            assert!(a.allclose(b, 1e-4, 1e-6, false), "parameter {i}: max diff {}", (a - b).abs().max().double_value(&[]));
        }
        let clamped = theirs[theirs.len() / 2 - 1].narrow(0, 6, 3);
        assert_eq!(clamped.abs().sum(Kind::Float).double_value(&[]), 0.0, "a clamped unit got a gradient");
    }

    /// Trained on skill 0 near (0, 0), the density is higher there than far away.
    #[test]
    fn visited_states_have_higher_density() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut d = Density::new(2, 2, &DensityConfig { lr: 1e-3, ..Default::default() }, Device::Cpu, &mut rng);
        let z = Tensor::zeros([256], (Kind::Int64, Device::Cpu));
        for _ in 0..300 {
            let s: Vec<f32> = (0..512).map(|_| rng.random_range(-0.2..0.2)).collect();
            d.step(&Tensor::from_slice(&s).reshape([256, 2]), &z, &mut rng);
        }
        let near = d.neg_log_density(&Tensor::zeros([64, 2], (Kind::Float, Device::Cpu)), &z.narrow(0, 0, 64), &mut rng);
        let far = d.neg_log_density(&Tensor::full([64, 2], 0.9, (Kind::Float, Device::Cpu)), &z.narrow(0, 0, 64), &mut rng);
        let (near, far) = (near.mean(Kind::Float).double_value(&[]), far.mean(Kind::Float).double_value(&[]));
        assert!(near + 5.0 < far, "-log rho near {near}, far {far}");
    }
}
