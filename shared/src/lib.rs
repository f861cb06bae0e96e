//! What every cdp process shares.
//!
//! - [`env`]: the environments (Nav2D, HalfCheetah) behind one batched trait,
//!   [`env::VecEnv`], driven with flat `f32` buffers, and their configuration
//!   ([`env::EnvConfig`], the `[env]` table of a run's config file).
//! - [`assets`]: where run-time files such as `half_cheetah.xml` live.
//! - [`config`]: the one error type of every configuration check, and the
//!   overlay of a file's table on its defaults.
//! - [`region`]: how beta reads a reward (quantile or min-max), for the
//!   learner's S_hat, the true region of the metrics and the figures.
//! - [`teacher`]: the simulated teachers (oracle, stochastic, myopic, skip, equal, mistake).
//! - [`wire`]: the protocol version, the binary layout of transition batches
//!   and policy weights, the small messages (control, queries, labels, status)
//!   and the events of the record.
//! - [`ipc`]: the run's iceoryx2 services, named, sized and opened in one place.
//! - [`runtime`]: the `[runtime]` table, the config tables every process reads
//!   (parsed the same way by the learner), status and event reporting and the
//!   stop signal of a multi-process run.
//! - [`network`]: the `[network]` table: one run across several hosts.
//! - [`logging`]: the `tracing` set-up every binary calls first.
//!
//! ```no_run
//! use cdp_shared::env::{EnvConfig, StepBatch};
//! let mut env = EnvConfig::by_name("nav2d")?.build(4, 0)?;
//! let spec = env.spec().clone();
//! let mut obs = vec![0.0; 4 * spec.obs_dim];
//! let mut out = StepBatch::new(&spec, 4);
//! env.reset_all(&mut obs)?;
//! env.step(&vec![0.5; 4 * spec.act_dim], &mut out)?;
//! assert_eq!(out.next_obs[0], 0.025);
//! # Ok::<(), cdp_shared::env::EnvError>(())
//! ```
//!
//! This crate knows no learning: the neural networks belong to the learner;
//! the `policy` feature adds only the actor's forward pass ([`policy`]).

pub mod assets;
pub mod config;
pub mod env;
pub mod ipc;
pub mod logging;
pub mod network;
#[cfg(feature = "policy")]
pub mod policy;
pub mod region;
pub mod runtime;
pub mod schema;
pub mod teacher;
pub mod wire;
