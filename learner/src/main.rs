//! `cdp-learner`: the learner process.
//!
//! Today: `cdp-learner device` checks libtorch and the compute device. The
//! learning core and the multi-process runtime add training.

use anyhow::Result;
use cdp_learner::device::{self, DeviceChoice};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "cdp-learner", version, about = "The cdp learner process: SAC, reward model, VQ-VAE discriminator.")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Report the libtorch build, CUDA availability, and check a matmul on the device.
    Device {
        /// auto (GPU if available), cpu, cuda or cuda:N.
        #[arg(long, default_value = "auto")]
        device: DeviceChoice,
    },
}

fn main() -> Result<()> {
    cdp_shared::logging::init();
    match Cli::parse().command {
        Command::Device { device } => {
            let report = device::report(device)?;
            tracing::info!(?report, "libtorch device");
            println!("{}", serde_json::to_string_pretty(&report)?);
            anyhow::ensure!(report.matmul_check, "the matmul on {} disagreed with the CPU", report.chosen);
        }
    }
    Ok(())
}
