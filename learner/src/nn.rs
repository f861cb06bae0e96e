//! Multi-layer perceptrons, the one network shape every model here uses.
//!
//! An [`Mlp`] is `Linear -> act -> ... -> Linear -> out_act`. It also exposes
//! its parts: [`Mlp::features`] is every layer but the last (the preferred
//! latent representation f_psi of paper eq. 13 when the MLP is the reward
//! model), [`Mlp::head`] is the last layer (h_psi).

use tch::{nn, Tensor};

/// A non-linearity between (or after) layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
    /// Slope 0.01 for negative inputs (PyTorch's default).
    LeakyRelu,
    Tanh,
}

impl Activation {
    pub fn apply(self, x: Tensor) -> Tensor {
        match self {
            Self::Identity => x,
            Self::Relu => x.relu(),
            Self::LeakyRelu => x.leaky_relu(),
            Self::Tanh => x.tanh(),
        }
    }
}

/// `dims[0] -> dims[1] -> ... -> dims[n]`, `hidden` after every layer but the
/// last, `out` after the last. Weights are created under `path` as `l0`, `l1`, ...
///
/// Initialisation is PyTorch's default for `nn.Linear` (weight and bias
/// uniform in +-1/sqrt(fan_in)), drawn from the caller's generator rather than
/// libtorch's global one, so models built on different threads at once stay
/// reproducible.
#[derive(Debug)]
pub struct Mlp {
    /// (weight `in x out`, bias `out`) per layer: `y = b + x w` in one addmm.
    layers: Vec<(Tensor, Tensor)>,
    hidden: Activation,
    out: Activation,
}

impl Mlp {
    pub fn new(path: &nn::Path, dims: &[i64], hidden: Activation, out: Activation, rng: &mut impl rand::Rng) -> Self {
        assert!(dims.len() >= 2, "an MLP needs an input and an output size, got {dims:?}");
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let p = path / format!("l{i}");
                let bound = 1.0 / (w[0] as f64).sqrt();
                let ws = p.var_copy("weight", &uniform(rng, &[w[0], w[1]], bound, path.device()));
                let bs = p.var_copy("bias", &uniform(rng, &[w[1]], bound, path.device()));
                (ws, bs)
            })
            .collect();
        Self { layers, hidden, out }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.head(&self.features(x))
    }

    /// Output of the last hidden layer (after its activation); the input itself
    /// for a single-layer MLP.
    pub fn features(&self, x: &Tensor) -> Tensor {
        let (_, hidden) = self.layers.split_last().expect("at least one layer");
        hidden.iter().fold(x.shallow_clone(), |h, (w, b)| self.hidden.apply(affine(&h, w, b)))
    }

    /// The last layer and the output activation, applied to [`Mlp::features`].
    pub fn head(&self, h: &Tensor) -> Tensor {
        let (w, b) = self.layers.last().expect("at least one layer");
        self.out.apply(affine(h, w, b))
    }

    /// Layer sizes `in, hidden.., out`.
    pub fn dims(&self) -> Vec<i64> {
        let mut d = vec![self.layers[0].0.size()[0]];
        d.extend(self.layers.iter().map(|(w, _)| w.size()[1]));
        d
    }

    /// Every weight flat: per layer the weight `[in, out]` row-major, then the bias.
    pub fn flat_weights(&self) -> Vec<f32> {
        let parts: Vec<Tensor> = self.layers.iter().flat_map(|(w, b)| [w.flatten(0, -1), b.shallow_clone()]).collect();
        Vec::try_from(Tensor::cat(&parts, 0).to_device(tch::Device::Cpu).to_kind(tch::Kind::Float)).expect("f32 weights")
    }

    /// Size of [`Mlp::features`].
    pub fn feature_dim(&self) -> i64 {
        self.layers.last().expect("at least one layer").0.size()[0]
    }
}

/// `b + x w` for inputs of any leading shape (`[.., in]`), as one addmm when 2-d.
fn affine(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    if x.dim() == 2 {
        b.addmm(x, w)
    } else {
        x.matmul(w) + b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn features_then_head_is_forward() {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(&vs.root(), &[3, 8, 5, 1], Activation::LeakyRelu, Activation::Tanh, &mut rng);
        let w: Vec<f32> = Vec::try_from(mlp.layers[0].0.flatten(0, -1)).unwrap();
        assert!(w.iter().all(|v| v.abs() <= 1.0 / 3f32.sqrt()), "PyTorch's fan-in bound");
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let f = mlp.features(&x);
        assert_eq!(f.size(), [4, 5]);
        assert_eq!(mlp.feature_dim(), 5);
        assert!(mlp.forward(&x).allclose(&mlp.head(&f), 0.0, 0.0, false));
        assert!(mlp.forward(&x).abs().max().double_value(&[]) <= 1.0, "tanh output");
        assert_eq!(vs.trainable_variables().len(), 6);
    }

    /// An ensemble computes what its members would compute one by one.
    #[test]
    fn ensemble_members_are_independent_mlps() {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let e = EnsembleMlp::new(&vs.root(), 3, &[4, 6, 2], Activation::Relu, Activation::Tanh, &mut rng);
        let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
        let out = e.forward_shared(&x);
        assert_eq!(out.size(), [3, 5, 2]);
        for m in 0..3 {
            let h = (x.matmul(&e.w[0].get(m)) + e.b[0].get(m)).relu();
            let y = (h.matmul(&e.w[1].get(m)) + e.b[1].get(m)).tanh();
            assert!(out.get(m).allclose(&y, 1e-5, 1e-6, false), "member {m}");
        }
        // Different inputs per member.
        let xs = Tensor::randn([3, 5, 4], (Kind::Float, Device::Cpu));
        let per = e.forward(&xs);
        assert!(per.get(1).allclose(&e.forward_shared(&xs.get(1)).get(1), 1e-5, 1e-6, false));
    }
}

/// M MLPs of the same shape evaluated together with batched matmuls: the twin
/// critics of SAC and the reward model's ensemble. Member m's layer l has
/// weight `w[l][m]` (`in x out`) and bias `b[l][m]`, initialised as [`Mlp`]
/// would initialise it. Mathematically M independent networks; one kernel
/// per layer instead of M.
#[derive(Debug)]
pub struct EnsembleMlp {
    members: i64,
    w: Vec<Tensor>,
    b: Vec<Tensor>,
    hidden: Activation,
    out: Activation,
}

impl EnsembleMlp {
    pub fn new(path: &nn::Path, members: i64, dims: &[i64], hidden: Activation, out: Activation, rng: &mut impl rand::Rng) -> Self {
        assert!(dims.len() >= 2 && members >= 1, "an ensemble needs members and layer sizes, got {members} x {dims:?}");
        let (mut w, mut b) = (Vec::new(), Vec::new());
        for (i, d) in dims.windows(2).enumerate() {
            let bound = 1.0 / (d[0] as f64).sqrt();
            let p = path / format!("l{i}");
            w.push(p.var_copy("weight", &uniform(rng, &[members, d[0], d[1]], bound, path.device())));
            b.push(p.var_copy("bias", &uniform(rng, &[members, 1, d[1]], bound, path.device())));
        }
        Self { members, w, b, hidden, out }
    }

    pub fn members(&self) -> i64 {
        self.members
    }

    /// Each member on its own inputs: `[M, N, in]` -> `[M, N, out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.head(&self.features(x))
    }

    /// Every member on the same inputs: `[N, in]` -> `[M, N, out]`.
    pub fn forward_shared(&self, x: &Tensor) -> Tensor {
        self.forward(&self.expand(x))
    }

    fn expand(&self, x: &Tensor) -> Tensor {
        let s = x.size();
        x.unsqueeze(0).expand([self.members, s[0], s[1]], false)
    }

    /// Outputs of the last hidden layer: `[M, N, in]` -> `[M, N, hidden_last]`.
    pub fn features(&self, x: &Tensor) -> Tensor {
        let n = self.w.len() - 1;
        (0..n).fold(x.shallow_clone(), |h, l| self.hidden.apply(self.b[l].baddbmm(&h, &self.w[l], 1.0, 1.0)))
    }

    /// [`EnsembleMlp::features`] with shared inputs `[N, in]`.
    pub fn features_shared(&self, x: &Tensor) -> Tensor {
        self.features(&self.expand(x))
    }

    /// The last layer and output activation on features `[M, N, h]`.
    pub fn head(&self, h: &Tensor) -> Tensor {
        let l = self.w.len() - 1;
        self.out.apply(self.b[l].baddbmm(h, &self.w[l], 1.0, 1.0))
    }

    /// Size of [`EnsembleMlp::features`].
    pub fn feature_dim(&self) -> i64 {
        self.w.last().expect("at least one layer").size()[1]
    }
}

/// A `dims`-shaped tensor uniform in `[-bound, bound]`, drawn from `rng`.
pub fn uniform(rng: &mut impl rand::Rng, dims: &[i64], bound: f64, device: tch::Device) -> Tensor {
    let n: i64 = dims.iter().product();
    let b = bound as f32;
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-b..=b)).collect();
    Tensor::from_slice(&v).reshape(dims).to_device(device)
}

/// A `dims`-shaped tensor of standard normal samples drawn from `rng`
/// (not from libtorch's generator, so checkpoints can hold the RNG state).
pub fn gaussian(rng: &mut impl rand::Rng, dims: &[i64], device: tch::Device) -> Tensor {
    let n: i64 = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.sample(rand_distr::StandardNormal)).collect();
    Tensor::from_slice(&v).reshape(dims).to_device(device)
}
