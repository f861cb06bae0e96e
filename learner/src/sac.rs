//! Soft Actor-Critic (Haarnoja et al. 2018) for skill policies pi(a | s, z).
//!
//! The input of every network is `x = s ++ onehot(z)` (the caller builds it).
//! Twin Q networks with Polyak-averaged targets, a tanh-squashed Gaussian
//! actor and a learnable temperature alpha:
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
//! step. Gaussian noise comes from the caller's generator.
//!
//! The gradients of L_Q, L_pi and L_alpha are written out by hand (the chain
//! rule beside each line of `critic_grads` and `actor_grads`, the MLPs'
//! backward passes in `nn`), not taken from autograd: on the CPU autograd's
//! bookkeeping was a large part of the update (README, SAC benchmark). A unit
//! test checks them against autograd's gradients of the same losses.

use cdp_shared::schema::{SacConfig};
use std::collections::HashMap;

use anyhow::Result;
use rand::Rng;
use cdp_shared::wire::PolicyShape;
pub use cdp_shared::schema::report::SacStats;
use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::{load_vars, save_vars};
use crate::nn::{gaussian, Activation, EnsembleMlp, Mlp, Need, Tape};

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
        // Over the parameters in the order their hand-written gradients come (the VarStores' order).
        let actor_opt = Adam::over(actor.params(), config.lr);
        let critic_opt = Adam::over(q.params(), config.lr);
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

    /// Mean and log standard deviation of u from the actor's output.
    fn gaussian_params(&self, out: &Tensor) -> (Tensor, Tensor) {
        cdp_shared::policy::mean_and_log_std(out, self.act_dim, self.config.log_std_min, self.config.log_std_max)
    }

    /// A reparameterised sample `a = tanh(mu + sigma * noise)` with its
    /// log-probability, and what the actor's backward pass needs.
    fn sample(&self, x: &Tensor, noise: &Tensor) -> Sample {
        let tape = self.actor.forward_taped(x);
        let (mean, log_std) = self.gaussian_params(tape.output());
        let std_noise = log_std.exp() * noise;
        let u = mean + &std_noise;
        let log_normal = (noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
            .sum_dim_intlist(-1, false, Kind::Float);
        let logp = log_normal - log1m_tanh_sq(&u).sum_dim_intlist(-1, false, Kind::Float);
        Sample { a: u.tanh(), logp, log_std, std_noise, tape }
    }

    /// Actions for a batch of inputs, without gradients: `tanh(mu)` when
    /// `rng` is None (deterministic evaluation), a sample otherwise.
    pub fn act(&self, x: &Tensor, rng: Option<&mut dyn rand::RngCore>) -> Tensor {
        tch::no_grad(|| match rng {
            None => self.gaussian_params(&self.actor.forward(x)).0.tanh(),
            Some(rng) => {
                let noise = gaussian(rng, &[x.size()[0], self.act_dim], x.device());
                self.sample(x, &noise).a
            }
        })
    }

    /// Both critics on (x, a): the pass `[2, B, 1]`, kept for a backward pass.
    fn critics(nets: &EnsembleMlp, x: &Tensor, a: &Tensor) -> Tape {
        nets.forward_shared_taped(&Tensor::cat(&[x, a], -1))
    }

    /// One SAC update on `batch` (critics, then actor and alpha, then targets).
    /// Every gradient is written out by hand (no autograd), each step below
    /// beside the formula of the module header it differentiates;
    /// `tests::hand_written_gradients_match_autograd` checks them.
    pub fn update(&mut self, batch: &SacBatch, rng: &mut impl Rng) -> SacStats {
        let b = batch.x.size()[0];
        let device = self.device();
        let alpha = self.alpha();
        // Noise for a' at x' (rows 0..B), then for a~ at x (rows B..2B).
        let noise = gaussian(rng, &[2 * b, self.act_dim], device);
        tch::no_grad(|| {
            // The critics' step leaves the actor as it is, so both samples come
            // from one pass over both inputs.
            let both = self.sample(&Tensor::cat(&[&batch.next_x, &batch.x], 0), &noise);
            let y = self.td_target(batch, &both.rows(0, b), alpha);
            let (critic, q) = self.critic_grads(batch, &y);
            self.critic_opt.step_with(&critic.grads);
            let (actor, logp) = self.actor_grads(&batch.x, both.rows(b, b), alpha);
            self.actor_opt.step_with(&actor.grads);
            if self.config.learn_alpha {
                // L_alpha = -mean log_alpha * (log pi + target_entropy): dL/dlog_alpha = -mean(log pi + target_entropy).
                let g = -(&logp + self.target_entropy).mean(Kind::Float);
                self.alpha_opt.step_with(&[g.reshape(self.log_alpha.size())]);
            }
            for (t, s) in self.target_pairs.iter_mut() {
                let _ = t.lerp_(s, self.config.tau); // Q'_k <- (1 - tau) Q'_k + tau Q_k
            }
            self.updates += 1;
            SacStats {
                critic_loss: critic.loss.double_value(&[]),
                actor_loss: actor.loss.double_value(&[]),
                alpha,
                q_mean: q.get(0).mean(Kind::Float).double_value(&[]),
                entropy: -logp.mean(Kind::Float).double_value(&[]),
            }
        })
    }

    /// y = r + gamma * (min_k Q'_k(x', a') - alpha log pi(a'|x')), a' ~ pi(.|x'), `[B]`.
    fn td_target(&self, batch: &SacBatch, next: &Sample, alpha: f64) -> Tensor {
        let q = Self::critics(&self.q_target, &batch.next_x, &next.a).output().squeeze_dim(-1);
        td_target(&batch.reward, &q.get(0), &q.get(1), &next.logp, alpha, self.config.gamma)
    }

    /// L_Q = sum_k mean (Q_k(x, a) - y)^2 and its gradient for the critics' parameters.
    /// Also returns Q_1, Q_2 `[2, B]`.
    fn critic_grads(&self, batch: &SacBatch, y: &Tensor) -> (Step, Tensor) {
        let b = batch.x.size()[0];
        let tape = Self::critics(&self.q, &batch.x, &batch.action);
        let err = tape.output() - y.reshape([1, b, 1]);
        let loss = err.square().sum(Kind::Float) / b as f64;
        let d_q = err * (2.0 / b as f64); // dL_Q/dQ_k = 2 (Q_k - y) / B
        let grads = self.q.backward(&tape, &d_q, Need::Params);
        (Step { grads, loss }, tape.output().squeeze_dim(-1))
    }

    /// L_pi = mean (alpha log pi(a~|x) - min_k Q_k(x, a~)), a~ = tanh(u),
    /// u = mu + sigma * noise, and its gradient for the actor's parameters,
    /// back through the critics to a~ and through the sample to mu and log sigma.
    /// Also returns log pi(a~|x) `[B]`.
    fn actor_grads(&self, x: &Tensor, s: Sample, alpha: f64) -> (Step, Tensor) {
        let b = x.size()[0] as f64;
        let tape = Self::critics(&self.q, x, &s.a);
        let q = tape.output().squeeze_dim(-1);
        let (q1, q2) = (q.get(0), q.get(1));
        let loss = (&s.logp * alpha - q1.minimum(&q2)).mean(Kind::Float);
        // dL/dQ_k = -1/B for the smaller critic of each sample, 0 for the other.
        let first = q1.le_tensor(&q2).to_kind(Kind::Float);
        let d_q = Tensor::stack(&[&first, &(1.0 - &first)], 0).unsqueeze(-1) * (-1.0 / b);
        let d_in = self.q.backward(&tape, &d_q, Need::Input).remove(0).sum_dim_intlist(0, false, Kind::Float);
        let d_a = d_in.narrow(-1, x.size()[1], self.act_dim);
        // With g = dL/dlog pi = alpha / B, and log pi = sum log N(noise) - sum log sigma - sum log(1 - tanh(u)^2):
        // dL/du = dL/da (1 - a^2) + g 2a, since d/du -log(1 - tanh(u)^2) = 2 tanh(u);
        // dL/dmu = dL/du; dL/dlog sigma = dL/du sigma noise - g.
        let g = alpha / b;
        let d_u = d_a * (1.0 - s.a.square()) + &s.a * (2.0 * g);
        let d_log_std = &d_u * &s.std_noise - g;
        // log sigma = lo + (hi - lo) (tanh(o) + 1) / 2 of the network's output o:
        // dlog sigma/do = (log sigma - lo) (hi - log sigma) / ((hi - lo) / 2).
        let (lo, hi) = (self.config.log_std_min, self.config.log_std_max);
        let d_raw = d_log_std * (&s.log_std - lo) * (hi - &s.log_std) / (0.5 * (hi - lo));
        let grads = self.actor.backward(&s.tape, &Tensor::cat(&[d_u, d_raw], -1), Need::Params);
        (Step { grads, loss }, s.logp)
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

/// An actor sample and what its backward pass needs.
struct Sample {
    a: Tensor,
    /// log pi(a|x), `[B]`.
    logp: Tensor,
    log_std: Tensor,
    /// sigma * noise.
    std_noise: Tensor,
    tape: Tape,
}

impl Sample {
    /// Rows `start..start + len` of a batch's sample.
    fn rows(&self, start: i64, len: i64) -> Sample {
        let r = |t: &Tensor| t.narrow(0, start, len);
        Sample { a: r(&self.a), logp: r(&self.logp), log_std: r(&self.log_std), std_noise: r(&self.std_noise), tape: self.tape.rows(start, len) }
    }
}

/// One loss and its gradients, in the order of the network's parameters.
struct Step {
    grads: Vec<Tensor>,
    loss: Tensor,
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

    /// The hand-written gradients of L_Q, L_pi and L_alpha against autograd's
    /// gradients of the same losses written as plain tensor expressions.
    #[test]
    fn hand_written_gradients_match_autograd() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        tch::manual_seed(3);
        let cfg = SacConfig { hidden: vec![32, 24], alpha_init: 0.3, ..SacConfig::skills() };
        let (in_dim, act) = (7, 3);
        let sac = Sac::new(in_dim, act, cfg, Device::Cpu, &mut rng);
        let batch = SacBatch::random(64, in_dim, act);
        let noise = gaussian(&mut rng, &[64, act], Device::Cpu);
        let alpha = sac.alpha();
        let close = |mine: &Tensor, auto: &Tensor, what: &str| {
            let err = (mine - auto).abs().max().double_value(&[]);
            let scale = auto.abs().max().double_value(&[]);
            assert!(scale > 1e-6 && err <= 1e-4 * scale, "{what}: max difference {err} at scale {scale}");
        };
        let y = tch::no_grad(|| sac.td_target(&batch, &sac.sample(&batch.next_x, &noise), alpha));
        let (critic, _) = tch::no_grad(|| sac.critic_grads(&batch, &y));
        let q = sac.q.forward_shared(&Tensor::cat(&[&batch.x, &batch.action], -1)).squeeze_dim(-1);
        let l_q = (q.get(0) - &y).square().mean(Kind::Float) + (q.get(1) - &y).square().mean(Kind::Float);
        close(&critic.loss, &l_q.detach(), "L_Q");
        let auto = Tensor::run_backward(&[&l_q], &sac.q.params(), false, false);
        for (i, (m, a)) in critic.grads.iter().zip(&auto).enumerate() {
            close(m, a, &format!("dL_Q/dparameter {i}"));
        }
        let (actor, actor_logp) = tch::no_grad(|| sac.actor_grads(&batch.x, sac.sample(&batch.x, &noise), alpha));
        // L_pi the direct way: mean and log sigma from the network, the sample, its log-probability.
        let out = sac.actor.forward(&batch.x);
        let (mean, log_std) = cdp_shared::policy::mean_and_log_std(&out, act, sac.config.log_std_min, sac.config.log_std_max);
        let u = &mean + log_std.exp() * &noise;
        let a = u.tanh();
        let logp = (noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(-1, false, Kind::Float)
            - (a.square() * -1.0 + 1.0).log().sum_dim_intlist(-1, false, Kind::Float);
        let pq = sac.q.forward_shared(&Tensor::cat(&[&batch.x, &a], -1)).squeeze_dim(-1);
        let l_pi = (&logp * alpha - pq.get(0).minimum(&pq.get(1))).mean(Kind::Float);
        close(&actor.loss, &l_pi.detach(), "L_pi");
        close(&actor_logp, &logp.detach(), "log pi");
        let auto = Tensor::run_backward(&[&l_pi], &sac.actor.params(), false, false);
        assert_eq!(actor.grads.len(), auto.len());
        for (i, (m, a)) in actor.grads.iter().zip(&auto).enumerate() {
            close(m, a, &format!("dL_pi/dparameter {i}"));
        }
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
