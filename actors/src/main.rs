//! `cdp-actor`: one actor process. It steps a batch of environments.
//!
//! Today it runs random-action rollouts (`cdp-actor random`) and prints
//! their speed; the multi-process runtime adds the policy-driven actor that
//! publishes transitions over iceoryx2.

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
