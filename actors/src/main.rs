//! `cdp-actor`: one actor process. It steps a batch of environments.
//!
//! `cdp-actor run` is the actor of a multi-process run (`actor.rs`);
//! `cdp-actor random` steps envs with random actions and prints their speed.

mod actor;

use std::path::PathBuf;

use anyhow::{Context, Result};
use cdp_shared::env::{random_rollout, EnvConfig, ENV_NAMES};
use clap::builder::PossibleValuesParser;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "cdp-actor", version, about = "A cdp actor process: steps a batch of environments.")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Be actor N of a run: step `runtime.envs_per_actor` envs with the newest
    /// policy the learner published, and publish the transitions over iceoryx2.
    ///
    /// Started by `cdp run`; to spread a run over terminals, start each
    /// process with the same --config and --run-id. It waits for the
    /// learner, follows its phases and exits when the learner says stop,
    /// or on SIGINT / SIGTERM.
    Run {
        /// The run's configuration file (reads [env], skills, seed, [runtime]).
        #[arg(long)]
        config: PathBuf,
        /// The run id the learner was started with.
        #[arg(long)]
        run_id: String,
        /// This actor's number, 0 .. runtime.actors - 1.
        #[arg(long)]
        actor: u32,
        /// How many times this actor number was started before (set by the launcher).
        #[arg(long, default_value_t = 0)]
        incarnation: u32,
    },
    /// Step environments with uniform random actions and report steps/s.
    ///
    /// Prints one human-readable line to stderr (through the log) and, with
    /// --json, one JSON object with the figures to stdout.
    Random {
        /// Which environment.
        #[arg(long, value_parser = PossibleValuesParser::new(ENV_NAMES))]
        env: String,
        /// Environments stepped together in this process.
        #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=65536))]
        envs: u64,
        /// Env steps to take in total (over all envs; rounded up to whole batches).
        #[arg(long, default_value_t = 100_000)]
        steps: u64,
        /// Seed of the actions and of the environments' reset noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also print the figures as one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Run { config, run_id, actor, incarnation } => {
            cdp_shared::runtime::install_stop_signals();
            let settings = cdp_shared::runtime::ProcessSettings::from_file(&config)?;
            if actor as usize >= settings.runtime.actors {
                anyhow::bail!("--actor {actor} is not below runtime.actors = {} (in {})", settings.runtime.actors, config.display());
            }
            tch::set_num_threads(1);
            let ipc = cdp_shared::ipc::RunIpc::new(&run_id)?;
            actor::Actor::new(actor::Identity { actor, incarnation }, settings)?
                .run(&ipc)
                .with_context(|| format!("actor {actor} of run {run_id}"))?;
        }
        Command::Random { env, envs, steps, seed, json } => {
            let config = EnvConfig::by_name(&env)?;
            let mut vec_env =
                config.build(envs as usize, seed).with_context(|| format!("building {envs} {env} environments"))?;
            tracing::info!(env = %env, envs, steps, seed, "random rollout starting");
            let stats = random_rollout(vec_env.as_mut(), steps, seed, |taken, elapsed| {
                tracing::info!("{env}: {taken} / {steps} steps, {:.0} steps/s", taken as f64 / elapsed.as_secs_f64());
            })
            .with_context(|| format!("random rollout of {env}"))?;
            tracing::info!(
                "{env}: {} envs, {} steps, {} episodes in {:.2} s: {:.0} steps/s, mean episode return {:.3}",
                stats.num_envs,
                stats.steps,
                stats.episodes,
                stats.seconds,
                stats.steps_per_second,
                stats.mean_return
            );
            if json {
                println!("{}", serde_json::to_string(&stats)?);
            }
        }
    }
    Ok(())
}
