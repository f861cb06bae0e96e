//! The preference reward model r_hat_psi: an ensemble fitted by Bradley-Terry
//! on pairs of state segments (paper section 3.3, eqs. 4-5), its query selection, and the preferred latent representation
//! f_psi (paper eq. 13).
//!
//! ```text
//! R_m(sigma)            = sum_t r_m(s_t)                         member m's segment return
//! P_m[sigma0 > sigma1]  = exp R_m(sigma0) / (exp R_m(sigma0) + exp R_m(sigma1))
//!                       = sigmoid(R_m(sigma0) - R_m(sigma1))                      (eq. 4)
//! L_m = -E[ y0 log P_m[sigma0 > sigma1] + y1 log P_m[sigma1 > sigma0] ]            (eq. 5)
//! r_hat(s) = mean_m r_m(s)                  r_m(s) = h_m(f_m(s)) = tanh(last layer)
//! f_psi(s) = mean_m f_m(s)                  (last hidden layer, eq. 13)
//! ```
//!
//! y = (1, 0) for "left", (0, 1) for "right", (0.5, 0.5) for "equal"; skipped
//! queries never reach the dataset. Each member sees the data in its own order.
//!
//! Contradicting labels. Labels from a consistent teacher are fitted to
//! `stop_accuracy` within a few epochs. A teacher that errs (a person's slips,
//! B-Pref's `mistake` and `stochastic` teachers) gives labels no reward
//! orders, and fitting them for `max_epochs` bends r_hat around each wrong
//! label: with one label in ten flipped on Nav2D, that bending moved the
//! preferred region off the goal. So the first fit that cannot reach
//! `stop_accuracy` is taken as the sign of contradicting labels: it is undone,
//! the members start again from fresh weights, and from then on every
//! `1 / holdout`-th label is held out and each fit stops once the held-out
//! loss has not improved for `patience` epochs, keeping the best weights
//! (early stopping; a teacher that never contradicts itself never meets it).

use cdp_shared::schema::{LatentForm, QuerySelection, RewardModelConfig};
pub use cdp_shared::wire::FitReport;
use std::collections::HashMap;

use anyhow::{ensure, Result};
use rand::seq::SliceRandom;
use rand::Rng;

use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::{load_trained, save_trained};
use crate::nn::{Activation, EnsembleMlp};

/// The Bradley-Terry loss of eq. 5 for segment returns `r0`, `r1` `[..., B]` and
/// targets `y0` `[B]` (y1 = 1 - y0), averaged over the batch (and members).
pub fn bt_loss(r0: &Tensor, r1: &Tensor, y0: &Tensor) -> Tensor {
    let logits = r0 - r1; // log P[0 > 1] = log sigmoid(R0 - R1)           (eq. 4)
    let log_p0 = logits.log_sigmoid();
    let log_p1 = (-&logits).log_sigmoid();
    -(y0 * log_p0 + (-y0 + 1.0) * log_p1).mean(Kind::Float)
}

/// The labelled pairs: flat segments of `seg_len` observations each.
#[derive(Debug, Clone, Default)]
pub struct PreferenceData {
    pub seg0: Vec<f32>,
    pub seg1: Vec<f32>,
    /// y0 per pair: 1 left preferred, 0 right, 0.5 equal.
    pub y0: Vec<f32>,
}

impl PreferenceData {
    pub fn len(&self) -> usize {
        self.y0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.y0.is_empty()
    }

    pub fn push(&mut self, seg0: &[f32], seg1: &[f32], y0: f32) {
        self.seg0.extend_from_slice(seg0);
        self.seg1.extend_from_slice(seg1);
        self.y0.push(y0);
    }
}

/// The labelled pairs on the model's device.
struct Labelled {
    seg0: Tensor,
    seg1: Tensor,
    y0: Tensor,
    /// y0 on the host, to count decided labels.
    targets: Vec<f32>,
}

pub struct RewardModel {
    config: RewardModelConfig,
    obs_dim: i64,
    vs: VarStore,
    /// The members, evaluated together (one batched matmul per layer).
    members: EnsembleMlp,
    /// One Adam over all members: Adam is elementwise, so this is each member's own Adam.
    opt: Adam,
}

impl RewardModel {
    pub fn new(obs_dim: usize, config: RewardModelConfig, device: Device, rng: &mut impl Rng) -> Self {
        let dims = [&[obs_dim as i64][..], &config.hidden, &[1]].concat();
        let vs = VarStore::new(device);
        let members = EnsembleMlp::new(&(vs.root() / "r"), config.ensemble as i64, &dims, Activation::LeakyRelu, Activation::Tanh, rng);
        let opt = Adam::new(&vs, config.lr);
        Self { obs_dim: obs_dim as i64, config, vs, members, opt }
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Size of the preferred latent representation f_psi(s).
    pub fn feature_dim(&self) -> i64 {
        self.members.feature_dim()
    }

    /// r_hat(s) for states `[N, obs_dim]`: the ensemble mean, `[N]`, no gradients.
    pub fn reward(&self, states: &Tensor) -> Tensor {
        tch::no_grad(|| self.members.forward_shared(states).squeeze_dim(-1).mean_dim(0, false, Kind::Float))
    }

    /// f_psi(s) (eq. 13): the ensemble mean of the last hidden layer, `[N, feature_dim]`.
    /// The mean, as the issue specifies; the members' units are not aligned,
    /// so it is a fixed mixing of their features, still a function of s that
    /// every member's r_m is built on.
    pub fn features(&self, states: &Tensor) -> Tensor {
        tch::no_grad(|| self.members.features_shared(states).mean_dim(0, false, Kind::Float))
    }

    /// f_psi in the given `form`, `[N, latent_dim(form)]`.
    pub fn latent(&self, states: &Tensor, form: LatentForm) -> Tensor {
        match form {
            LatentForm::HiddenMean => self.features(states),
            LatentForm::Contributions => tch::no_grad(|| {
                // What each hidden unit adds to its member's r_m before the tanh:
                // h_m(s)_j w_mj, every member's units side by side.
                let h = self.members.features_shared(states); // [M, N, H]
                let w = self.members.head_weights(); // [M, H]
                let c = h * w.unsqueeze(1);
                let (m, n, hd) = (c.size()[0], c.size()[1], c.size()[2]);
                c.permute([1, 0, 2]).reshape([n, m * hd])
            }),
        }
    }

    /// Size of f_psi in `form`.
    pub fn latent_dim(&self, form: LatentForm) -> i64 {
        match form {
            LatentForm::HiddenMean => self.feature_dim(),
            LatentForm::Contributions => self.config.ensemble as i64 * self.feature_dim(),
        }
    }

    /// r_hat over many states, in chunks (bounded memory).
    pub fn reward_chunked(&self, states: &Tensor, chunk: i64) -> Tensor {
        let n = states.size()[0];
        let parts: Vec<Tensor> = (0..n).step_by(chunk as usize).map(|i| self.reward(&states.narrow(0, i, chunk.min(n - i)))).collect();
        if parts.is_empty() {
            Tensor::zeros([0], (Kind::Float, self.device()))
        } else {
            Tensor::cat(&parts, 0)
        }
    }

    /// Every member's return of the same segments `[B, H, obs_dim]`: `[M, B]`.
    fn shared_returns(&self, segs: &Tensor) -> Tensor {
        let s = segs.size();
        self.members.forward_shared(&segs.reshape([s[0] * s[1], s[2]])).reshape([-1, s[0], s[1]]).sum_dim_intlist(-1, false, Kind::Float)
    }

    /// Member m's return of its own segments: `[M, B, H, obs_dim]` -> `[M, B]`.
    fn own_returns(&self, segs: &Tensor) -> Tensor {
        let s = segs.size();
        self.members.forward(&segs.reshape([s[0], s[1] * s[2], s[3]])).reshape([s[0], s[1], s[2]]).sum_dim_intlist(-1, false, Kind::Float)
    }

    /// P_m[sigma0 > sigma1] for every member: `[M, B]`, no gradients.
    pub fn preference_probs(&self, seg0: &Tensor, seg1: &Tensor) -> Tensor {
        tch::no_grad(|| (self.shared_returns(seg0) - self.shared_returns(seg1)).sigmoid())
    }

    /// Pick `n` of the candidate pairs (`[P, H, obs_dim]` each) by `how`.
    pub fn select(&self, how: QuerySelection, seg0: &Tensor, seg1: &Tensor, n: usize) -> Vec<usize> {
        let pool = seg0.size()[0] as usize;
        let n = n.min(pool);
        let score: Vec<f32> = match how {
            QuerySelection::Uniform => return (0..n).collect(),
            QuerySelection::Disagreement => {
                Vec::try_from(self.preference_probs(seg0, seg1).std_dim(0, false, false)).expect("scores")
            }
            QuerySelection::Entropy => {
                let p = self.preference_probs(seg0, seg1).mean_dim(0, false, Kind::Float).clamp(1e-6, 1.0 - 1e-6);
                let h = -(&p * p.log() + (-&p + 1.0) * (-&p + 1.0).log());
                Vec::try_from(h).expect("scores")
            }
        };
        let mut order: Vec<usize> = (0..pool).collect();
        order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
        order.truncate(n);
        order
    }

    /// Fit every member on `data` (segments of `seg_len` states): up to
    /// `max_epochs` over the labels, stopping once the mean training accuracy
    /// reaches `stop_accuracy`. Each epoch every member sees the labels once,
    /// in its own order; the members step together. `guarded` (the labels
    /// contradicted one another in an earlier fit, [`FitReport::guarded`])
    /// holds labels out and stops early on them, and an unguarded fit that
    /// cannot reach `stop_accuracy` turns guarded at once (module docs).
    pub fn fit(&mut self, data: &PreferenceData, seg_len: usize, guarded: bool, rng: &mut impl Rng) -> Result<FitReport> {
        let n = data.len();
        ensure!(n > 0, "no labelled pairs to fit the reward model on");
        let (d, h) = (self.obs_dim, seg_len as i64);
        ensure!(data.seg0.len() == n * seg_len * d as usize, "labelled segments have {} values, expected {n} x {seg_len} x {d}", data.seg0.len());
        let device = self.device();
        let to_device = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape).to_device(device);
        let labelled = Labelled {
            seg0: to_device(&data.seg0, &[n as i64, h, d]),
            seg1: to_device(&data.seg1, &[n as i64, h, d]),
            y0: to_device(&data.y0, &[n as i64]),
            targets: data.y0.clone(),
        };
        let guard = self.config.holdout > 0.0;
        if !(guarded && guard) {
            let report = self.epochs(&labelled, &(0..n as i64).collect::<Vec<_>>(), &[], rng)?;
            if !guard || report.accuracy >= self.config.stop_accuracy {
                return Ok(report);
            }
            // Contradicting labels: undo this fit, start again from fresh weights.
            *self = Self::new(d as usize, self.config.clone(), device, rng);
        }
        // Every (1 / holdout)-th label is held out, the same ones in every round.
        let held = |i: usize| (i as f64 * self.config.holdout).floor() != ((i + 1) as f64 * self.config.holdout).floor();
        let (held_out, train): (Vec<i64>, Vec<i64>) = (0..n as i64).partition(|&i| held(i as usize));
        Ok(FitReport { guarded: true, ..self.epochs(&labelled, &train, &held_out, rng)? })
    }

    /// Up to `max_epochs` over the labels `train`; with `held_out` labels,
    /// also stop after `patience` epochs without a lower held-out loss and
    /// keep the weights that had the lowest.
    fn epochs(&mut self, data: &Labelled, train: &[i64], held_out: &[i64], rng: &mut impl Rng) -> Result<FitReport> {
        let device = self.device();
        let m = self.members.members();
        let s = data.seg0.size();
        let (h, d) = (s[1], s[2]);
        let n = train.len();
        let decided = train.iter().filter(|&&i| data.targets[i as usize] != 0.5).count() as f64;
        let held_idx = Tensor::from_slice(held_out).to_device(device);
        let mut report = FitReport { labels: n + held_out.len(), held_out: held_out.len(), ..Default::default() };
        let (mut best, mut since, mut kept) = (f64::INFINITY, 0usize, None);
        let bs = self.config.batch_size;
        for epoch in 1..=self.config.max_epochs {
            let orders: Vec<Vec<i64>> = (0..m)
                .map(|_| {
                    let mut o = train.to_vec();
                    o.shuffle(rng);
                    o
                })
                .collect();
            let (mut correct, mut loss_sum, mut steps) = (0.0f64, 0.0f64, 0usize);
            for start in (0..n).step_by(bs) {
                let len = bs.min(n - start);
                let rows: Vec<i64> = orders.iter().flat_map(|o| o[start..start + len].iter().copied()).collect();
                let idx = Tensor::from_slice(&rows).to_device(device);
                let pick = |t: &Tensor| t.index_select(0, &idx).reshape([m, len as i64, h, d]);
                let y = data.y0.index_select(0, &idx).reshape([m, len as i64]);
                let (r0, r1) = (self.own_returns(&pick(&data.seg0)), self.own_returns(&pick(&data.seg1)));
                // The sum over members of each member's mean loss (eq. 5).
                let loss = bt_loss(&r0, &r1, &y) * m as f64;
                self.opt.minimise(&loss);
                loss_sum += loss.double_value(&[]) / m as f64;
                steps += 1;
                // Accuracy on decided labels: the predicted side matches the label.
                let hit = r0.gt_tensor(&r1).eq_tensor(&y.gt(0.5)).logical_and(&y.ne(0.5));
                correct += hit.sum(Kind::Float).double_value(&[]);
            }
            report.epochs = epoch;
            report.loss = loss_sum / steps.max(1) as f64;
            report.accuracy = if decided > 0.0 { correct / (decided * m as f64) } else { 1.0 };
            if held_out.is_empty() {
                if report.accuracy >= self.config.stop_accuracy {
                    break;
                }
                continue;
            }
            // Early stopping on the held-out labels (eq. 5 averaged over the members).
            let pick = |t: &Tensor| t.index_select(0, &held_idx);
            let held_loss = tch::no_grad(|| bt_loss(&self.shared_returns(&pick(&data.seg0)), &self.shared_returns(&pick(&data.seg1)), &pick(&data.y0))).double_value(&[]);
            if held_loss < best {
                (best, since) = (held_loss, 0);
                kept = Some((self.snapshot(), report.accuracy, report.loss));
            } else {
                since += 1;
            }
            if report.accuracy >= self.config.stop_accuracy || since >= self.config.patience {
                break;
            }
        }
        if let Some((weights, accuracy, loss)) = kept {
            self.restore(&weights)?;
            (report.accuracy, report.loss, report.held_out_loss) = (accuracy, loss, Some(best));
        }
        Ok(report)
    }

    /// A copy of the weights and the optimiser's state.
    fn snapshot(&self) -> HashMap<String, Tensor> {
        tch::no_grad(|| self.state("snapshot").into_iter().map(|(k, t)| (k, t.copy())).collect())
    }

    fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.load_state("snapshot", saved)
    }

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

    /// The contributions of a member's units, summed with its bias, are its
    /// output before the tanh: f_psi in that form is r_m taken apart.
    #[test]
    fn contributions_add_up_to_each_members_output() {
        let cfg = RewardModelConfig { hidden: vec![8, 8], ..Default::default() };
        let model = RewardModel::new(3, cfg, Device::Cpu, &mut ChaCha8Rng::seed_from_u64(9));
        let x = Tensor::from_slice(&[0.3f32, -0.7, 0.1, 0.9, 0.2, -0.4, -0.5, 0.5, 0.0, 0.8, -0.9, 0.6, 0.1, 0.1, -0.2]).reshape([5, 3]);
        let c = model.latent(&x, LatentForm::Contributions);
        assert_eq!((c.size(), model.latent_dim(LatentForm::Contributions)), (vec![5, 24], 24));
        let per_member = c.reshape([5, 3, 8]).sum_dim_intlist(2, false, Kind::Float).tr().unsqueeze(2); // [M, N, 1]
        let h = model.members.features_shared(&x);
        let bias = model.members.head(&h.zeros_like()).atanh();
        let out = model.members.forward_shared(&x);
        assert!((per_member + bias).tanh().allclose(&out, 1e-5, 1e-5, false), "{out}");
        assert!(model.latent(&x, LatentForm::HiddenMean).equal(&model.features(&x)));
    }

    #[test]
    fn bt_loss_and_gradient_by_hand() {
        // R0 = 2, R1 = 1, y0 = 1: loss = -log sigmoid(1) = log(1 + e^-1) = 0.313262;
        // dL/dR0 = sigmoid(1) - 1 = -0.268941, dL/dR1 = +0.268941.
        let r0 = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let r1 = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        let loss = bt_loss(&r0, &r1, &Tensor::from_slice(&[1.0f32]));
        loss.backward();
        assert!((loss.double_value(&[]) - 0.313262).abs() < 1e-5);
        assert!((r0.grad().double_value(&[0]) + 0.268941).abs() < 1e-5);
        assert!((r1.grad().double_value(&[0]) - 0.268941).abs() < 1e-5);
        // Equal (0.5): loss = -0.5 log s(1) - 0.5 log s(-1) = 0.813262; gradient sigmoid(1) - 0.5 = 0.231059.
        let r0 = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let loss = bt_loss(&r0, &Tensor::from_slice(&[1.0f32]), &Tensor::from_slice(&[0.5f32]));
        loss.backward();
        assert!((loss.double_value(&[]) - 0.813262).abs() < 1e-5);
        assert!((r0.grad().double_value(&[0]) - 0.231059).abs() < 1e-5);
    }

    /// `n` pairs of 5-state segments of 1-d states in [-1, 1], labelled by the
    /// larger sum (the true reward r(x) = x), each label flipped with probability `flip`.
    fn pairs_ranked_by_sum(n: usize, flip: f64, rng: &mut impl Rng) -> PreferenceData {
        let mut data = PreferenceData::default();
        for _ in 0..n {
            let a: Vec<f32> = (0..5).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..5).map(|_| rng.random_range(-1.0..1.0)).collect();
            let right = a.iter().sum::<f32>() > b.iter().sum::<f32>();
            let flipped = flip > 0.0 && rng.random::<f64>() < flip;
            data.push(&a, &b, if right != flipped { 1.0 } else { 0.0 });
        }
        data
    }

    fn assert_ranks_by_x(model: &RewardModel) {
        let r: Vec<f32> = Vec::try_from(model.reward(&Tensor::from_slice(&[-0.9f32, 0.0, 0.9]).reshape([3, 1]))).unwrap();
        assert!(r[0] < r[1] && r[1] < r[2], "r_hat must increase with x: {r:?}");
    }

    /// Labels from a true reward r(x) = x on 1-d states: the model learns to rank by x.
    #[test]
    fn fits_a_monotone_reward_and_stops_early() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cfg = RewardModelConfig { hidden: vec![32, 32], lr: 3e-3, max_epochs: 300, stop_accuracy: 0.93, ..Default::default() };
        let mut model = RewardModel::new(1, cfg, Device::Cpu, &mut rng);
        let data = pairs_ranked_by_sum(200, 0.0, &mut rng);
        let report = model.fit(&data, 5, false, &mut rng).unwrap();
        assert!(report.accuracy >= 0.93 && report.epochs < 300 && !report.guarded(), "{report:?}");
        assert_ranks_by_x(&model);
        assert_eq!(model.features(&Tensor::zeros([4, 1], (Kind::Float, Device::Cpu))).size(), [4, 32]);
    }

    /// One label in five flipped: no reward fits them to `stop_accuracy`, so
    /// the fit turns guarded, holds every tenth label out and stops early,
    /// and r_hat still ranks by x.
    #[test]
    fn contradicting_labels_turn_the_fit_guarded() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let cfg = RewardModelConfig { hidden: vec![32, 32], lr: 3e-3, max_epochs: 300, stop_accuracy: 0.93, ..Default::default() };
        let mut model = RewardModel::new(1, cfg, Device::Cpu, &mut rng);
        let data = pairs_ranked_by_sum(300, 0.2, &mut rng);
        let report = model.fit(&data, 5, false, &mut rng).unwrap();
        assert!(report.guarded() && report.held_out == 30 && report.labels == 300, "{report:?}");
        assert!(report.epochs < 300 && report.held_out_loss.is_some_and(f64::is_finite), "{report:?}");
        assert_ranks_by_x(&model);
        // A guarded fit stays guarded: the same labels held out, early stopping again.
        let again = model.fit(&data, 5, true, &mut rng).unwrap();
        assert!(again.held_out == 30 && again.epochs < 300, "{again:?}");
    }

    /// Too few labels to hold one out: the fit is still reported guarded, so
    /// the next round does not take the contradiction for a new one.
    #[test]
    fn a_guarded_fit_on_few_labels_holds_none_out_and_says_so() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let cfg = RewardModelConfig { hidden: vec![8], max_epochs: 20, ..Default::default() };
        let mut model = RewardModel::new(1, cfg, Device::Cpu, &mut rng);
        // Four pairs, each labelled both ways: no reward fits more than half.
        let mut data = PreferenceData::default();
        for (a, b) in [(-0.5f32, 0.5f32), (0.1, 0.9), (-0.8, -0.2), (0.3, -0.7)] {
            data.push(&[a], &[b], 1.0);
            data.push(&[a], &[b], 0.0);
        }
        let report = model.fit(&data, 1, false, &mut rng).unwrap();
        assert!(report.guarded() && report.held_out == 0 && report.held_out_loss.is_none(), "{report:?}");
    }

    #[test]
    fn selection_prefers_uncertain_pairs() {
        let model = RewardModel::new(1, RewardModelConfig { hidden: vec![8], ..Default::default() }, Device::Cpu, &mut ChaCha8Rng::seed_from_u64(4));
        // Pair 1 compares a segment with itself: P = 0.5 for every member, so the
        // highest entropy and zero disagreement.
        let seg0 = Tensor::from_slice(&[-1.0f32, 0.3, 1.0]).reshape([3, 1, 1]);
        let seg1 = Tensor::from_slice(&[1.0f32, 0.3, -1.0]).reshape([3, 1, 1]);
        assert_eq!(model.select(QuerySelection::Entropy, &seg0, &seg1, 1), vec![1]);
        assert!(!model.select(QuerySelection::Disagreement, &seg0, &seg1, 2).contains(&1));
        assert_eq!(model.select(QuerySelection::Uniform, &seg0, &seg1, 2), vec![0, 1]);
    }
}
