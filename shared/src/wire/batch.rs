//! Transition batches, actors to learner: a [`BatchHeader`] and the flat
//! payload columns of [`BatchLayout`] (the table in the module above).

use iceoryx2::prelude::ZeroCopySend;

use super::{Phase, WireError, PROTOCOL_VERSION};

/// Shapes of one kind of transition, from the env's spec, and the run's
/// skill count K (every z is below it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    pub obs_dim: u32,
    pub act_dim: u32,
    pub state_dim: u32,
    pub skills: u32,
}

impl BatchShape {
    pub fn of(spec: &crate::env::EnvSpec, skills: usize) -> Self {
        Self { obs_dim: spec.obs_dim as u32, act_dim: spec.act_dim as u32, state_dim: spec.state_dim as u32, skills: skills as u32 }
    }
}

/// The fixed part of a transition batch (the iceoryx2 user header).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("cdp::BatchHeader")]
pub struct BatchHeader {
    pub protocol: u32,
    pub actor: u32,
    /// Per-actor batch counter from 0: a gap is a lost batch.
    pub seq: u64,
    /// Version of the policy weights that chose these actions (0: random actions).
    pub policy_version: u64,
    /// Transitions in the batch.
    pub count: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub state_dim: u32,
    /// [`Phase::code`] of the phase the actor collected the batch in.
    pub phase: u32,
    /// Restarts of this actor id before this process (its episodes are new).
    pub incarnation: u32,
    /// The run's skill count K the actor was started with.
    pub skills: u32,
}

impl BatchHeader {
    pub fn new(actor: u32, seq: u64, policy_version: u64, count: u32, shape: BatchShape, phase: Phase) -> Self {
        Self {
            protocol: PROTOCOL_VERSION,
            actor,
            seq,
            policy_version,
            count,
            obs_dim: shape.obs_dim,
            act_dim: shape.act_dim,
            state_dim: shape.state_dim,
            phase: phase.code(),
            incarnation: 0,
            skills: shape.skills,
        }
    }

    /// Refuse another protocol version or other shapes, naming which.
    pub fn check(&self, shape: BatchShape) -> Result<(), WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol, expected: PROTOCOL_VERSION });
        }
        for (what, got, expected) in [
            ("obs_dim", self.obs_dim, shape.obs_dim),
            ("act_dim", self.act_dim, shape.act_dim),
            ("state_dim", self.state_dim, shape.state_dim),
            ("skills", self.skills, shape.skills),
        ] {
            if got != expected {
                return Err(WireError::Shape { what, got, expected });
            }
        }
        Ok(())
    }

    pub fn layout(&self) -> BatchLayout {
        BatchLayout { count: self.count as usize, obs: self.obs_dim as usize, act: self.act_dim as usize, state: self.state_dim as usize }
    }
}

/// Column offsets of a batch of `count` transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLayout {
    pub count: usize,
    pub obs: usize,
    pub act: usize,
    pub state: usize,
}

/// One transition as the writer hands it over.
#[derive(Debug, Clone, Copy)]
pub struct TransitionRef<'a> {
    pub episode: u64,
    pub t: u32,
    pub z: u32,
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub next_obs: &'a [f32],
    pub state: &'a [f32],
    pub reward: f32,
}

/// Where env `i` of a batch is in its episode.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeTag {
    pub episode: u64,
    pub t: u32,
    pub z: u32,
}

impl<'a> TransitionRef<'a> {
    /// Env `i`'s transition of one [`crate::env::VecEnv::step`]: it acted
    /// `actions` on `obs` (flat over the batch) and `out` holds the result.
    pub fn of_step(spec: &crate::env::EnvSpec, i: usize, tag: EpisodeTag, obs: &'a [f32], actions: &'a [f32], out: &'a crate::env::StepBatch) -> Self {
        let (d, a, sd) = (spec.obs_dim, spec.act_dim, spec.state_dim);
        Self {
            episode: tag.episode,
            t: tag.t,
            z: tag.z,
            obs: &obs[i * d..(i + 1) * d],
            action: &actions[i * a..(i + 1) * a],
            next_obs: &out.next_obs[i * d..(i + 1) * d],
            state: &out.state[i * sd..(i + 1) * sd],
            reward: out.reward[i],
        }
    }
}

impl BatchLayout {
    /// The layout of `count` transitions of an env of shapes `spec`.
    pub fn of(count: usize, spec: &crate::env::EnvSpec) -> Self {
        Self { count, obs: spec.obs_dim, act: spec.act_dim, state: spec.state_dim }
    }

    /// The layout of one run's batches: every actor's, the learner's, the
    /// bridge's and the replayer's (`runtime.batch_transitions()` transitions).
    pub fn for_run(runtime: &crate::runtime::RuntimeConfig, spec: &crate::env::EnvSpec) -> Self {
        Self::of(runtime.batch_transitions(), spec)
    }

    fn offsets(&self) -> [usize; 8] {
        let n = self.count;
        let t = 2 * n;
        let z = t + n;
        let obs = z + n;
        let act = obs + n * self.obs;
        let next = act + n * self.act;
        let state = next + n * self.obs;
        let reward = state + n * self.state;
        [0, t, z, obs, act, next, state, reward]
    }

    /// Payload length in f32 words.
    pub fn words(&self) -> usize {
        self.offsets()[7] + self.count
    }

    /// Write `transitions` (exactly `count` of them, each of the layout's
    /// shapes) into `out` (exactly [`BatchLayout::words`] long).
    pub fn write<'a>(&self, out: &mut [f32], transitions: impl ExactSizeIterator<Item = TransitionRef<'a>>) -> Result<(), WireError> {
        if transitions.len() != self.count {
            return Err(WireError::Shape { what: "transition count", got: transitions.len() as u32, expected: self.count as u32 });
        }
        for (i, tr) in transitions.enumerate() {
            self.write_row(out, i, &tr)?;
        }
        Ok(())
    }

    /// Write transition `i` in place into `out` (exactly [`BatchLayout::words`] long).
    pub fn write_row(&self, out: &mut [f32], i: usize, tr: &TransitionRef) -> Result<(), WireError> {
        if out.len() != self.words() {
            return Err(WireError::Length { got: out.len(), expected: self.words() });
        }
        if i >= self.count {
            return Err(WireError::Shape { what: "transition index", got: i as u32, expected: self.count as u32 });
        }
        for (what, got, expected) in [("obs length", tr.obs.len(), self.obs), ("action length", tr.action.len(), self.act), ("next_obs length", tr.next_obs.len(), self.obs), ("state length", tr.state.len(), self.state)] {
            if got != expected {
                return Err(WireError::Shape { what, got: got as u32, expected: expected as u32 });
            }
        }
        let [_, t0, z0, o0, a0, n0, s0, r0] = self.offsets();
        out[2 * i] = f32::from_bits(tr.episode as u32);
        out[2 * i + 1] = f32::from_bits((tr.episode >> 32) as u32);
        out[t0 + i] = f32::from_bits(tr.t);
        out[z0 + i] = f32::from_bits(tr.z);
        out[o0 + i * self.obs..o0 + (i + 1) * self.obs].copy_from_slice(tr.obs);
        out[a0 + i * self.act..a0 + (i + 1) * self.act].copy_from_slice(tr.action);
        out[n0 + i * self.obs..n0 + (i + 1) * self.obs].copy_from_slice(tr.next_obs);
        out[s0 + i * self.state..s0 + (i + 1) * self.state].copy_from_slice(tr.state);
        out[r0 + i] = tr.reward;
        Ok(())
    }

    /// Read transition `i` of a payload written by [`BatchLayout::write`], in place.
    pub fn read<'a>(&self, payload: &'a [f32], i: usize) -> Result<TransitionRef<'a>, WireError> {
        if payload.len() != self.words() {
            return Err(WireError::Length { got: payload.len(), expected: self.words() });
        }
        if i >= self.count {
            return Err(WireError::Shape { what: "transition index", got: i as u32, expected: self.count as u32 });
        }
        let [_, t0, z0, o0, a0, n0, s0, r0] = self.offsets();
        let lo = u64::from(payload[2 * i].to_bits());
        let hi = u64::from(payload[2 * i + 1].to_bits());
        Ok(TransitionRef {
            episode: lo | (hi << 32),
            t: payload[t0 + i].to_bits(),
            z: payload[z0 + i].to_bits(),
            obs: &payload[o0 + i * self.obs..o0 + (i + 1) * self.obs],
            action: &payload[a0 + i * self.act..a0 + (i + 1) * self.act],
            next_obs: &payload[n0 + i * self.obs..n0 + (i + 1) * self.obs],
            state: &payload[s0 + i * self.state..s0 + (i + 1) * self.state],
            reward: payload[r0 + i],
        })
    }
}

/// The payload columns of a batch of n transitions, in order (the table above).
pub const BATCH_COLUMNS: &[(&str, &str)] = &[
    ("episode", "2n words: episode id, u64 as two f32 bit patterns, low word first"),
    ("t", "n words: step in episode, u32 bits"),
    ("z", "n words: skill, u32 bits"),
    ("obs", "n * obs_dim f32: s"),
    ("action", "n * act_dim f32: a"),
    ("next_obs", "n * obs_dim f32: s'"),
    ("state", "n * state_dim f32: full env state after the step"),
    ("reward", "n f32: the env's true reward"),
];
