//! What every cdp process shares.
//!
//! - [`env`]: the environments (Nav2D, HalfCheetah) behind one batched trait,
//!   [`env::VecEnv`], driven with flat `f32` buffers, and their configuration
//!   ([`env::EnvConfig`], the `[env]` table of a run's config file).
//! - [`assets`]: where run-time files such as `half_cheetah.xml` live.
//! - [`teacher`]: the simulated teachers (oracle, stochastic, myopic, skip, equal, mistake).
//! - [`wire`]: the protocol version and binary layout of transition batches.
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
//! This crate knows nothing of IPC or neural networks: those belong to the
//! processes that use it.

pub mod assets;
pub mod env;
pub mod logging;
pub mod teacher;
pub mod wire;
