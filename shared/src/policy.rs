//! The skill policy's forward pass (feature `policy`): what an actor needs to
//! act, and the one definition of the tanh-Gaussian head the learner's SAC
//! trains (`learner/src/sac.rs` calls [`mean_and_log_std`]).
//!
//! ```text
//! h = relu(x W_0 + b_0) ... ;  [mu, raw] = h W_n + b_n
//! log sigma = lo + (hi - lo) (tanh(raw) + 1) / 2
//! a = tanh(mu)                       (deterministic: evaluation)
//! a = tanh(mu + sigma * eps)         (sampled: exploration and skill learning)
//! ```
//!
//! The weights arrive flat in the order of [`PolicyShape`] (the learner's
//! `Sac::actor_weights` writes them; a test checks both sides agree).

use anyhow::{ensure, Result};
use tch::{Device, Kind, Tensor};

use crate::wire::PolicyShape;

/// Split a network output `[B, 2 * act_dim]` into the mean and the log std,
/// smoothly squashed into `[lo, hi]` (as pytorch_sac) so gradients never vanish at a clamp.
pub fn mean_and_log_std(out: &Tensor, act_dim: i64, lo: f64, hi: f64) -> (Tensor, Tensor) {
    let parts = out.split(act_dim, -1);
    let log_std = (parts[1].tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
    (parts[0].shallow_clone(), log_std)
}

/// An actor network rebuilt from published weights, for acting only.
#[derive(Debug)]
pub struct Policy {
    layers: Vec<(Tensor, Tensor)>,
    shape: PolicyShape,
}

impl Policy {
    /// Rebuild the network of `shape` from its flat `weights` on `device`.
    pub fn from_flat(shape: PolicyShape, weights: &[f32], device: Device) -> Result<Self> {
        ensure!(weights.len() == shape.words(), "policy weights: {} values, the shape {:?} needs {}", weights.len(), shape.dims, shape.words());
        let mut at = 0;
        let mut layers = Vec::with_capacity(shape.dims.len() - 1);
        for w in shape.dims.windows(2) {
            let (i, o) = (w[0], w[1]);
            let weight = Tensor::from_slice(&weights[at..at + i * o]).reshape([i as i64, o as i64]).to_device(device);
            at += i * o;
            let bias = Tensor::from_slice(&weights[at..at + o]).to_device(device);
            at += o;
            layers.push((weight, bias));
        }
        Ok(Self { layers, shape })
    }

    pub fn shape(&self) -> &PolicyShape {
        &self.shape
    }

    /// Actions `[B, act_dim]` for inputs `x = s ++ onehot(z)` `[B, dims[0]]`:
    /// `tanh(mu)` without `noise`, `tanh(mu + sigma * noise)` with it.
    pub fn act(&self, x: &Tensor, noise: Option<&Tensor>) -> Tensor {
        tch::no_grad(|| {
            let last = self.layers.len() - 1;
            let out = self.layers.iter().enumerate().fold(x.to_kind(Kind::Float), |h, (i, (w, b))| {
                let y = b.addmm(&h, w);
                if i < last {
                    y.relu()
                } else {
                    y
                }
            });
            let s = &self.shape;
            let (mean, log_std) = mean_and_log_std(&out, s.act_dim as i64, f64::from(s.log_std_min), f64::from(s.log_std_max));
            match noise {
                None => mean.tanh(),
                Some(eps) => (mean + log_std.exp() * eps).tanh(),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_computed_one_layer_policy() {
        // 1 input, no hidden layer, act_dim 1: out = [2x + 0.5, 0].
        let shape = PolicyShape { dims: vec![1, 2], act_dim: 1, log_std_min: -2.0, log_std_max: 2.0 };
        let p = Policy::from_flat(shape, &[2.0, 0.0, 0.5, 0.0], Device::Cpu).unwrap();
        let x = Tensor::from_slice(&[0.25f32]).reshape([1, 1]);
        let a = p.act(&x, None).double_value(&[0, 0]);
        assert!((a - 1.0f64.tanh()).abs() < 1e-6);
        // raw 0 -> log sigma = lo + (hi - lo) / 2 = 0, sigma 1: a = tanh(1 + eps).
        let eps = Tensor::from_slice(&[0.5f32]).reshape([1, 1]);
        assert!((p.act(&x, Some(&eps)).double_value(&[0, 0]) - 1.5f64.tanh()).abs() < 1e-6);
        assert!(Policy::from_flat(p.shape().clone(), &[1.0], Device::Cpu).unwrap_err().to_string().contains("needs 4"));
    }
}
