//! The cdp learner: everything that trains networks.
//!
//! - [`algorithm`]: the learning core, the paper's Algorithm 1: the EDL phases with preference-guided exploration.
//! - [`density`]: the SMM density rho(s | z), a conditional VAE.
//! - [`device`]: which libtorch device to compute on.
//! - [`eval`]: deterministic skill rollouts and its metrics.
//! - [`inproc`]: the in-process loop (env batch, learner, simulated teacher in one thread).
//! - [`journal`]: a served run's query journal (`OUT/queries.jsonl`), taken back after a crash.
//! - [`nn`]: the MLP every model is made of.
//! - [`adam`]: Adam with saveable state.
//! - [`balance`]: discovery's balanced draws of states (`discovery.balance`).
//! - [`cpu`]: process-wide CPU settings for libtorch (subnormals flushed to zero, glibc malloc tuned).
//! - [`checkpoint`]: named-tensor state and checkpoint files.
//! - [`profile`]: where the learner's time goes, per phase and part.
//! - [`query_book`]: the preference queries out with a teacher, their ids, budget and expiry.
//! - [`row_cache`]: r_hat and log q per buffer row, computed once per model version.
//! - [`region`]: the preferred region S_hat (r_hat normalised over reference states, above beta).
//! - [`replay`]: the episode-slot replay buffer (rewards computed at sampling).
//! - [`reward_scale`]: running scales of the eq. 12 terms (`reward.normalise`).
//! - [`reward_model`]: the Bradley-Terry preference reward ensemble and query selection.
//! - [`sac`]: Soft Actor-Critic for skill policies pi(a | s, z).
//! - [`serve`]: the learner process of a multi-process run (intake, evaluation episodes, ports, status).
//! - [`threads`]: the served learner's libtorch threads, from the actors' CPU use.
//! - [`vqvae`]: the VQ-VAE skill discriminator q_phi.

pub mod adam;
pub mod balance;
pub mod algorithm;
pub mod cpu;
pub mod checkpoint;
pub mod density;
pub mod device;
pub mod eval;
pub mod inproc;
pub mod journal;
pub mod nn;
pub mod profile;
pub mod region;
pub mod replay;
pub mod reward_model;
pub mod reward_scale;
pub mod row_cache;
pub mod sac;
pub mod query_book;
pub mod serve;
pub mod threads;
pub mod vqvae;
