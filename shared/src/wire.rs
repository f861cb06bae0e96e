//! What travels between the processes, and its exact binary layout.
//!
//! A transition batch is one fixed [`BatchHeader`] and a flat `f32` payload
//! laid out in columns, so an actor writes it in place into a loaned
//! shared-memory slice and the learner reads it in place, without any
//! serialisation of the bulk arrays:
//!
//! ```text
//! words                      column
//! [0, 2n)                    episode id, u64 as two f32 bit patterns (low word first)
//! [2n, 3n)                   step in episode t, u32 bits
//! [3n, 4n)                   skill z, u32 bits
//! next n * obs_dim           s
//! next n * act_dim           a
//! next n * obs_dim           s'
//! next n * state_dim         full env state after the step
//! next n                     true reward
//! ```
//!
//! Integers travel as bit patterns (`f32::from_bits`), never as numbers, so
//! they are exact. A batch whose header names another protocol version or
//! other shapes is refused with an error that says which ([`BatchHeader::check`]).

use std::fmt;

/// Version of every message layout in this module; bump on any change.
pub const PROTOCOL_VERSION: u32 = 1;

/// Shapes of one kind of transition, from the env's spec.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    pub obs_dim: u32,
    pub act_dim: u32,
    pub state_dim: u32,
}

/// The fixed part of a transition batch (the iceoryx2 user header).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchHeader {
    pub protocol: u32,
    pub actor: u32,
    /// Per-actor batch counter from 0: a gap is a lost batch.
    pub seq: u64,
    /// Version of the policy weights that chose these actions.
    pub policy_version: u64,
    /// Transitions in the batch.
    pub count: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub state_dim: u32,
}

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    Protocol { got: u32, expected: u32 },
    Shape { what: &'static str, got: u32, expected: u32 },
    Length { got: usize, expected: usize },
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Protocol { got, expected } => write!(f, "message of protocol version {got}, this build speaks {expected}"),
            Self::Shape { what, got, expected } => write!(f, "message with {what} {got}, expected {expected}"),
            Self::Length { got, expected } => write!(f, "payload of {got} words, the header implies {expected}"),
        }
    }
}

impl std::error::Error for WireError {}

impl BatchHeader {
    pub fn new(actor: u32, seq: u64, policy_version: u64, count: u32, shape: BatchShape) -> Self {
        Self { protocol: PROTOCOL_VERSION, actor, seq, policy_version, count, obs_dim: shape.obs_dim, act_dim: shape.act_dim, state_dim: shape.state_dim }
    }

    /// Refuse another protocol version or other shapes, naming which.
    pub fn check(&self, shape: BatchShape) -> Result<(), WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol, expected: PROTOCOL_VERSION });
        }
        for (what, got, expected) in [("obs_dim", self.obs_dim, shape.obs_dim), ("act_dim", self.act_dim, shape.act_dim), ("state_dim", self.state_dim, shape.state_dim)] {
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

impl BatchLayout {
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
        if out.len() != self.words() {
            return Err(WireError::Length { got: out.len(), expected: self.words() });
        }
        if transitions.len() != self.count {
            return Err(WireError::Shape { what: "transition count", got: transitions.len() as u32, expected: self.count as u32 });
        }
        let [_, t0, z0, o0, a0, n0, s0, r0] = self.offsets();
        for (i, tr) in transitions.enumerate() {
            for (what, got, expected) in [("obs length", tr.obs.len(), self.obs), ("action length", tr.action.len(), self.act), ("next_obs length", tr.next_obs.len(), self.obs), ("state length", tr.state.len(), self.state)] {
                if got != expected {
                    return Err(WireError::Shape { what, got: got as u32, expected: expected as u32 });
                }
            }
            out[2 * i] = f32::from_bits(tr.episode as u32);
            out[2 * i + 1] = f32::from_bits((tr.episode >> 32) as u32);
            out[t0 + i] = f32::from_bits(tr.t);
            out[z0 + i] = f32::from_bits(tr.z);
            out[o0 + i * self.obs..o0 + (i + 1) * self.obs].copy_from_slice(tr.obs);
            out[a0 + i * self.act..a0 + (i + 1) * self.act].copy_from_slice(tr.action);
            out[n0 + i * self.obs..n0 + (i + 1) * self.obs].copy_from_slice(tr.next_obs);
            out[s0 + i * self.state..s0 + (i + 1) * self.state].copy_from_slice(tr.state);
            out[r0 + i] = tr.reward;
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_round_trip_exactly_and_bad_headers_are_named() {
        let shape = BatchShape { obs_dim: 2, act_dim: 1, state_dim: 3 };
        let header = BatchHeader::new(3, 7, 11, 2, shape);
        let layout = header.layout();
        assert_eq!(layout.words(), 2 * 4 + 2 * (2 + 1 + 2 + 3 + 1));
        let ep = [u64::MAX - 5, 1 << 40];
        let trs = [
            TransitionRef { episode: ep[0], t: 99, z: 9, obs: &[0.5, -0.5], action: &[1.0], next_obs: &[0.55, -0.5], state: &[1.0, 2.0, 3.0], reward: -0.25 },
            TransitionRef { episode: ep[1], t: 0, z: 0, obs: &[f32::NAN, 0.0], action: &[-1.0], next_obs: &[0.0, 0.1], state: &[4.0, 5.0, 6.0], reward: 7.0 },
        ];
        let mut payload = vec![0.0; layout.words()];
        layout.write(&mut payload, trs.iter().copied()).unwrap();
        for (i, tr) in trs.iter().enumerate() {
            let back = layout.read(&payload, i).unwrap();
            assert_eq!((back.episode, back.t, back.z, back.reward), (tr.episode, tr.t, tr.z, tr.reward));
            assert_eq!((back.action, back.next_obs, back.state), (tr.action, tr.next_obs, tr.state));
            assert_eq!(back.obs[1], tr.obs[1]);
        }
        assert!(layout.read(&payload, 1).unwrap().obs[0].is_nan());
        assert!(header.check(shape).is_ok());
        let old = BatchHeader { protocol: 0, ..header };
        assert_eq!(old.check(shape).unwrap_err().to_string(), "message of protocol version 0, this build speaks 1");
        let other = BatchShape { obs_dim: 17, ..shape };
        assert_eq!(header.check(other).unwrap_err().to_string(), "message with obs_dim 2, expected 17");
        assert!(layout.read(&payload[1..], 0).unwrap_err().to_string().contains("payload of"));
        let short = TransitionRef { obs: &[0.0], ..trs[0] };
        assert!(layout.write(&mut payload, [short, trs[1]].into_iter()).unwrap_err().to_string().contains("obs length 1"));
    }
}
