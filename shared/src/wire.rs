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

use std::fmt;

use iceoryx2::prelude::ZeroCopySend;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use schemars::JsonSchema;

/// Version of every message layout in this module; bump on any change.
pub const PROTOCOL_VERSION: u32 = 6;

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

/// The most layers (sizes) a policy header can describe.
pub const MAX_POLICY_DIMS: usize = 8;

/// The fixed part of a policy-weights message (the iceoryx2 user header).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("cdp::PolicyHeader")]
pub struct PolicyHeader {
    pub protocol: u32,
    /// [`Phase::code`] of the phase these weights act in.
    pub phase: u32,
    /// Increases by one with every publish, over both phases; 0 is never sent.
    pub version: u64,
    /// [`checksum`] of the weights.
    pub checksum: u64,
    /// Layer sizes `in, hidden.., 2 * act_dim`; the first `dims_len` count.
    pub dims: [u32; MAX_POLICY_DIMS],
    pub dims_len: u32,
    pub act_dim: u32,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

/// The actor network's shape: an MLP `dims[0] -> .. -> dims[n]` (ReLU between
/// layers) whose output is the mean and the raw log std of a tanh-Gaussian.
/// Its weights travel flat: for each layer the weight `[in, out]` row-major,
/// then the bias `[out]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyShape {
    pub dims: Vec<usize>,
    pub act_dim: usize,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

impl PolicyShape {
    /// Number of f32 weights.
    pub fn words(&self) -> usize {
        self.dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    pub fn header(&self, phase: Phase, version: u64, weights: &[f32]) -> Result<PolicyHeader, WireError> {
        if self.dims.len() < 2 || self.dims.len() > MAX_POLICY_DIMS {
            return Err(WireError::Shape { what: "policy layer count", got: self.dims.len() as u32, expected: MAX_POLICY_DIMS as u32 });
        }
        if weights.len() != self.words() {
            return Err(WireError::Length { got: weights.len(), expected: self.words() });
        }
        let mut dims = [0u32; MAX_POLICY_DIMS];
        for (d, &v) in dims.iter_mut().zip(&self.dims) {
            *d = v as u32;
        }
        Ok(PolicyHeader {
            protocol: PROTOCOL_VERSION,
            phase: phase.code(),
            version,
            checksum: checksum(weights),
            dims,
            dims_len: self.dims.len() as u32,
            act_dim: self.act_dim as u32,
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
        })
    }
}

impl PolicyHeader {
    /// The shape it announces, after checking the protocol, that it fits
    /// `expected_in` inputs (obs_dim + K) and `act_dim` actions, and that
    /// `weights` are intact.
    pub fn check(&self, expected_in: usize, act_dim: usize, weights: &[f32]) -> Result<PolicyShape, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol, expected: PROTOCOL_VERSION });
        }
        let n = self.dims_len as usize;
        if !(2..=MAX_POLICY_DIMS).contains(&n) {
            return Err(WireError::Shape { what: "policy layer count", got: self.dims_len, expected: MAX_POLICY_DIMS as u32 });
        }
        let shape = PolicyShape {
            dims: self.dims[..n].iter().map(|&d| d as usize).collect(),
            act_dim: self.act_dim as usize,
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
        };
        for (what, got, expected) in [("policy input size", shape.dims[0], expected_in), ("policy act_dim", shape.act_dim, act_dim), ("policy output size", shape.dims[n - 1], 2 * act_dim)] {
            if got != expected {
                return Err(WireError::Shape { what, got: got as u32, expected: expected as u32 });
            }
        }
        if weights.len() != shape.words() {
            return Err(WireError::Length { got: weights.len(), expected: shape.words() });
        }
        let sum = checksum(weights);
        if sum != self.checksum {
            return Err(WireError::Checksum { got: sum, expected: self.checksum });
        }
        Ok(shape)
    }
}

/// The headers as log records (MCAP, `deploy/src/runlog`): every field in
/// declaration order, little-endian, no padding, then the `[f32]` payload
/// little-endian. [`LogRecord::FIELDS`] names them for the log's schema.
pub trait LogRecord: Sized {
    /// (name, type) of each field in order; types are `u32`, `u64`, `f32`, `u32[N]`.
    const FIELDS: &'static [(&'static str, &'static str)];
    /// Bytes of the header part.
    const BYTES: usize;
    fn put(&self, out: &mut Vec<u8>);
    fn take(bytes: &[u8]) -> Result<Self, WireError>;

    /// Header and payload as one record.
    fn record(&self, payload: &[f32]) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::BYTES + 4 * payload.len());
        self.put(&mut out);
        for w in payload {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out
    }

    /// A record's header and its payload words.
    fn split_record(bytes: &[u8]) -> Result<(Self, Vec<f32>), WireError> {
        let head = Self::take(bytes)?;
        let rest = &bytes[Self::BYTES..];
        if rest.len() % 4 != 0 {
            return Err(WireError::Decode(format!("payload of {} bytes is not whole f32 words", rest.len())));
        }
        Ok((head, rest.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
    }
}

/// Bytes of one [`LogRecord::FIELDS`] type.
pub fn log_field_bytes(ty: &str) -> usize {
    match ty {
        "u64" => 8,
        "u32[8]" => 4 * MAX_POLICY_DIMS,
        _ => 4,
    }
}

/// Reads little-endian fields in order.
struct Le<'a>(&'a [u8]);

impl Le<'_> {
    fn bytes<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.0.split_at(N);
        self.0 = rest;
        head.try_into().expect("split_at gave N bytes")
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.bytes())
    }
}

fn need(bytes: &[u8], n: usize, what: &str) -> Result<(), WireError> {
    if bytes.len() < n {
        return Err(WireError::Decode(format!("{what} record of {} bytes, its header alone is {n}", bytes.len())));
    }
    Ok(())
}

impl LogRecord for BatchHeader {
    const FIELDS: &'static [(&'static str, &'static str)] = &[
        ("protocol", "u32"),
        ("actor", "u32"),
        ("seq", "u64"),
        ("policy_version", "u64"),
        ("count", "u32"),
        ("obs_dim", "u32"),
        ("act_dim", "u32"),
        ("state_dim", "u32"),
        ("phase", "u32"),
        ("incarnation", "u32"),
        ("skills", "u32"),
    ];
    const BYTES: usize = 52;

    fn put(&self, out: &mut Vec<u8>) {
        for w in [self.protocol, self.actor] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.seq, self.policy_version] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.count, self.obs_dim, self.act_dim, self.state_dim, self.phase, self.incarnation, self.skills] {
            out.extend_from_slice(&w.to_le_bytes());
        }
    }

    fn take(bytes: &[u8]) -> Result<Self, WireError> {
        need(bytes, 4, "transition batch")?;
        // The layout after the version is that version's: refuse others first.
        let protocol = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        if protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: protocol, expected: PROTOCOL_VERSION });
        }
        need(bytes, Self::BYTES, "transition batch")?;
        let mut r = Le(bytes);
        Ok(Self {
            protocol: r.u32(),
            actor: r.u32(),
            seq: r.u64(),
            policy_version: r.u64(),
            count: r.u32(),
            obs_dim: r.u32(),
            act_dim: r.u32(),
            state_dim: r.u32(),
            phase: r.u32(),
            incarnation: r.u32(),
            skills: r.u32(),
        })
    }
}

impl LogRecord for PolicyHeader {
    const FIELDS: &'static [(&'static str, &'static str)] = &[
        ("protocol", "u32"),
        ("phase", "u32"),
        ("version", "u64"),
        ("checksum", "u64"),
        ("dims", "u32[8]"),
        ("dims_len", "u32"),
        ("act_dim", "u32"),
        ("log_std_min", "f32"),
        ("log_std_max", "f32"),
    ];
    const BYTES: usize = 72;

    fn put(&self, out: &mut Vec<u8>) {
        for w in [self.protocol, self.phase] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.version, self.checksum] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in self.dims.iter().chain([&self.dims_len, &self.act_dim]) {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.log_std_min, self.log_std_max] {
            out.extend_from_slice(&w.to_le_bytes());
        }
    }

    fn take(bytes: &[u8]) -> Result<Self, WireError> {
        need(bytes, Self::BYTES, "policy weights")?;
        let mut r = Le(bytes);
        let (protocol, phase, version, checksum) = (r.u32(), r.u32(), r.u64(), r.u64());
        let mut dims = [0u32; MAX_POLICY_DIMS];
        for d in &mut dims {
            *d = r.u32();
        }
        Ok(Self { protocol, phase, version, checksum, dims, dims_len: r.u32(), act_dim: r.u32(), log_std_min: r.f32(), log_std_max: r.f32() })
    }
}

/// FNV-1a over the bit patterns of `words`.
pub fn checksum(words: &[f32]) -> u64 {
    words.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, w| {
        w.to_bits().to_le_bytes().iter().fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
    })
}

/// What the learner tells every actor (latest value kept for late joiners).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Control {
    pub phase: Phase,
    /// The run is over: actors finish and exit.
    pub stop: bool,
    /// Seed of the evaluation episodes' resets (phase Evaluation).
    pub eval_seed: u64,
}

/// One preference query: two segments of stored episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Query {
    pub id: u64,
    /// Exploration env step at which it was asked.
    pub asked_at: u64,
    pub left: Segment,
    pub right: Segment,
}

/// A segment as a teacher or a person sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Segment {
    /// `len * obs_dim` observations s'_t (what the reward model is fitted on).
    pub obs: Vec<f32>,
    /// `len * state_dim` full env states (for drawing).
    pub states: Vec<f32>,
    /// The env's true reward of each step (for simulated teachers only).
    pub true_rewards: Vec<f32>,
}

/// What a labeler sends the learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub enum LabelerMsg {
    /// A labeler (re)started knowing no queries: send the pending ones again.
    Hello { labeler: String },
    Answer { query: u64, answer: crate::teacher::Answer },
}

/// What a process reports for the record (the `events` stream): the
/// recorder keeps each kind on a channel of its own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub enum Event {
    RewardRound(RewardRound),
    Discovery(DiscoveryRound),
    Region(RegionSnapshot),
    Evaluation(EvaluationReport),
    Log(LogLine),
    Expired(QueriesExpired),
}

/// Queries the learner stopped waiting for (`preference.expire_after`): an
/// answer to one of them is refused. They do not count against the budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct QueriesExpired {
    pub ids: Vec<u64>,
    /// Exploration env steps when they expired.
    pub at_step: u64,
}

/// One fit of the reward model (paper eqs. 4-5) and the region it implies (eq. 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RewardRound {
    pub round: usize,
    /// Exploration env steps when it ran.
    pub at_step: u64,
    pub labels_used: usize,
    /// Train accuracy of the ensemble on every label so far.
    pub accuracy: f64,
    pub loss: f64,
    pub epochs: usize,
    /// States of the buffer in S_hat, and their fraction of the buffer.
    pub region_states: usize,
    pub region_fraction: f64,
}

/// One training of the skill discriminator (paper eq. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct DiscoveryRound {
    pub round: usize,
    pub at_step: u64,
    pub samples: usize,
    pub codes_used: usize,
    /// "preferred region" or "all states".
    pub on: String,
}

fn min_max() -> crate::region::RegionRule {
    crate::region::RegionRule::MinMax
}

/// States of the buffer as the learner sees them after a round: the
/// normalised r_hat of each (S_hat is those above `beta`) and the skill the
/// discriminator assigns it (empty before the first discovery).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RegionSnapshot {
    pub at_step: u64,
    /// After which round: "reward" or "discovery".
    pub after: String,
    pub beta: f64,
    /// How beta reads the reward (logs of older versions: min-max).
    #[serde(default = "min_max")]
    pub region: crate::region::RegionRule,
    pub obs_dim: u32,
    /// `n * obs_dim` observations s' (evenly spaced over the buffer).
    pub obs: Vec<f32>,
    /// `n` values of r_hat normalised as the learner's region estimate did (empty before the first fit).
    pub reward: Vec<f32>,
    /// `n` skills argmax_z q(s|z) (empty before the first discovery).
    pub skill: Vec<u32>,
}

/// The run's evaluation, as the learner wrote it to eval.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EvaluationReport {
    /// eval.json's text.
    pub json: String,
}

/// A warning or an error a process logged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LogLine {
    /// The process (`learner`, `actor-1`, ...).
    pub process: String,
    /// `WARN` or `ERROR`.
    pub level: String,
    /// The module that logged it.
    pub target: String,
    /// The message and its fields.
    pub message: String,
    /// Lines lost before this one because the process logged faster than it reported.
    pub dropped_before: u64,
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
        // A record of another version is refused before its layout is trusted.
        let mut older = rec.clone();
        older[0..4].copy_from_slice(&5u32.to_le_bytes());
        assert_eq!(BatchHeader::split_record(&older).unwrap_err().reason(), "protocol");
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
