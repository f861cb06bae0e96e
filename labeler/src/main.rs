//! `cdp-labeler`: the labeler process. It answers preference queries.
//!
//! `cdp-labeler run` answers a run's queries with the simulated teacher of
//! the config's `[teacher]` table (`serve.rs`), or with `--human` on a web
//! page a person uses (`web.rs`), both [`serve::Answerer`]s.

mod serve;
mod web;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "cdp-labeler",
    version,
    about = "The cdp labeler process: answers preference queries as a simulated teacher or through a person's web page.",
    long_about = "The cdp labeler process: answers a run's preference queries as a simulated teacher \
                  (oracle, stochastic, myopic, skip, equal, mistake: B-Pref's scripted teachers), or with --human on a web \
                  page where a person compares the two segments of each query."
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
        /// A person answers on a web page instead of the [teacher].
        #[arg(long)]
        human: bool,
        /// With --human: where the page is served (port 0: any free port).
        /// Any address but loopback needs the access token.
        #[arg(long, default_value = "127.0.0.1:8765")]
        bind: std::net::SocketAddr,
        /// With --human: the access token (default: none on loopback, a random one otherwise).
        #[arg(long, env = "CDP_LABELER_TOKEN")]
        token: Option<String>,
    },
}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Run { config, run_id, human, bind, token } => {
            cdp_shared::runtime::install_stop_signals();
            let settings = cdp_shared::runtime::ProcessSettings::from_file(&config)?;
            let ipc = cdp_shared::ipc::RunIpc::new(&run_id)?;
            let status = if human {
                let spec = settings.env.spec().context("the env's shapes, to draw its segments")?;
                let side_view = match &settings.env {
                    cdp_shared::env::EnvConfig::HalfCheetah(c) => Some(cdp_shared::env::SideView::new(c).context("the cheetah's side view")?),
                    _ => None,
                };
                let limbs = side_view.as_ref().map(|v| v.limbs().to_vec()).unwrap_or_default();
                let env = web::EnvView { name: spec.name.clone(), state_dim: spec.state_dim, dt: spec.dt, limbs };
                let page = web::Web::start(web::WebConfig { bind, token }, env, side_view)?;
                tracing::info!(url = %page.url(), "human labeler: answer the queries on this page");
                serve::serve(&ipc, &settings, page)
            } else {
                settings.teacher.validate().map_err(anyhow::Error::msg).with_context(|| format!("[teacher] in {}", config.display()))?;
                let teacher = cdp_shared::teacher::Teacher::new(settings.teacher.clone());
                serve::serve(&ipc, &settings, serve::Simulated::new(teacher))
            };
            let status = status.with_context(|| format!("labeler of run {run_id}"))?;
            tracing::info!(answered = status.answered, "labeler done");
        }
    }
    Ok(())
}
