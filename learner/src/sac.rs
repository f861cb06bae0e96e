//! Soft Actor-Critic (Haarnoja et al. 2018) for skill policies pi(a | s, z).
//!
//! The input of every network is `x = s ++ onehot(z)` (the caller builds it).
//! Twin Q networks with Polyak-averaged targets, a tanh-squashed Gaussian
//! actor and a learnable temperature alpha, as SPEC 1.1:
//!
//! ```text
//! u ~ N(mu(x), sigma(x)),  a = tanh(u)                   log sigma in [log_std_min, log_std_max]
//! log pi(a|x) = log N(u) - sum log(1 - tanh(u)^2)
//! y = r + gamma * (min_k Q'_k(x', a') - alpha log pi(a'|x')),  a' ~ pi(.|x')   (no terminal states)
//! L_Q  = sum_k mean (Q_k(x, a) - y)^2
//! L_pi = mean (alpha log pi(a~|x) - min_k Q_k(x, a~))
//! L_alpha = -mean log_alpha * (log pi(a~|x) + target_entropy)
//! Q'_k <- (1 - tau) Q'_k + tau Q_k
//! ```
//!
//! Episodes end only by time limits, so the target bootstraps through every
//! step (SPEC 2.1). Gaussian noise comes from the caller's generator.

use std::collections::HashMap;

use anyhow::Result;
use rand::Rng;
use cdp_shared::wire::PolicyShape;
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::{load_vars, save_vars};
use crate::nn::{gaussian, Activation, EnsembleMlp, Mlp};

/// SAC settings (one `[sac]`-style table; two of them in a run: exploration and skills).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacConfig {
    /// Hidden layer sizes of the actor and of each Q network.
    pub hidden: Vec<i64>,
    /// Adam learning rate of actor, critics and temperature.
    pub lr: f64,
    /// Discount factor.
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    /// Initial temperature alpha.
    pub alpha_init: f64,
    /// Learn alpha towards the target entropy -dim(A) (else keep alpha_init).
    pub learn_alpha: bool,
    /// Bounds of the actor's log standard deviation.
    pub log_std_min: f64,
    pub log_std_max: f64,
}

impl SacConfig {
    /// The skill-learning SAC of SPEC 1.1.
    pub fn skills() -> Self {
        Self {
            hidden: vec![300, 300],
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            alpha_init: 1.0,
            learn_alpha: true,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }

    /// The exploration (SMM) SAC of SPEC 1.1.
    pub fn exploration() -> Self {
        Self { lr: 3e-3, tau: 0.01, alpha_init: 0.2, ..Self::skills() }
    }

    /// Reject settings SAC cannot train with, naming the field under `table`.
    pub fn validate(&self, table: &str) -> Result<(), String> {
        let fail = |m: String| Err(format!("{table}.{m}"));
        if self.hidden.is_empty() || self.hidden.iter().any(|&h| h < 1) {
            return fail(format!("hidden {:?} must list at least one positive layer size", self.hidden));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return fail(format!("lr {} must be positive", self.lr));
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return fail(format!("gamma {} must lie in [0, 1)", self.gamma));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return fail(format!("tau {} must lie in (0, 1]", self.tau));
        }
        if !(self.alpha_init > 0.0 && self.alpha_init.is_finite()) {
            return fail(format!("alpha_init {} must be positive", self.alpha_init));
        }
        if !(self.log_std_min < self.log_std_max) {
            return fail(format!("log_std_min {} must be below log_std_max {}", self.log_std_min, self.log_std_max));
        }
        Ok(())
    }
}

/// One minibatch; `x` = s ++ onehot(z), rewards already computed for it.
pub struct SacBatch {
    pub x: Tensor,
    pub action: Tensor,
    /// `[B]`.
    pub reward: Tensor,
    pub next_x: Tensor,
}

impl SacBatch {
    /// A batch of `b` random inputs and actions (benchmarks and tests).
    pub fn random(b: i64, in_dim: i64, act: i64) -> Self {
        let opts = (Kind::Float, Device::Cpu);
        Self {
            x: Tensor::randn([b, in_dim], opts),
            action: Tensor::rand([b, act], opts) * 2.0 - 1.0,
            reward: Tensor::randn([b], opts),
            next_x: Tensor::randn([b, in_dim], opts),
        }
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SacStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    /// Mean of -log pi(a|x) over the batch.
    pub entropy: f64,
}

/// The TD target `r + gamma * (min(q1, q2) - alpha * logp)`, every tensor `[B]`.
pub fn td_target(reward: &Tensor, next_q1: &Tensor, next_q2: &Tensor, next_logp: &Tensor, alpha: f64, gamma: f64) -> Tensor {
    reward + (next_q1.minimum(next_q2) - next_logp * alpha) * gamma
}

/// `log(1 - tanh(u)^2)` computed stably: `2 (log 2 - u - softplus(-2u))`.
fn log1m_tanh_sq(u: &Tensor) -> Tensor {
    (-u - (u * -2.0).softplus() + std::f64::consts::LN_2) * 2.0
}

pub struct Sac {
    config: SacConfig,
    act_dim: i64,
    target_entropy: f64,
    actor_vs: VarStore,
    critic_vs: VarStore,
    target_vs: VarStore,
    alpha_vs: VarStore,
    actor: Mlp,
    /// The twin critics Q_1, Q_2, evaluated together.
    q: EnsembleMlp,
    q_target: EnsembleMlp,
    log_alpha: Tensor,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    /// (target variable, critic variable), matched by name once.
    target_pairs: Vec<(Tensor, Tensor)>,
    updates: u64,
}

impl Sac {
    /// Fresh networks for inputs of `in_dim` (= obs_dim + K) and `act_dim` actions.
    pub fn new(in_dim: i64, act_dim: i64, config: SacConfig, device: Device, rng: &mut impl Rng) -> Self {
        let (actor_vs, critic_vs, mut target_vs, alpha_vs) =
            (VarStore::new(device), VarStore::new(device), VarStore::new(device), VarStore::new(device));
        let dims = |i: i64, o: i64| [&[i][..], &config.hidden, &[o]].concat();
        let actor = Mlp::new(&(actor_vs.root() / "pi"), &dims(in_dim, 2 * act_dim), Activation::Relu, Activation::Identity, rng);
        let q_dims = dims(in_dim + act_dim, 1);
        let q = EnsembleMlp::new(&(critic_vs.root() / "q"), 2, &q_dims, Activation::Relu, Activation::Identity, rng);
        let q_target = EnsembleMlp::new(&(target_vs.root() / "q"), 2, &q_dims, Activation::Relu, Activation::Identity, rng);
        target_vs.copy(&critic_vs).expect("target and critic have the same variables");
        target_vs.freeze();
        let log_alpha = alpha_vs.root().var_copy("log_alpha", &Tensor::from(config.alpha_init.ln() as f32));
        let actor_opt = Adam::new(&actor_vs, config.lr);
        let critic_opt = Adam::new(&critic_vs, config.lr);
        let alpha_opt = Adam::new(&alpha_vs, config.lr);
        let critic_vars = critic_vs.variables();
        let mut target_pairs: Vec<(String, Tensor, Tensor)> =
            target_vs.variables().into_iter().map(|(n, t)| (n.clone(), t, critic_vars[&n].shallow_clone())).collect();
        target_pairs.sort_by(|a, b| a.0.cmp(&b.0));
        let target_pairs = target_pairs.into_iter().map(|(_, t, s)| (t, s)).collect();
        Self {
            target_pairs,
            target_entropy: -(act_dim as f64),
            act_dim,
            config,
            actor_vs,
            critic_vs,
            target_vs,
            alpha_vs,
            actor,
            q,
            q_target,
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            updates: 0,
        }
    }

    pub fn config(&self) -> &SacConfig {
        &self.config
    }

    pub fn device(&self) -> Device {
        self.actor_vs.device()
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[])
    }

    /// Mean and log standard deviation of u given x.
    fn gaussian_params(&self, x: &Tensor) -> (Tensor, Tensor) {
        let out = self.actor.forward(x);
        cdp_shared::policy::mean_and_log_std(&out, self.act_dim, self.config.log_std_min, self.config.log_std_max)
    }

    /// A reparameterised sample `a = tanh(mu + sigma * noise)` and its log-probability `[B]`.
    fn sample(&self, x: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.gaussian_params(x);
        let u = &mean + log_std.exp() * noise;
        let log_normal = (noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
            .sum_dim_intlist(-1, false, Kind::Float);
        let logp = log_normal - log1m_tanh_sq(&u).sum_dim_intlist(-1, false, Kind::Float);
        (u.tanh(), logp)
    }

    /// Actions for a batch of inputs, without gradients: `tanh(mu)` when
    /// `rng` is None (deterministic evaluation), a sample otherwise.
    pub fn act(&self, x: &Tensor, rng: Option<&mut dyn rand::RngCore>) -> Tensor {
        tch::no_grad(|| match rng {
            None => self.gaussian_params(x).0.tanh(),
            Some(rng) => {
                let noise = gaussian(&mut RngRef(rng), &[x.size()[0], self.act_dim], x.device());
                self.sample(x, &noise).0
            }
        })
    }

    /// Q_1(x, a) and Q_2(x, a), each `[B]`.
    fn q_min(nets: &EnsembleMlp, x: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let q = nets.forward_shared(&Tensor::cat(&[x, a], -1)).squeeze_dim(-1);
        (q.get(0), q.get(1))
    }

    /// One SAC update on `batch` (critics, then actor and alpha, then targets).
    pub fn update(&mut self, batch: &SacBatch, rng: &mut impl Rng) -> SacStats {
        let b = batch.x.size()[0];
        let device = self.device();
        let alpha = self.alpha();
        let target = tch::no_grad(|| {
            let noise = gaussian(rng, &[b, self.act_dim], device);
            let (next_a, next_logp) = self.sample(&batch.next_x, &noise);
            let (q1, q2) = Self::q_min(&self.q_target, &batch.next_x, &next_a);
            td_target(&batch.reward, &q1, &q2, &next_logp, alpha, self.config.gamma)
        });
        let (q1, q2) = Self::q_min(&self.q, &batch.x, &batch.action);
        let critic_loss = (&q1 - &target).square().mean(Kind::Float) + (&q2 - &target).square().mean(Kind::Float);
        self.critic_opt.minimise(&critic_loss);

        let noise = gaussian(rng, &[b, self.act_dim], device);
        let (a, logp) = self.sample(&batch.x, &noise);
        let (pq1, pq2) = Self::q_min(&self.q, &batch.x, &a);
        let actor_loss = (&logp * alpha - pq1.minimum(&pq2)).mean(Kind::Float);
        self.actor_opt.minimise(&actor_loss);
        if self.config.learn_alpha {
            let alpha_loss = -(&self.log_alpha * (logp.detach() + self.target_entropy)).mean(Kind::Float);
            self.alpha_opt.minimise(&alpha_loss);
        }
        tch::no_grad(|| {
            for (t, s) in self.target_pairs.iter_mut() {
                let _ = t.lerp_(s, self.config.tau);
            }
        });
        self.updates += 1;
        SacStats {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha,
            q_mean: q1.mean(Kind::Float).double_value(&[]),
            entropy: -logp.mean(Kind::Float).double_value(&[]),
        }
    }

    /// The actor's shape and flat weights, as actors rebuild it
    /// (`cdp_shared::policy::Policy::from_flat`).
    pub fn actor_weights(&self) -> (PolicyShape, Vec<f32>) {
        let shape = PolicyShape {
            dims: self.actor.dims().iter().map(|&d| d as usize).collect(),
            act_dim: self.act_dim as usize,
            log_std_min: self.config.log_std_min as f32,
            log_std_max: self.config.log_std_max as f32,
        };
        (shape, self.actor.flat_weights())
    }

    /// The actor's weights alone: what actors need to act (`pi.l0.weight`, ...).
    pub fn actor_vars(&self) -> &VarStore {
        &self.actor_vs
    }

    /// Every network, optimiser and counter, as named tensors.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, vs) in [("actor", &self.actor_vs), ("critic", &self.critic_vs), ("target", &self.target_vs), ("alpha", &self.alpha_vs)] {
            out.extend(save_vars(&format!("{prefix}.{name}"), vs));
        }
        out.extend(self.actor_opt.state(&format!("{prefix}.actor_opt")));
        out.extend(self.critic_opt.state(&format!("{prefix}.critic_opt")));
        out.extend(self.alpha_opt.state(&format!("{prefix}.alpha_opt")));
        out.push((format!("{prefix}.updates"), Tensor::from(self.updates as i64)));
        out
    }

    pub fn load_state(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> Result<()> {
        for (name, vs) in [("actor", &self.actor_vs), ("critic", &self.critic_vs), ("target", &self.target_vs), ("alpha", &self.alpha_vs)] {
            load_vars(&format!("{prefix}.{name}"), vs, saved)?;
        }
        self.actor_opt.load_state(&format!("{prefix}.actor_opt"), saved)?;
        self.critic_opt.load_state(&format!("{prefix}.critic_opt"), saved)?;
        self.alpha_opt.load_state(&format!("{prefix}.alpha_opt"), saved)?;
        self.updates = crate::checkpoint::get(saved, &format!("{prefix}.updates"))?.int64_value(&[]) as u64;
        Ok(())
    }
}

/// Lets a `&mut dyn RngCore` be used where `impl Rng` is expected.
struct RngRef<'a>(&'a mut dyn rand::RngCore);

impl rand::RngCore for RngRef<'_> {
    fn next_u32(&mut self) -> u32 {
        self.0.next_u32()
    }
    fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn fill_bytes(&mut self, dst: &mut [u8]) {
        self.0.fill_bytes(dst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn td_target_matches_hand_computation() {
        let r = Tensor::from_slice(&[1.0f32, -0.5]);
        let q1 = Tensor::from_slice(&[10.0f32, 2.0]);
        let q2 = Tensor::from_slice(&[8.0f32, 3.0]);
        let logp = Tensor::from_slice(&[-1.0f32, 0.5]);
        // y0 = 1 + 0.9 * (min(10, 8) - 0.2 * -1) = 1 + 0.9 * 8.2 = 8.38
        // y1 = -0.5 + 0.9 * (min(2, 3) - 0.2 * 0.5) = -0.5 + 0.9 * 1.9 = 1.21
        let y: Vec<f32> = Vec::try_from(&td_target(&r, &q1, &q2, &logp, 0.2, 0.9)).unwrap();
        assert!((y[0] - 8.38).abs() < 1e-5 && (y[1] - 1.21).abs() < 1e-5, "{y:?}");
    }

    #[test]
    fn tanh_gaussian_log_prob_matches_change_of_variables() {
        let u = Tensor::from_slice(&[-3.0f32, -0.5, 0.0, 0.7, 4.0]);
        let direct = (u.tanh().square() * -1.0 + 1.0).log();
        assert!(log1m_tanh_sq(&u).allclose(&direct, 1e-4, 1e-4, false));
    }

    /// On a one-step bandit with reward -(a - 0.5)^2 (gamma 0) and random actions in
    /// the batches, the critics learn the reward and the deterministic action moves to 0.5.
    #[test]
    fn learns_a_bandit() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let cfg = SacConfig { hidden: vec![32, 32], gamma: 0.0, lr: 3e-3, alpha_init: 0.01, learn_alpha: false, ..SacConfig::skills() };
        let mut sac = Sac::new(1, 1, cfg, Device::Cpu, &mut rng);
        let x = Tensor::ones([64, 1], (Kind::Float, Device::Cpu));
        for _ in 0..600 {
            // Off-policy data: uniformly random actions, as a replay buffer would hold early on.
            let a = crate::nn::uniform(&mut rng, &[64, 1], 1.0, Device::Cpu);
            let reward = -(&a - 0.5).square().squeeze_dim(-1);
            sac.update(&SacBatch { x: x.shallow_clone(), action: a, reward, next_x: x.shallow_clone() }, &mut rng);
        }
        let a = sac.act(&x.narrow(0, 0, 1), None).double_value(&[0, 0]);
        assert!((a - 0.5).abs() < 0.1, "deterministic action {a}, expected about 0.5");
    }
}
