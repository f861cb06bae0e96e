//! `cdp-labeler`: the labeler process. It answers preference queries.
//!
//! The simulated teachers and the human web page arrive with the runtime and
//! labeler issues; today the binary only shows what it will do.

use anyhow::Result;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "cdp-labeler",
    version,
    about = "The cdp labeler process: answers preference queries as a simulated teacher or through a web page.",
    long_about = "The cdp labeler process: answers preference queries as a simulated teacher \
                  (oracle, stochastic, myopic, skip, equal, mistake) or through a web page for a person.\n\n\
                  Not yet connected to a learner: the multi-process runtime adds that."
)]
struct Cli {}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    let _cli = Cli::parse();
    tracing::warn!("the labeler has nothing to connect to yet");
    Ok(())
}
