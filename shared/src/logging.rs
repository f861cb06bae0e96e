//! Logging for every cdp process, through `tracing`.
//!
//! The filter comes from `RUST_LOG` in the usual `env_logger` syntax
//! (`RUST_LOG=debug`, `RUST_LOG=cdp_learner=trace,info`); without it, `info`.
//! Logs go to stderr so that stdout stays free for a command's results.

use tracing_subscriber::EnvFilter;

/// Install the global subscriber. Call once, first thing in `main`.
pub fn init() {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // A second call (tests that start several mains) keeps the first subscriber.
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(true).try_init();
}

/// The body of every binary's `main`: install logging, run `body`, and on
/// failure print the whole error chain on one line (`error: what: why`) and
/// exit with status 1. No backtrace, whatever `RUST_BACKTRACE` says: the
/// context chain names what failed, where and with which value.
pub fn run_main(body: impl FnOnce() -> anyhow::Result<()>) -> std::process::ExitCode {
    init();
    match body() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
