//! `cdp-labeler`: the labeler process. It answers preference queries.
//!
//! `cdp-labeler run` answers a run's queries with the simulated teacher of
//! the config's `[teacher]` table (`serve.rs`). The human web page plugs in
//! as another [`serve::Answerer`].

mod serve;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "cdp-labeler",
    version,
    about = "The cdp labeler process: answers preference queries as a simulated teacher.",
    long_about = "The cdp labeler process: answers a run's preference queries as a simulated teacher \
                  (oracle, stochastic, myopic, skip, equal, mistake; SPEC 1.3)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Answer the queries of a run until its learner says stop.
    ///
    /// Started by `cdp run`; alone, give the run's --config and --run-id. A
    /// labeler started (or restarted) late is sent every pending query.
    Run {
        /// The run's configuration file (reads [teacher] and [runtime]).
        #[arg(long)]
        config: PathBuf,
        /// The run id the learner was started with.
        #[arg(long)]
        run_id: String,
    },
}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Run { config, run_id } => {
            cdp_shared::runtime::install_stop_signals();
            let settings = cdp_shared::runtime::ProcessSettings::from_file(&config)?;
            settings.teacher.validate().map_err(anyhow::Error::msg).with_context(|| format!("[teacher] in {}", config.display()))?;
            let ipc = cdp_shared::ipc::RunIpc::new(&run_id)?;
            let teacher = cdp_shared::teacher::Teacher::new(settings.teacher.clone());
            let status = serve::serve(&ipc, &settings, serve::Simulated::new(teacher)).with_context(|| format!("labeler of run {run_id}"))?;
            tracing::info!(answered = status.answered, "labeler done");
        }
    }
    Ok(())
}
