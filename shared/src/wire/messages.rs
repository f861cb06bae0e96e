//! The small messages between the processes (bincode inside an envelope
//! carrying the protocol version, [`super::encode`]): the learner's control
//! and queries, the labeler's answers, and every process's status.

use serde::{Deserialize, Serialize};
use schemars::JsonSchema;

use super::Phase;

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

/// What each process reports about every `runtime.status_every` seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Status {
    Learner(LearnerStatus),
    Actor(ActorStatus),
    Labeler(LabelerStatus),
    Recorder(RecorderStatus),
    Bridge(BridgeStatus),
}

/// A bridge's view of which host owns each remote actor id (across hosts).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BridgeStatus {
    /// "hub" or "spoke".
    pub side: String,
    /// This host's name (the owner of the ids the hub took over, on the hub).
    pub host: String,
    pub pid: u32,
    /// Every actor id granted so far (the hub), or held by this host (a spoke).
    pub owners: Vec<ActorOwner>,
    /// Zenoh sessions this bridge opened after its first (redials).
    pub redials: u32,
    /// Transition batches this bridge did not carry because their actor id
    /// was not this host's to send (a spoke not yet, or no longer, its owner).
    pub batches_unowned: u64,
    /// Messages from other hosts that did not decode, skipped (each stream goes on).
    pub malformed: u64,
    /// The hub: times it sent the newest policy again because a remote
    /// actor still ran an older one well after it went out (a policy may be
    /// dropped on a congested link rather than hold up every host's).
    pub policy_repeats: u64,
    /// A spoke: its host runs the run's labeler.
    pub labeler: bool,
}

/// Who runs one actor id, as the hub granted it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ActorOwner {
    pub actor: u32,
    /// The incarnation the owner's first actor process of this id runs as.
    pub incarnation: u32,
    /// The owning host's name (the hub's own for an id it took over).
    pub host: String,
    /// Whether the owner holds its liveliness token now (false: its link is
    /// down or it is gone; the id is granted again after `network.host_timeout` + 15 s).
    pub alive: bool,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LearnerStatus {
    pub phase: Option<Phase>,
    pub explore_steps: u64,
    pub skill_steps: u64,
    /// Env steps of the whole run the schedule asks for.
    pub total_steps: u64,
    pub updates: u64,
    pub updates_per_s: f64,
    pub env_steps_per_s: f64,
    pub labels_used: usize,
    pub budget: usize,
    pub pending_queries: usize,
    /// Queries sent again, unanswered after a while (the query or its answer
    /// may have been lost on a link between hosts).
    pub queries_resent: u64,
    /// Answers to a query answered (or expired) already: a labeler sending
    /// its answer again when the query came again; not counted twice.
    pub answers_duplicated: u64,
    pub policy_version: u64,
    /// Learner's policy version minus the version that chose each transition:
    /// the mean over those received since the last status (in runtime.json:
    /// over the run), the max over the run.
    pub policy_lag_mean: f64,
    pub policy_lag_max: u64,
    /// Batches lost to drop_oldest or a broken link (gaps in the actors'
    /// sequence numbers, less those that came late).
    pub batches_lost: u64,
    /// Batches whose sequence number came before (a re-send), ignored.
    pub batches_duplicated: u64,
    /// Batches of an older incarnation of an actor id than one already
    /// heard (a process still sending after its id was started again), ignored.
    pub batches_fenced: u64,
    /// Batches refused (another protocol version, other shapes or skill
    /// count, a payload of the wrong length, t or z out of range).
    pub batches_refused: u64,
    /// (reason, batches) of every cause of refusal seen.
    pub batches_refused_by: Vec<(String, u64)>,
    /// Batches of an earlier phase, ignored.
    pub batches_stale: u64,
    /// Transitions that did not follow their episode (after a loss or a restart), ignored.
    pub transitions_dropped: u64,
    /// Batches taken from the queues in the last status period, and the most
    /// found waiting at once (the queue depth).
    pub batches_received: u64,
    pub queue_depth_max: u64,
    /// (actor, incarnation, batches taken) of every actor whose batches arrived.
    pub actors_seen: Vec<(u32, u32, u64)>,
    /// The same per (actor, incarnation), with its losses, duplicates and
    /// policy lag over the run (runtime.json sums them per host).
    pub actor_intake: Vec<ActorIntake>,
    /// Evaluation episodes collected of those needed.
    pub eval_episodes: usize,
    pub eval_needed: usize,
    pub explore_oracle_return: f64,
    /// The last SAC update of the phase's learner: losses, temperature, mean Q, entropy.
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    pub entropy: f64,
    /// libtorch threads the learner computes with now (chosen from the actors' CPU use unless configured).
    pub threads: i32,
    /// The actors' CPU use the thread choice saw: cores, summed over actors.
    pub actor_cores: f64,
    /// Precision of the learner's float32 matmuls on the CPU, "fp32" or
    /// "bf16" (inputs rounded to bfloat16): the run's `matmul` setting, resolved.
    pub matmul: String,
    /// The run is over (eval.json written).
    pub done: bool,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ActorStatus {
    pub actor: u32,
    pub incarnation: u32,
    pub pid: u32,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub episodes: u64,
    pub batches_sent: u64,
    pub policy_version: u64,
    /// Seconds spent waiting in send (backpressure) since the last status.
    pub blocked_s: f64,
    /// Cores this process used since the last status: CPU seconds (user +
    /// system) per second. The learner leaves the actors what they use.
    pub cpu_cores: f64,
}

/// What the learner took of one (actor, incarnation).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ActorIntake {
    pub actor: u32,
    pub incarnation: u32,
    /// Batches taken.
    pub taken: u64,
    /// Batches lost (gaps in its sequence numbers, less those that came late).
    pub lost: u64,
    /// Batches whose number came before, ignored.
    pub duplicated: u64,
    /// Learner's policy version minus the batch's, the mean over the run.
    pub policy_lag_mean: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LabelerStatus {
    pub kind: String,
    /// Where a person answers (the human labeler's page), else empty.
    pub url: String,
    pub pid: u32,
    pub answered: u64,
    /// Answers sent again: their query came again, so the first may have
    /// been lost on its way (the learner takes each answer once).
    pub answers_resent: u64,
    pub waiting: usize,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RecorderStatus {
    pub pid: u32,
    /// Messages written so far, every channel.
    pub messages: u64,
    /// Message bytes written (before compression), and the file's size on disk.
    pub data_bytes: u64,
    pub file_bytes: u64,
    /// Rates since the last status.
    pub messages_per_s: f64,
    pub data_mb_per_s: f64,
    /// Transition batches missing from the log: gaps in an actor's sequence numbers.
    pub batches_missed: u64,
    /// Messages that could not be decoded (another protocol version), not written.
    pub undecodable: u64,
}
