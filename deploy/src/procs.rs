//! Finding and starting the other cdp binaries as child processes.
//!
//! The launcher never links the actors, learner or labeler: it runs their
//! binaries, which sit beside its own in the build's output folder.

use std::path::PathBuf;
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};

/// The path of the cdp binary `name` (`cdp-actor`, `cdp-learner`, ...):
/// `$CDP_BIN_DIR/name` if that is set, else beside the running `cdp`.
pub fn binary(name: &str) -> Result<PathBuf> {
    let dir = match std::env::var_os("CDP_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => std::env::current_exe()
            .context("finding the running cdp binary")?
            .parent()
            .context("the cdp binary has no parent folder")?
            .to_path_buf(),
    };
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "{name} not found at {} (build every binary with `cargo build --release --workspace`, \
             or set CDP_BIN_DIR to the folder that holds them)",
            path.display()
        );
    }
    Ok(path)
}

/// A command for binary `name` whose stderr (its log) goes to ours and whose
/// stdout is captured.
pub fn command(name: &str) -> Result<Command> {
    let mut cmd = Command::new(binary(name)?);
    cmd.stdout(Stdio::piped()).stderr(Stdio::inherit()).stdin(Stdio::null());
    Ok(cmd)
}
