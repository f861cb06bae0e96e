//! Adam (Kingma and Ba), as PyTorch's `torch.optim.Adam` with default betas,
//! with its state in plain tensors so checkpoints hold it exactly.
//!
//! tch's optimiser keeps its moments inside libtorch where they cannot be
//! saved; this one keeps `m`, `v` and the step count itself.
//!
//! ```text
//! m <- b1 m + (1 - b1) g          v <- b2 v + (1 - b2) g^2
//! p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
//! ```
//!
//! On the CPU the step is one pass over each parameter's memory (`fused_cpu`)
//! instead of libtorch's seven kernels per tensor, each a full pass over
//! memory (SAC update 5.67 -> 5.31 ms, README). Other devices use libtorch's ops.

use std::collections::HashMap;

use anyhow::{bail, Result};
use tch::{nn::VarStore, Tensor};

#[derive(Debug)]
pub struct Adam {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: i64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam over every trainable variable of `vs` (betas 0.9, 0.999, eps 1e-8).
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        Self::over(vs.trainable_variables(), lr)
    }

    /// Adam over the given parameter tensors (each must require grad).
    pub fn over(params: Vec<Tensor>, lr: f64) -> Self {
        let m = params.iter().map(Tensor::zeros_like).collect();
        let v = params.iter().map(Tensor::zeros_like).collect();
        Self { params, m, v, step: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One step down the gradient of `loss` with respect to these parameters
    /// only. The gradients are returned by autograd, not accumulated into
    /// `.grad`, so nothing needs zeroing and no other network's gradients
    /// are computed (a loss through a network that is not being trained never
    /// pays for that network's weight gradients).
    pub fn minimise(&mut self, loss: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        self.step_with(&grads);
    }

    /// Zero the stored gradients, back-propagate `loss` into them, take one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        let grads: Vec<Tensor> = self.params.iter().map(Tensor::grad).collect();
        self.step_with(&grads);
    }

    /// One update from `grads` (one per parameter; undefined ones are skipped).
    pub fn step_with(&mut self, grads: &[Tensor]) {
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = self.lr / bias1;
        // p += m / d with d = -(sqrt(v) / sqrt(1 - b2^t) + eps) / step_size.
        let (scale, shift) = (-1.0 / (bias2_sqrt * step_size), -self.eps / step_size);
        let coeffs = Coeffs { w1: (1.0 - self.beta1) as f32, w2: (1.0 - self.beta2) as f32, scale: scale as f32, shift: shift as f32 };
        let mut fused = Vec::new();
        tch::no_grad(|| {
            for (((p, m), v), g) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v).zip(grads) {
                if !g.defined() {
                    continue;
                }
                if let Some(parts) = FusedParts::of(p, m, v, g) {
                    fused.push(parts);
                    continue;
                }
                // 7 kernels per tensor.
                let _ = m.lerp_(g, 1.0 - self.beta1);
                let _ = v.lerp_(&g.square(), 1.0 - self.beta2);
                let denom = v.sqrt().g_mul_scalar_(scale).g_add_scalar_(shift);
                let _ = p.addcdiv_(m, &denom);
            }
        });
        fused_cpu(&fused, coeffs);
    }

    /// Steps taken.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// The moments and the step count as named tensors, for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from(self.step))];
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}.m{i}"), m.shallow_clone()));
            out.push((format!("{prefix}.v{i}"), v.shallow_clone()));
        }
        out
    }

    /// Restore what [`Adam::state`] saved.
    pub fn load_state(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> Result<()> {
        let get = |name: String| match saved.get(&name) {
            Some(t) => Ok(t),
            None => bail!("checkpoint has no tensor {name}"),
        };
        self.step = get(format!("{prefix}.step"))?.int64_value(&[]);
        tch::no_grad(|| -> Result<()> {
            for (i, (m, v)) in self.m.iter_mut().zip(&mut self.v).enumerate() {
                for (dst, name) in [(m, format!("{prefix}.m{i}")), (v, format!("{prefix}.v{i}"))] {
                    let src = get(name.clone())?;
                    if src.size() != dst.size() {
                        bail!("checkpoint tensor {name} has shape {:?}, expected {:?}", src.size(), dst.size());
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })
    }
}

/// The step's constants in f32, as libtorch's float kernels take them.
#[derive(Clone, Copy)]
struct Coeffs {
    w1: f32,
    w2: f32,
    scale: f32,
    shift: f32,
}

/// One parameter's memory for the fused step: (p, m, v, g), each `n` f32.
struct FusedParts {
    p: *mut f32,
    m: *mut f32,
    v: *mut f32,
    g: *const f32,
    n: usize,
}

impl FusedParts {
    /// The parts when all four are contiguous f32 CPU tensors of one size.
    fn of(p: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor) -> Option<Self> {
        let n = p.numel();
        let fits = |t: &Tensor| t.device() == tch::Device::Cpu && t.kind() == tch::Kind::Float && t.is_contiguous() && t.numel() == n;
        if !(fits(p) && fits(m) && fits(v) && fits(g)) {
            return None;
        }
        Some(Self { p: p.data_ptr() as *mut f32, m: m.data_ptr() as *mut f32, v: v.data_ptr() as *mut f32, g: g.data_ptr() as *const f32, n })
    }
}

/// The Adam step over every part, one pass each, on this thread: a thread of
/// our own would compete with libtorch's OpenMP workers, which spin for a
/// while after each parallel region (measured: 7.5 ms per SAC update split
/// over 2 threads, 5.3 ms on one).
fn fused_cpu(parts: &[FusedParts], c: Coeffs) {
    for x in parts.iter() {
        // SAFETY: `FusedParts::of` checked four distinct buffers of n f32 each
        // (m and v are this optimiser's own, g a freshly computed gradient, p the
        // parameter), and nothing else touches them during the step.
        let (p, m, v, g) = unsafe {
            (
                std::slice::from_raw_parts_mut(x.p, x.n),
                std::slice::from_raw_parts_mut(x.m, x.n),
                std::slice::from_raw_parts_mut(x.v, x.n),
                std::slice::from_raw_parts(x.g, x.n),
            )
        };
        for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            *m += c.w1 * (g - *m); // m.lerp_(g, 1 - b1)
            *v += c.w2 * (g * g - *v); // v.lerp_(g^2, 1 - b2)
            *p += *m / (v.sqrt() * c.scale + c.shift); // addcdiv_
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// Two steps on f(p) = sum(p^2), worked by hand.
    #[test]
    fn matches_hand_computed_steps() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = Adam::over(vec![p.shallow_clone()], 0.1);
        for k in 0..2 {
            // Both ways of getting the gradient take the same step.
            if k == 0 {
                opt.minimise(&p.square().sum(Kind::Float));
            } else {
                opt.backward_step(&p.square().sum(Kind::Float));
            }
        }
        // Step 1: g = 2p = (2, -4); m = 0.1g, v = 0.001g^2, m_hat = g, v_hat = g^2,
        // so p moves by -lr * sign(g) (up to eps): (0.9, -1.9).
        // Step 2: g = (1.8, -3.8); m = 0.09*2 + 0.1*1.8... computed below in f64.
        let hand = |p0: f64| {
            let (b1, b2, lr, eps) = (0.9f64, 0.999f64, 0.1, 1e-8);
            let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
            for t in 1..=2 {
                let g = 2.0 * p;
                m = b1 * m + (1.0 - b1) * g;
                v = b2 * v + (1.0 - b2) * g * g;
                p -= lr / (1.0 - b1.powi(t)) * m / ((v / (1.0 - b2.powi(t))).sqrt() + eps);
            }
            p
        };
        let got: Vec<f32> = Vec::try_from(&p.detach()).unwrap();
        assert!((f64::from(got[0]) - hand(1.0)).abs() < 1e-6, "{got:?} vs {}", hand(1.0));
        assert!((f64::from(got[1]) - hand(-2.0)).abs() < 1e-6, "{got:?} vs {}", hand(-2.0));
        assert_eq!(opt.steps(), 2);
    }

    /// The fused CPU step and libtorch's kernels take the same step (a tensor
    /// that is not contiguous goes the kernels' way).
    #[test]
    fn the_fused_step_matches_the_kernels() {
        tch::manual_seed(0);
        let shapes: [&[i64]; 3] = [&[300, 300], &[7], &[2, 40, 30]];
        let params: Vec<Tensor> = shapes.iter().map(|s| Tensor::randn(*s, (Kind::Float, Device::Cpu))).collect();
        let grads: Vec<Vec<Tensor>> = (0..3).map(|_| shapes.iter().map(|s| Tensor::randn(*s, (Kind::Float, Device::Cpu))).collect()).collect();
        let mut fused = Adam::over(params.iter().map(Tensor::copy).collect(), 1e-3);
        // A transposed view is not contiguous: every parameter takes the kernels' path.
        let kernel_params: Vec<Tensor> = params.iter().map(|p| if p.dim() == 2 { p.copy().t_().contiguous().t_() } else { p.copy() }).collect();
        assert!(!kernel_params[0].is_contiguous());
        let mut kernels = Adam::over(kernel_params, 1e-3);
        for g in &grads {
            fused.step_with(g);
            kernels.step_with(&g.iter().map(|g| if g.dim() == 2 { g.t_copy().contiguous().t_() } else { g.shallow_clone() }).collect::<Vec<_>>());
        }
        for (a, b) in fused.params.iter().zip(&kernels.params) {
            assert!(a.allclose(b, 1e-6, 1e-7, false), "max difference {}", (a - b).abs().max().double_value(&[]));
        }
        assert!(!fused.params[0].allclose(&params[0], 1e-6, 1e-7, false), "no step was taken");
    }

    #[test]
    fn state_round_trips() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().randn_standard("w", &[3]);
        let mut a = Adam::new(&vs, 0.01);
        a.backward_step(&w.square().sum(Kind::Float));
        let saved: HashMap<String, Tensor> = a.state("opt").into_iter().map(|(k, t)| (k, t.copy())).collect();
        let mut b = Adam::new(&vs, 0.01);
        b.load_state("opt", &saved).unwrap();
        assert_eq!(b.steps(), 1);
        assert!(b.v[0].allclose(&a.v[0], 0.0, 0.0, false));
        let err = b.load_state("other", &saved).unwrap_err().to_string();
        assert!(err.contains("other.step"), "{err}");
    }
}
