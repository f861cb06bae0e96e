//! Multi-layer perceptrons, the one network shape every model here uses.
//!
//! An [`Mlp`] is `Linear -> act -> ... -> Linear -> out_act`. It also exposes
//! its parts: [`Mlp::features`] is every layer but the last (the preferred
//! latent representation f_psi of paper eq. 13 when the MLP is the reward
//! model), [`Mlp::head`] is the last layer (h_psi).
//!
//! Both kinds of MLP also run a forward pass that keeps what its backward pass
//! needs ([`Tape`]) and a backward pass written out by hand ([`Mlp::backward`],
//! [`EnsembleMlp::backward`]): SAC updates its networks that way, without
//! autograd, whose bookkeeping (about 5 us per graph node here) was a large
//! part of the update on the CPU (the README's SAC benchmark). For layer l with input x_l, weight W_l and
//! activation g, `y_l = g(x_l W_l + b_l)`, and from delta_l = dL/d(x_l W_l + b_l):
//!
//! ```text
//! dL/dW_l = x_l^T delta_l     dL/db_l = sum over rows of delta_l     dL/dx_l = delta_l W_l^T
//! delta_{l-1} = g'(y_{l-1}) * dL/dx_l
//! ```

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
    /// The activation of a fresh layer output, in place. Autograd allows it:
    /// the matmul or add that made `x` does not keep its output for its own
    /// backward pass, and these activations' backward passes use their result.
    pub fn apply(self, mut x: Tensor) -> Tensor {
        match self {
            Self::Identity => x,
            Self::Relu => x.relu_(),
            Self::LeakyRelu => x.leaky_relu_(),
            Self::Tanh => x.tanh_(),
        }
    }

    /// `self(y + b)` over a fresh `y`, in place: one pass for ReLU on the CPU
    /// (libtorch's `_add_relu_`, which has no CUDA kernel), where an addmm
    /// would first copy the bias into its output.
    pub fn apply_biased(self, mut y: Tensor, b: &Tensor) -> Tensor {
        match self {
            Self::Relu if y.device() == tch::Device::Cpu => y.internal_add_relu_(b),
            _ => {
                let _ = y.g_add_(b);
                self.apply(y)
            }
        }
    }

    /// dL/d(input) from dL/d(output) `grad` and this activation's output `y`,
    /// written over `grad`.
    pub fn backward_in_place(self, grad: Tensor, y: &Tensor) -> Tensor {
        match self {
            Self::Identity => grad,
            Self::Relu => y.threshold_backward_grad_input(&grad, &grad, 0.0),
            Self::LeakyRelu => y.leaky_relu_backward_grad_input(&grad, &grad, 0.01, true),
            Self::Tanh => Tensor::tanh_backward_grad_input(&grad, &grad, y),
        }
    }
}

/// What a forward pass keeps for its backward pass: each layer's input (the
/// previous layer's activated output) and the network's output.
pub struct Tape {
    inputs: Vec<Tensor>,
    output: Tensor,
}

impl Tape {
    pub fn output(&self) -> &Tensor {
        &self.output
    }

    /// The pass over rows `start..start + len` of a plain MLP's input (views,
    /// no copies): a backward pass from it sees only those rows.
    pub fn rows(&self, start: i64, len: i64) -> Tape {
        let r = |t: &Tensor| t.narrow(0, start, len);
        Tape { inputs: self.inputs.iter().map(r).collect(), output: r(&self.output) }
    }
}

/// Which gradients a backward pass computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// The parameters' (a network being trained).
    Params,
    /// The input's only (a loss through a network that is not being trained).
    Input,
    /// Both (a network being trained whose input comes from another one):
    /// `[dL/dx, w0, b0, w1, b1, ..]`.
    ParamsAndInput,
}

/// The layer algebra that [`forward_taped`] and [`backprop`] share between
/// plain and ensemble MLPs.
trait Layers {
    fn layer_count(&self) -> usize;
    fn activations(&self) -> (Activation, Activation);
    /// `x W_l` (the bias is added with the activation, [`Activation::apply_biased`]).
    fn matmul(&self, l: usize, x: &Tensor) -> Tensor;
    fn bias(&self, l: usize) -> &Tensor;
    /// (dL/dW_l, dL/db_l) from the layer's input and delta.
    fn param_grads(&self, l: usize, x: &Tensor, delta: &Tensor) -> (Tensor, Tensor);
    /// dL/dx_l from the layer's delta.
    fn input_grad(&self, l: usize, delta: &Tensor) -> Tensor;
}

/// The forward pass, outside autograd (as is the backward pass).
fn forward_taped(net: &impl Layers, x: &Tensor) -> Tape {
    tch::no_grad(|| forward_taped_no_grad(net, x))
}

fn forward_taped_no_grad(net: &impl Layers, x: &Tensor) -> Tape {
    let (hidden, out) = net.activations();
    let last = net.layer_count() - 1;
    let mut inputs = vec![x.shallow_clone()];
    for l in 0..last {
        let h = hidden.apply_biased(net.matmul(l, &inputs[l]), net.bias(l));
        inputs.push(h);
    }
    let output = out.apply_biased(net.matmul(last, &inputs[last]), net.bias(last));
    Tape { inputs, output }
}

/// The backward pass from `d_out` = dL/d(output): the parameters' gradients
/// in creation order (w0, b0, w1, b1, .., as the VarStore lists them), or the
/// input's gradient.
fn backprop(net: &impl Layers, tape: &Tape, d_out: &Tensor, need: Need) -> Vec<Tensor> {
    tch::no_grad(|| backprop_no_grad(net, tape, d_out, need))
}

fn backprop_no_grad(net: &impl Layers, tape: &Tape, d_out: &Tensor, need: Need) -> Vec<Tensor> {
    let (hidden, out) = net.activations();
    let layers = net.layer_count();
    // The caller's d_out is not written over.
    let d_out = if out == Activation::Identity { d_out.shallow_clone() } else { d_out.copy() };
    let mut delta = out.backward_in_place(d_out, &tape.output);
    let mut grads = Vec::with_capacity(2 * layers);
    for l in (0..layers).rev() {
        if need != Need::Input {
            let (w, b) = net.param_grads(l, &tape.inputs[l], &delta);
            grads.extend([b, w]);
        }
        if l == 0 {
            if need != Need::Params {
                grads.push(net.input_grad(0, &delta));
            }
        } else {
            delta = hidden.backward_in_place(net.input_grad(l, &delta), &tape.inputs[l]);
        }
    }
    grads.reverse();
    grads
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

    /// [`Mlp::forward`] on `[N, in]`, keeping what [`Mlp::backward`] needs.
    pub fn forward_taped(&self, x: &Tensor) -> Tape {
        forward_taped(self, x)
    }

    /// Gradients of a loss from its gradient `d_out` with respect to the
    /// output of `tape`'s pass: the parameters' (w0, b0, w1, b1, ..) or `[dL/dx]`.
    pub fn backward(&self, tape: &Tape, d_out: &Tensor, need: Need) -> Vec<Tensor> {
        backprop(self, tape, d_out, need)
    }

    /// The parameters in the order of [`Mlp::backward`]'s gradients.
    pub fn params(&self) -> Vec<Tensor> {
        self.layers.iter().flat_map(|(w, b)| [w.shallow_clone(), b.shallow_clone()]).collect()
    }

    /// Take inputs in new units and compute the same function: where the
    /// network took `x_old`, it now takes `x_new` with `x_old = x_new * scale
    /// + shift` (per input component), by `b += shift w`, `w = diag(scale) w`.
    pub fn change_input_units(&self, scale: &Tensor, shift: &Tensor) {
        let (w, b) = &self.layers[0];
        tch::no_grad(|| {
            let _ = b.shallow_clone().g_add_(&shift.unsqueeze(0).matmul(w).squeeze_dim(0));
            let _ = w.shallow_clone().g_mul_(&scale.unsqueeze(1));
        });
    }

    /// Give outputs in new units: where the network gave `y_old`, it now
    /// gives `y_new = y_old * scale + shift` (per output component). Exact
    /// for an identity output activation, which this requires.
    pub fn change_output_units(&self, scale: &Tensor, shift: &Tensor) {
        assert!(matches!(self.out, Activation::Identity), "output units change only through an identity output");
        let (w, b) = self.layers.last().expect("at least one layer");
        tch::no_grad(|| {
            let _ = w.shallow_clone().g_mul_(&scale.unsqueeze(0));
            let _ = b.shallow_clone().g_mul_(scale).g_add_(shift);
        });
    }
}

impl Layers for Mlp {
    fn layer_count(&self) -> usize {
        self.layers.len()
    }
    fn activations(&self) -> (Activation, Activation) {
        (self.hidden, self.out)
    }
    fn matmul(&self, l: usize, x: &Tensor) -> Tensor {
        x.mm(&self.layers[l].0)
    }
    fn bias(&self, l: usize) -> &Tensor {
        &self.layers[l].1
    }
    fn param_grads(&self, _: usize, x: &Tensor, delta: &Tensor) -> (Tensor, Tensor) {
        (x.tr().mm(delta), delta.sum_dim_intlist(0, false, delta.kind()))
    }
    fn input_grad(&self, l: usize, delta: &Tensor) -> Tensor {
        delta.mm(&self.layers[l].0.tr())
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

    /// Each activation's backward against autograd's, on both kinds of MLP,
    /// for the parameters and for the input.
    #[test]
    fn hand_written_backward_passes_match_autograd() {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(2);
        tch::manual_seed(2);
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            assert_eq!(a.size(), b.size(), "{what}");
            let err = (a - b).abs().max().double_value(&[]);
            let scale = b.abs().max().double_value(&[]).max(1e-3);
            assert!(err <= 1e-4 * scale, "{what}: max difference {err} at scale {scale}");
        };
        for (hidden, out) in [(Activation::Relu, Activation::Identity), (Activation::LeakyRelu, Activation::Tanh), (Activation::Tanh, Activation::Relu)] {
            let vs = nn::VarStore::new(Device::Cpu);
            let mlp = Mlp::new(&(vs.root() / "m"), &[5, 16, 8, 3], hidden, out, &mut rng);
            let ens = EnsembleMlp::new(&(vs.root() / "e"), 2, &[5, 16, 8, 3], hidden, out, &mut rng);
            let x = Tensor::randn([7, 5], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            for (name, params, output, tape) in [
                ("mlp", mlp.params(), mlp.forward(&x), mlp.forward_taped(&x.detach())),
                ("ensemble", ens.params(), ens.forward_shared(&x), ens.forward_shared_taped(&x.detach())),
            ] {
                let what = format!("{name} {hidden:?}/{out:?}");
                close(tape.output(), &output.detach(), &format!("{what} output"));
                let r = Tensor::randn(output.size(), (Kind::Float, Device::Cpu));
                let loss = (&output * &r).sum(Kind::Float);
                let mut wrt: Vec<Tensor> = params.iter().map(Tensor::shallow_clone).collect();
                wrt.push(x.shallow_clone());
                let auto = Tensor::run_backward(&[loss], &wrt, false, false);
                let (mine, mine_x) = if name == "mlp" {
                    (mlp.backward(&tape, &r, Need::Params), mlp.backward(&tape, &r, Need::Input))
                } else {
                    (ens.backward(&tape, &r, Need::Params), vec![ens.backward(&tape, &r, Need::Input)[0].sum_dim_intlist(0, false, Kind::Float)])
                };
                assert_eq!(mine.len(), params.len(), "{what}");
                for (i, (a, m)) in auto.iter().zip(&mine).enumerate() {
                    close(m, a, &format!("{what} parameter {i}"));
                }
                close(&mine_x[0], auto.last().unwrap(), &format!("{what} input"));
            }
            // The parameters come in the order the VarStore (and so Adam) lists them.
            let ptrs = |v: Vec<Tensor>| v.iter().map(|t| t.data_ptr() as usize).collect::<Vec<_>>();
            let mut both = mlp.params();
            both.extend(ens.params());
            assert_eq!(ptrs(both), ptrs(vs.trainable_variables()));
        }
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

    /// The last layer's weights of a one-output ensemble, `[M, hidden_last]`.
    pub fn head_weights(&self) -> Tensor {
        let w = self.w.last().expect("at least one layer");
        assert_eq!(w.size()[2], 1, "head_weights of an ensemble with {} outputs", w.size()[2]);
        w.squeeze_dim(2)
    }

    /// Size of [`EnsembleMlp::features`].
    pub fn feature_dim(&self) -> i64 {
        self.w.last().expect("at least one layer").size()[1]
    }

    /// [`EnsembleMlp::forward_shared`], keeping what [`EnsembleMlp::backward`] needs.
    pub fn forward_shared_taped(&self, x: &Tensor) -> Tape {
        forward_taped(self, &self.expand(x))
    }

    /// Gradients of a loss from `d_out` = dL/d(output) `[M, N, out]`: the
    /// parameters' (w0, b0, w1, b1, ..) or `[dL/dx]` per member, `[M, N, in]`
    /// (sum over members for a shared input).
    pub fn backward(&self, tape: &Tape, d_out: &Tensor, need: Need) -> Vec<Tensor> {
        backprop(self, tape, d_out, need)
    }

    /// The parameters in the order of [`EnsembleMlp::backward`]'s gradients.
    pub fn params(&self) -> Vec<Tensor> {
        self.w.iter().zip(&self.b).flat_map(|(w, b)| [w.shallow_clone(), b.shallow_clone()]).collect()
    }
}

impl Layers for EnsembleMlp {
    fn layer_count(&self) -> usize {
        self.w.len()
    }
    fn activations(&self) -> (Activation, Activation) {
        (self.hidden, self.out)
    }
    fn matmul(&self, l: usize, x: &Tensor) -> Tensor {
        x.bmm(&self.w[l])
    }
    fn bias(&self, l: usize) -> &Tensor {
        &self.b[l]
    }
    fn param_grads(&self, _: usize, x: &Tensor, delta: &Tensor) -> (Tensor, Tensor) {
        (x.transpose(1, 2).bmm(delta), delta.sum_dim_intlist(1, true, delta.kind()))
    }
    fn input_grad(&self, l: usize, delta: &Tensor) -> Tensor {
        delta.bmm(&self.w[l].transpose(1, 2))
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
pub fn gaussian(rng: &mut (impl rand::Rng + ?Sized), dims: &[i64], device: tch::Device) -> Tensor {
    let n: i64 = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.sample(rand_distr::StandardNormal)).collect();
    Tensor::from_slice(&v).reshape(dims).to_device(device)
}
