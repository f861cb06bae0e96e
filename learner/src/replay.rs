//! The replay buffer, laid out by episode, with no stored intrinsic rewards.
//!
//! Storage is a ring of episode *slots*, each `episode_len` steps long. A
//! transition `(s, a, s', z)` of episode e at step t lands in e's slot at row
//! t, so an episode's states are contiguous: preference segments are slices
//! of one slot, and nothing depends on how actors interleave their envs.
//! Only s_0 is kept per slot; s_t for t > 0 is s'_{t-1}.
//!
//! Rewards are not stored. The learner computes every batch's reward from the
//! current models when it samples the batch (paper eq. 12 or 3), so a reward
//! can never be stale or belong to another row: the reference code's
//! relabelling defect (rewards stored at collection time, stale once the models change) has nowhere to live. What is stored besides
//! the transition is the env's true reward and full state, which only the
//! teachers and the metrics read.

use anyhow::{bail, ensure, Result};
use rand::Rng;
use tch::{Device, Kind, Tensor};

/// Sizes of the buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayShape {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub state_dim: usize,
    pub episode_len: usize,
    /// Episodes held; the oldest is overwritten when a new one starts.
    pub slots: usize,
}

/// One transition as an actor reports it: the wire type itself, so a batch
/// read in place from shared memory goes into the buffer without a copy in between.
pub use cdp_shared::wire::TransitionRef as Transition;

/// A sampled minibatch, on the learner's device. `z` is `[B]` int64.
pub struct ReplayBatch {
    pub obs: Tensor,
    pub action: Tensor,
    pub next_obs: Tensor,
    pub z: Tensor,
    /// Flat row index of each sample (`slot * episode_len + t`), for tests and diagnostics.
    pub rows: Vec<usize>,
}

/// A contiguous piece of one stored episode: states s'_start .. s'_{start+len-1}.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SegmentRef {
    pub slot: usize,
    pub start: usize,
    pub len: usize,
}

pub struct Replay {
    shape: ReplayShape,
    obs0: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    state: Vec<f32>,
    true_reward: Vec<f32>,
    z: Vec<usize>,
    /// Steps written into each slot.
    len: Vec<usize>,
    /// Episode id held by each slot, if any.
    episode: Vec<Option<u64>>,
    /// Where the next new episode goes.
    next_slot: usize,
    transitions: u64,
}

impl ReplayShape {
    /// Rows the buffer holds: `slots * episode_len` (the range of row indices).
    pub fn rows(&self) -> usize {
        self.slots * self.episode_len
    }
}

impl Replay {
    pub fn new(shape: ReplayShape) -> Self {
        let rows = shape.slots * shape.episode_len;
        Self {
            shape,
            obs0: vec![0.0; shape.slots * shape.obs_dim],
            next_obs: vec![0.0; rows * shape.obs_dim],
            action: vec![0.0; rows * shape.act_dim],
            state: vec![0.0; rows * shape.state_dim],
            true_reward: vec![0.0; rows],
            z: vec![0; shape.slots],
            len: vec![0; shape.slots],
            episode: vec![None; shape.slots],
            next_slot: 0,
            transitions: 0,
        }
    }

    pub fn shape(&self) -> ReplayShape {
        self.shape
    }

    /// Transitions ever added.
    pub fn transitions_added(&self) -> u64 {
        self.transitions
    }

    /// Transitions currently held.
    pub fn len(&self) -> usize {
        self.len.iter().sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn slot_of(&self, episode: u64) -> Option<usize> {
        // The slots an open episode can be in are few (one per env); search from the newest.
        (0..self.shape.slots)
            .map(|k| (self.next_slot + self.shape.slots - 1 - k) % self.shape.slots)
            .find(|&s| self.episode[s] == Some(episode))
    }

    /// Whether `tr` would be stored: it starts an episode, or follows its
    /// episode's stored steps with the same skill.
    pub fn follows(&self, tr: &Transition) -> bool {
        tr.t == 0 || self.slot_of(tr.episode).is_some_and(|s| self.len[s] == tr.t as usize && self.z[s] == tr.z as usize)
    }

    /// Store one transition. Step 0 of an episode takes a fresh slot (the
    /// oldest); every later step must follow the previous one of its episode.
    /// Returns the row written (none when the episode's start is gone).
    pub fn push(&mut self, tr: &Transition) -> Result<Option<usize>> {
        let sh = self.shape;
        let (t, z) = (tr.t as usize, tr.z as usize);
        ensure!(tr.obs.len() == sh.obs_dim && tr.next_obs.len() == sh.obs_dim, "transition observation has {} / {} values, expected {}", tr.obs.len(), tr.next_obs.len(), sh.obs_dim);
        ensure!(tr.action.len() == sh.act_dim, "transition action has {} values, expected {}", tr.action.len(), sh.act_dim);
        ensure!(tr.state.len() == sh.state_dim, "transition state has {} values, expected {}", tr.state.len(), sh.state_dim);
        ensure!(t < sh.episode_len, "step {} of episode {} is past the episode length {}", t, tr.episode, sh.episode_len);
        let slot = if t == 0 {
            let s = self.next_slot;
            self.next_slot = (s + 1) % sh.slots;
            self.episode[s] = Some(tr.episode);
            self.len[s] = 0;
            self.z[s] = z;
            self.obs0[s * sh.obs_dim..(s + 1) * sh.obs_dim].copy_from_slice(tr.obs);
            s
        } else {
            match self.slot_of(tr.episode) {
                Some(s) if self.len[s] == t && self.z[s] == z => s,
                Some(s) => bail!(
                    "episode {} step {} (skill {}) does not follow its stored {} steps (skill {})",
                    tr.episode, t, z, self.len[s], self.z[s]
                ),
                // Its start was overwritten (buffer smaller than the envs in flight) or never seen: drop it.
                None => return Ok(None),
            }
        };
        let row = slot * sh.episode_len + t;
        self.next_obs[row * sh.obs_dim..(row + 1) * sh.obs_dim].copy_from_slice(tr.next_obs);
        self.action[row * sh.act_dim..(row + 1) * sh.act_dim].copy_from_slice(tr.action);
        self.state[row * sh.state_dim..(row + 1) * sh.state_dim].copy_from_slice(tr.state);
        self.true_reward[row] = tr.reward;
        self.len[slot] = t + 1;
        self.transitions += 1;
        Ok(Some(row))
    }

    /// Every stored row, slot by slot.
    pub fn stored_rows(&self) -> Vec<usize> {
        let l = self.shape.episode_len;
        (0..self.shape.slots).flat_map(|slot| (0..self.len[slot]).map(move |t| slot * l + t)).collect()
    }

    /// The env's true reward of each row in `rows` (`[len]`).
    pub fn true_rewards_at(&self, rows: &[usize], device: Device) -> Tensor {
        let r: Vec<f32> = rows.iter().map(|&row| self.true_reward[row]).collect();
        Tensor::from_slice(&r).to_device(device)
    }

    /// The skill z of each row in `rows` (`[len]` int64).
    pub fn skills_at(&self, rows: &[usize], device: Device) -> Tensor {
        let z: Vec<i64> = rows.iter().map(|&r| self.z[r / self.shape.episode_len] as i64).collect();
        Tensor::from_slice(&z).to_device(device)
    }

    /// The observation s_t of a stored row.
    fn obs_row(&self, row: usize) -> &[f32] {
        let (sh, slot, t) = (self.shape, row / self.shape.episode_len, row % self.shape.episode_len);
        if t == 0 {
            &self.obs0[slot * sh.obs_dim..(slot + 1) * sh.obs_dim]
        } else {
            &self.next_obs[(row - 1) * sh.obs_dim..row * sh.obs_dim]
        }
    }

    /// `n` rows drawn uniformly from the stored transitions.
    pub fn sample_rows(&self, rng: &mut impl Rng, n: usize) -> Result<Vec<usize>> {
        let held = self.len();
        ensure!(held > 0, "cannot sample from an empty replay buffer");
        let occupied: Vec<usize> = (0..self.shape.slots).filter(|&s| self.len[s] > 0).collect();
        let l = self.shape.episode_len;
        let mut rows = Vec::with_capacity(n);
        // Rejection sampling over (slot, t): uniform over stored rows; only the
        // few episodes still being filled ever reject.
        while rows.len() < n {
            let slot = occupied[rng.random_range(0..occupied.len())];
            let t = rng.random_range(0..l);
            if t < self.len[slot] {
                rows.push(slot * l + t);
            }
        }
        Ok(rows)
    }

    /// The transitions at `rows`, as tensors on `device`.
    pub fn gather(&self, rows: &[usize], device: Device) -> ReplayBatch {
        let sh = self.shape;
        let b = rows.len() as i64;
        let mut obs = Vec::with_capacity(rows.len() * sh.obs_dim);
        let mut next_obs = Vec::with_capacity(rows.len() * sh.obs_dim);
        let mut action = Vec::with_capacity(rows.len() * sh.act_dim);
        let mut z = Vec::with_capacity(rows.len());
        for &row in rows {
            obs.extend_from_slice(self.obs_row(row));
            next_obs.extend_from_slice(&self.next_obs[row * sh.obs_dim..(row + 1) * sh.obs_dim]);
            action.extend_from_slice(&self.action[row * sh.act_dim..(row + 1) * sh.act_dim]);
            z.push(self.z[row / sh.episode_len] as i64);
        }
        let t = |v: &[f32], d: usize| Tensor::from_slice(v).reshape([b, d as i64]).to_device(device);
        ReplayBatch {
            obs: t(&obs, sh.obs_dim),
            action: t(&action, sh.act_dim),
            next_obs: t(&next_obs, sh.obs_dim),
            z: Tensor::from_slice(&z).to_device(device),
            rows: rows.to_vec(),
        }
    }

    /// Sample and gather `n` transitions.
    pub fn sample(&self, rng: &mut impl Rng, n: usize, device: Device) -> Result<ReplayBatch> {
        Ok(self.gather(&self.sample_rows(rng, n)?, device))
    }

    /// Every stored successor state s' (`[N, obs_dim]`, on `device`) with its
    /// row index: the states the preferred region is estimated over.
    pub fn all_next_obs(&self, device: Device) -> (Tensor, Vec<usize>) {
        let sh = self.shape;
        let mut rows = Vec::with_capacity(self.len());
        let mut v = Vec::with_capacity(self.len() * sh.obs_dim);
        for slot in 0..sh.slots {
            for t in 0..self.len[slot] {
                let row = slot * sh.episode_len + t;
                rows.push(row);
                v.extend_from_slice(&self.next_obs[row * sh.obs_dim..(row + 1) * sh.obs_dim]);
            }
        }
        let n = rows.len() as i64;
        (Tensor::from_slice(&v).reshape([n, sh.obs_dim as i64]).to_device(device), rows)
    }

    /// The successor states at `rows` (`[len, obs_dim]`).
    pub fn next_obs_at(&self, rows: &[usize], device: Device) -> Tensor {
        let d = self.shape.obs_dim;
        let mut v = Vec::with_capacity(rows.len() * d);
        for &row in rows {
            v.extend_from_slice(&self.next_obs[row * d..(row + 1) * d]);
        }
        Tensor::from_slice(&v).reshape([rows.len() as i64, d as i64]).to_device(device)
    }

    /// A uniformly chosen segment of `len` steps inside one stored episode,
    /// or None when no episode has that many steps yet.
    pub fn sample_segment(&self, rng: &mut impl Rng, len: usize) -> Option<SegmentRef> {
        let long: Vec<usize> = (0..self.shape.slots).filter(|&s| self.len[s] >= len).collect();
        if long.is_empty() || len == 0 {
            return None;
        }
        let slot = long[rng.random_range(0..long.len())];
        let start = rng.random_range(0..=self.len[slot] - len);
        Some(SegmentRef { slot, start, len })
    }

    fn segment_rows(&self, seg: SegmentRef) -> std::ops::Range<usize> {
        let first = seg.slot * self.shape.episode_len + seg.start;
        first..first + seg.len
    }

    /// The segment's successor states, flat `len * obs_dim`.
    pub fn segment_obs(&self, seg: SegmentRef) -> &[f32] {
        let r = self.segment_rows(seg);
        &self.next_obs[r.start * self.shape.obs_dim..r.end * self.shape.obs_dim]
    }

    /// The segment's full env states, flat `len * state_dim`.
    pub fn segment_states(&self, seg: SegmentRef) -> &[f32] {
        let r = self.segment_rows(seg);
        &self.state[r.start * self.shape.state_dim..r.end * self.shape.state_dim]
    }

    /// The segment's true rewards.
    pub fn segment_true_rewards(&self, seg: SegmentRef) -> &[f32] {
        &self.true_reward[self.segment_rows(seg)]
    }

    /// The raw arrays and counters, for a checkpoint (CPU tensors).
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let f = |v: &[f32]| Tensor::from_slice(v);
        let i = |v: Vec<i64>| Tensor::from_slice(&v);
        vec![
            (format!("{prefix}.obs0"), f(&self.obs0)),
            (format!("{prefix}.next_obs"), f(&self.next_obs)),
            (format!("{prefix}.action"), f(&self.action)),
            (format!("{prefix}.state"), f(&self.state)),
            (format!("{prefix}.true_reward"), f(&self.true_reward)),
            (format!("{prefix}.z"), i(self.z.iter().map(|&z| z as i64).collect())),
            (format!("{prefix}.len"), i(self.len.iter().map(|&l| l as i64).collect())),
            (format!("{prefix}.episode"), i(self.episode.iter().map(|e| e.map_or(-1, |e| e as i64)).collect())),
            (format!("{prefix}.counters"), i(vec![self.next_slot as i64, self.transitions as i64])),
        ]
    }

    pub fn load_state(&mut self, prefix: &str, saved: &std::collections::HashMap<String, Tensor>) -> Result<()> {
        use crate::checkpoint::get;
        let floats = |name: &str, dst: &mut Vec<f32>| -> Result<()> {
            let v: Vec<f32> = Vec::try_from(get(saved, &format!("{prefix}.{name}"))?.to_kind(Kind::Float))?;
            ensure!(v.len() == dst.len(), "checkpoint {prefix}.{name} has {} values, the buffer {}", v.len(), dst.len());
            *dst = v;
            Ok(())
        };
        let ints = |name: &str, n: usize| -> Result<Vec<i64>> {
            let v: Vec<i64> = Vec::try_from(get(saved, &format!("{prefix}.{name}"))?)?;
            ensure!(v.len() == n, "checkpoint {prefix}.{name} has {} values, expected {n}", v.len());
            Ok(v)
        };
        floats("obs0", &mut self.obs0)?;
        floats("next_obs", &mut self.next_obs)?;
        floats("action", &mut self.action)?;
        floats("state", &mut self.state)?;
        floats("true_reward", &mut self.true_reward)?;
        let slots = self.shape.slots;
        self.z = ints("z", slots)?.into_iter().map(|z| z as usize).collect();
        self.len = ints("len", slots)?.into_iter().map(|l| l as usize).collect();
        self.episode = ints("episode", slots)?.into_iter().map(|e| (e >= 0).then_some(e as u64)).collect();
        let c = ints("counters", 2)?;
        self.next_slot = c[0] as usize;
        self.transitions = c[1] as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn shape() -> ReplayShape {
        ReplayShape { obs_dim: 2, act_dim: 1, state_dim: 2, episode_len: 4, slots: 3 }
    }

    /// Episode e, step t: obs (e, t), next obs (e, t + 1), action t, reward 10e + t.
    fn push_episode(r: &mut Replay, e: u64, steps: usize) {
        for t in 0..steps {
            let (o, n) = ([e as f32, t as f32], [e as f32, (t + 1) as f32]);
            r.push(&Transition { episode: e, t: t as u32, z: e as u32 % 2, obs: &o, action: &[t as f32], next_obs: &n, state: &n, reward: (10 * e as usize + t) as f32 }).unwrap();
        }
    }

    #[test]
    fn rows_keep_their_own_transition() {
        let mut r = Replay::new(shape());
        push_episode(&mut r, 1, 4);
        push_episode(&mut r, 2, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let b = r.sample(&mut rng, 64, Device::Cpu).unwrap();
        let obs: Vec<Vec<f32>> = Vec::try_from(&b.obs).unwrap();
        let next: Vec<Vec<f32>> = Vec::try_from(&b.next_obs).unwrap();
        let act: Vec<Vec<f32>> = Vec::try_from(&b.action).unwrap();
        let z: Vec<i64> = Vec::try_from(&b.z).unwrap();
        for i in 0..64 {
            let (e, t) = (obs[i][0], obs[i][1]);
            assert_eq!(next[i], vec![e, t + 1.0], "s' follows s in row {i}");
            assert_eq!(act[i], vec![t], "action of row {i}");
            assert_eq!(z[i], e as i64 % 2, "skill of row {i}");
            assert!(e != 2.0 || t < 3.0, "unwritten step sampled");
        }
        assert_eq!(r.len(), 7);
    }

    #[test]
    fn old_episodes_are_overwritten_and_segments_stay_inside_one() {
        let mut r = Replay::new(shape());
        for e in 0..5 {
            push_episode(&mut r, e, 4);
        }
        assert_eq!((r.len(), r.transitions_added()), (12, 20));
        let (all, _) = r.all_next_obs(Device::Cpu);
        let episodes: Vec<f32> = Vec::try_from(all.select(1, 0)).unwrap();
        assert!(episodes.iter().all(|&e| e >= 2.0), "episodes 0 and 1 were evicted: {episodes:?}");
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..50 {
            let seg = r.sample_segment(&mut rng, 3).unwrap();
            let s = r.segment_obs(seg);
            assert!(s.chunks(2).all(|p| p[0] == s[0]), "one episode per segment: {s:?}");
            let rw = r.segment_true_rewards(seg);
            assert_eq!(rw[1] - rw[0], 1.0);
        }
        assert!(r.sample_segment(&mut rng, 5).is_none());
    }

    #[test]
    fn out_of_order_steps_are_refused() {
        let mut r = Replay::new(shape());
        push_episode(&mut r, 1, 2);
        let o = [0.0, 0.0];
        let err = r
            .push(&Transition { episode: 1, t: 3, z: 1, obs: &o, action: &[0.0], next_obs: &o, state: &o, reward: 0.0 })
            .unwrap_err()
            .to_string();
        assert!(err.contains("episode 1 step 3") && err.contains("stored 2 steps"), "{err}");
        let err = r
            .push(&Transition { episode: 9, t: 0, z: 0, obs: &[0.0], action: &[0.0], next_obs: &o, state: &o, reward: 0.0 })
            .unwrap_err()
            .to_string();
        assert!(err.contains("1 / 2 values"), "{err}");
    }

    #[test]
    fn checkpoint_round_trip() {
        let mut r = Replay::new(shape());
        push_episode(&mut r, 1, 4);
        push_episode(&mut r, 2, 2);
        let saved = r.state_tensors("replay").into_iter().collect();
        let mut back = Replay::new(shape());
        back.load_state("replay", &saved).unwrap();
        push_episode(&mut r, 3, 1);
        push_episode(&mut back, 3, 1);
        assert_eq!((back.len(), back.transitions_added()), (r.len(), r.transitions_added()));
        assert_eq!(back.next_obs, r.next_obs);
    }
}
