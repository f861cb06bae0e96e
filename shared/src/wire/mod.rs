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
//!
//! Policy weights travel the same way: a [`PolicyHeader`] and the flat weights
//! in the order of [`PolicyShape`]. The small messages (control, queries,
//! answers, status) are `serde` types encoded with bincode ([`encode`], [`decode`]),
//! each inside an [`Envelope`] carrying the protocol version.
//!
//! The module holds every type that crosses a process, one file per kind:
//! [`batch`] (transition batches), [`policy`] (policy weights), [`messages`]
//! (control, queries, answers, status), [`events`] (the record's events) and
//! [`log_record`] (the headers' layout in a run log).

use std::fmt;

use serde::{de::DeserializeOwned, Deserialize, Serialize};
use schemars::JsonSchema;

pub mod batch;
pub mod events;
pub mod log_record;
pub mod messages;
pub mod policy;

pub use batch::*;
pub use events::*;
pub use log_record::*;
pub use messages::*;
pub use policy::*;

/// Version of every message layout in this module; bump on any change.
pub const PROTOCOL_VERSION: u32 = 11;

/// Where a run is; the learner decides, the actors follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Exploration,
    SkillLearning,
    Evaluation,
}

impl Phase {
    /// The phase's number in a binary header.
    pub fn code(self) -> u32 {
        match self {
            Self::Exploration => 0,
            Self::SkillLearning => 1,
            Self::Evaluation => 2,
        }
    }

    pub fn from_code(code: u32) -> Result<Self, WireError> {
        match code {
            0 => Ok(Self::Exploration),
            1 => Ok(Self::SkillLearning),
            2 => Ok(Self::Evaluation),
            _ => Err(WireError::Shape { what: "phase code", got: code, expected: 2 }),
        }
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Exploration => "exploration",
            Self::SkillLearning => "skill learning",
            Self::Evaluation => "evaluation",
        })
    }
}

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    Protocol { got: u32, expected: u32 },
    Shape { what: &'static str, got: u32, expected: u32 },
    Length { got: usize, expected: usize },
    Checksum { got: u64, expected: u64 },
    Decode(String),
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Protocol { got, expected } => write!(f, "message of protocol version {got}, this build speaks {expected}"),
            Self::Shape { what, got, expected } => write!(f, "message with {what} {got}, expected {expected}"),
            Self::Length { got, expected } => write!(f, "payload of {got} words, the header implies {expected}"),
            Self::Checksum { got, expected } => write!(f, "weights with checksum {got:#018x}, the header says {expected:#018x}"),
            Self::Decode(why) => write!(f, "undecodable message: {why}"),
        }
    }
}

impl std::error::Error for WireError {}

impl WireError {
    /// A short name of the cause, for counting refusals by reason.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::Protocol { .. } => "protocol",
            Self::Shape { what, .. } => what,
            Self::Length { .. } => "length",
            Self::Checksum { .. } => "checksum",
            Self::Decode(_) => "decode",
        }
    }
}

/// A small message with the protocol version it was written in.
#[derive(Debug, Serialize, Deserialize)]
struct Envelope<T> {
    protocol: u32,
    body: T,
}

/// Encode a small message (control, query, answer, status) with its protocol version.
pub fn encode<T: Serialize>(body: &T) -> Vec<u8> {
    bincode::serde::encode_to_vec(Envelope { protocol: PROTOCOL_VERSION, body }, bincode::config::standard())
        .expect("encoding a message into memory cannot fail")
}

/// Decode a message written by [`encode`]; another protocol version or bytes
/// that are not a `T` are an error saying so.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    // The version is the first field: read it alone first, so a message of
    // another version is named as such rather than as garbage.
    let (protocol, _): (u32, usize) =
        bincode::serde::decode_from_slice(bytes, bincode::config::standard()).map_err(|e| WireError::Decode(e.to_string()))?;
    if protocol != PROTOCOL_VERSION {
        return Err(WireError::Protocol { got: protocol, expected: PROTOCOL_VERSION });
    }
    let (env, used): (Envelope<T>, usize) =
        bincode::serde::decode_from_slice(bytes, bincode::config::standard()).map_err(|e| WireError::Decode(e.to_string()))?;
    if used != bytes.len() {
        return Err(WireError::Decode(format!("{} trailing bytes after the message", bytes.len() - used)));
    }
    Ok(env.body)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_bytes(fields: &[(&str, &str)]) -> usize {
        assert!(fields.iter().all(|(_, t)| ["u32", "u64", "f32", "u32[8]"].contains(t)), "{fields:?}");
        fields.iter().map(|(_, t)| log_field_bytes(t)).sum()
    }

    #[test]
    fn log_records_round_trip_and_match_their_field_lists() {
        assert_eq!(field_bytes(BatchHeader::FIELDS), BatchHeader::BYTES);
        assert_eq!(field_bytes(PolicyHeader::FIELDS), PolicyHeader::BYTES);
        let mut b = BatchHeader::new(3, u64::MAX - 1, 9, 2, BatchShape { obs_dim: 2, act_dim: 1, state_dim: 3, skills: 7 }, Phase::Evaluation);
        b.incarnation = 4;
        let rec = b.record(&[1.5, -2.0]);
        assert_eq!(rec.len(), BatchHeader::BYTES + 8);
        // The documented offsets: seq at 8, incarnation then skills last.
        assert_eq!(u64::from_le_bytes(rec[8..16].try_into().unwrap()), u64::MAX - 1);
        assert_eq!(u32::from_le_bytes(rec[44..48].try_into().unwrap()), 4);
        assert_eq!(u32::from_le_bytes(rec[48..52].try_into().unwrap()), 7);
        // A record of another layout is refused before its layout is trusted;
        // one of an older version with this layout (a run log) is read.
        let mut older = rec.clone();
        older[0..4].copy_from_slice(&(BATCH_LAYOUT_SINCE - 1).to_le_bytes());
        assert_eq!(BatchHeader::split_record(&older).unwrap_err().reason(), "protocol");
        let mut newer = rec.clone();
        newer[0..4].copy_from_slice(&(PROTOCOL_VERSION + 1).to_le_bytes());
        assert_eq!(BatchHeader::split_record(&newer).unwrap_err().reason(), "protocol");
        let mut same_layout = rec.clone();
        same_layout[0..4].copy_from_slice(&BATCH_LAYOUT_SINCE.to_le_bytes());
        assert_eq!(BatchHeader::split_record(&same_layout).unwrap().0, BatchHeader { protocol: BATCH_LAYOUT_SINCE, ..b });
        assert_eq!(BatchHeader::split_record(&rec).unwrap(), (b, vec![1.5, -2.0]));
        let shape = PolicyShape { dims: vec![3, 4, 2], act_dim: 1, log_std_min: -5.0, log_std_max: 2.0 };
        let w: Vec<f32> = (0..shape.words()).map(|i| i as f32 * 0.5).collect();
        let p = shape.header(Phase::Exploration, 12, &w).unwrap();
        let (back, words) = PolicyHeader::split_record(&p.record(&w)).unwrap();
        assert_eq!((back, words.as_slice()), (p, w.as_slice()));
        let short = BatchHeader::take(&rec[..20]).unwrap_err().to_string();
        assert!(short.contains("20 bytes"), "{short}");
        let ragged = BatchHeader::split_record(&rec[..rec.len() - 1]).unwrap_err().to_string();
        assert!(ragged.contains("whole f32"), "{ragged}");
    }

    #[test]
    fn batches_round_trip_exactly_and_bad_headers_are_named() {
        let shape = BatchShape { obs_dim: 2, act_dim: 1, state_dim: 3, skills: 10 };
        let header = BatchHeader::new(3, 7, 11, 2, shape, Phase::SkillLearning);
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
        assert_eq!(old.check(shape).unwrap_err().to_string(), format!("message of protocol version 0, this build speaks {PROTOCOL_VERSION}"));
        let other = BatchShape { obs_dim: 17, ..shape };
        assert_eq!(header.check(other).unwrap_err().to_string(), "message with obs_dim 2, expected 17");
        let more_skills = BatchShape { skills: 20, ..shape };
        assert_eq!(header.check(more_skills).unwrap_err().reason(), "skills");
        assert!(layout.read(&payload[1..], 0).unwrap_err().to_string().contains("payload of"));
        let short = TransitionRef { obs: &[0.0], ..trs[0] };
        assert!(layout.write(&mut payload, [short, trs[1]].into_iter()).unwrap_err().to_string().contains("obs length 1"));
    }

    #[test]
    fn small_messages_round_trip_and_other_versions_are_named() {
        let c = Control { phase: Phase::Evaluation, stop: false, eval_seed: 9 };
        assert_eq!(decode::<Control>(&encode(&c)).unwrap(), c);
        let m = LabelerMsg::Answer { query: 4, answer: crate::teacher::Answer::Equal };
        assert_eq!(decode::<LabelerMsg>(&encode(&m)).unwrap(), m);
        let old = bincode::serde::encode_to_vec(Envelope { protocol: 1, body: &c }, bincode::config::standard()).unwrap();
        assert_eq!(decode::<Control>(&old).unwrap_err().to_string(), format!("message of protocol version 1, this build speaks {PROTOCOL_VERSION}"));
        assert!(decode::<Query>(&encode(&c)).unwrap_err().to_string().starts_with("undecodable message"));
        let mut long = encode(&c);
        long.push(0);
        assert!(decode::<Control>(&long).unwrap_err().to_string().contains("1 trailing bytes"));
    }

    #[test]
    fn policy_headers_describe_and_guard_the_weights() {
        let shape = PolicyShape { dims: vec![3, 4, 2], act_dim: 1, log_std_min: -5.0, log_std_max: 2.0 };
        assert_eq!(shape.words(), 3 * 4 + 4 + 4 * 2 + 2);
        let w: Vec<f32> = (0..shape.words()).map(|i| i as f32 * 0.5).collect();
        let h = shape.header(Phase::Exploration, 3, &w).unwrap();
        assert_eq!(h.check(3, 1, &w).unwrap(), shape);
        let mut bad = w.clone();
        bad[7] = 1e9;
        assert!(h.check(3, 1, &bad).unwrap_err().to_string().starts_with("weights with checksum"));
        assert_eq!(h.check(5, 1, &w).unwrap_err().to_string(), "message with policy input size 3, expected 5");
        assert!(shape.header(Phase::Exploration, 1, &w[1..]).is_err());
        assert_ne!(checksum(&[0.0]), checksum(&[-0.0]), "bit patterns, not values");
    }
}
