//! Logging for every cdp process, through `tracing`.
//!
//! The filter comes from `RUST_LOG` in the usual `env_logger` syntax
//! (`RUST_LOG=debug`, `RUST_LOG=cdp_learner=trace,info`); without it, `info`
//! ([`DEFAULT_FILTER`]).
//! Logs go to stderr so that stdout stays free for a command's results.
//!
//! Warnings and errors are also kept (the newest [`CAPTURE_MAX`]) until the
//! process's reporter sends them on the events stream, so the run log holds
//! every process's warnings ([`take_captured`]).

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::Mutex;

use tracing::field::{Field, Visit};
use tracing::{Level, Subscriber};
use tracing_subscriber::layer::{Context, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

use crate::wire::LogLine;

/// Captured lines kept at most; older ones are dropped (and counted).
pub const CAPTURE_MAX: usize = 256;

struct Captured {
    lines: VecDeque<LogLine>,
    dropped: u64,
}

static CAPTURED: Mutex<Captured> = Mutex::new(Captured { lines: VecDeque::new(), dropped: 0 });

/// The filter without `RUST_LOG`: `info`, except two Zenoh modules, whose
/// errors still show: the routing tables, which warn "Invalid KE reached the
/// system" once for every declaration a closing session drops (hundreds as a
/// bridge ends; zenoh 1.10), and the peer router, whose one warning ("Gossip
/// is disabled: cannot de-duplicate data traversing region gateways") comes
/// at every session start of ours: gossip is off by design (every host
/// dials the hub and no other), and a run has no region gateways.
///
/// Zenoh's TLS listener warns of every refused handshake with a hint about
/// the open file limit, which misleads; [`Logins`] says it instead.
pub const DEFAULT_FILTER: &str = "info,zenoh::net::routing::dispatcher::tables=error,zenoh::net::routing::hat::peer=error,zenoh_link_tls::unicast=error";

/// Install the global subscriber. Call once, first thing in `main`.
pub fn init() {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(true).with_filter(filter);
    // A second call (tests that start several mains) keeps the first subscriber.
    let _ = tracing_subscriber::registry().with(fmt).with(Capture).with(Logins).try_init();
}

/// A host that fails to prove itself to this one's Zenoh session is named
/// at warn: Zenoh logs a wrong user or password at debug only (from its
/// handshake), and a refused TLS handshake with a hint about the open file
/// limit. Neither says from which address (zenoh 1.10 does not pass it).
struct Logins;

impl Logins {
    /// What to say of a Zenoh event, if it is a refused login.
    fn refusal(target: &str, level: Level, message: &str) -> Option<String> {
        if target.starts_with("zenoh_transport::unicast::establishment") && (message.contains("Invalid user") || message.contains("Invalid password")) {
            return Some(format!(
                "a host was refused: its user or password does not match network.user and network.password_file here (Zenoh names no address) ({})",
                message.trim()
            ));
        }
        if target.starts_with("zenoh_link_tls") && level == Level::WARN {
            let what = message.split(". Hint: increase the system open file limit").next().unwrap_or(message).trim();
            return Some(format!(
                "a host was refused at the TLS handshake (Zenoh names no address): {what}; most often its certificate is not one of this run's authority (cdp certs --dir of another run) or has expired"
            ));
        }
        None
    }
}

impl<S: Subscriber> Layer<S> for Logins {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        if !meta.target().starts_with("zenoh") {
            return;
        }
        let mut text = Text::default();
        event.record(&mut text);
        if let Some(said) = Self::refusal(meta.target(), *meta.level(), &text.0) {
            tracing::warn!(target: "cdp::login", "{said}");
        }
    }
}

/// The warnings and errors logged since the last call; `dropped_before` of
/// the first counts those lost to the cap.
pub fn take_captured() -> Vec<LogLine> {
    let mut c = CAPTURED.lock().unwrap_or_else(|e| e.into_inner());
    let mut lines: Vec<LogLine> = c.lines.drain(..).collect();
    if let Some(first) = lines.first_mut() {
        first.dropped_before = c.dropped;
    }
    c.dropped = 0;
    lines
}

/// Keeps WARN and ERROR events for [`take_captured`].
struct Capture;

impl<S: Subscriber> Layer<S> for Capture {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        if *meta.level() > Level::WARN {
            return;
        }
        let mut text = Text::default();
        event.record(&mut text);
        let line = LogLine { process: String::new(), level: meta.level().to_string(), target: meta.target().to_string(), message: text.0, dropped_before: 0 };
        let mut c = CAPTURED.lock().unwrap_or_else(|e| e.into_inner());
        if c.lines.len() == CAPTURE_MAX {
            c.lines.pop_front();
            c.dropped += 1;
        }
        c.lines.push_back(line);
    }
}

/// An event's message, then its other fields as `name=value`.
#[derive(Default)]
struct Text(String);

impl Visit for Text {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        let sep = if self.0.is_empty() { "" } else { " " };
        if field.name() == "message" {
            let rest = std::mem::take(&mut self.0);
            self.0 = format!("{value:?}{}{rest}", if rest.is_empty() { "" } else { " " });
        } else {
            let _ = write!(self.0, "{sep}{}={value:?}", field.name());
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.record_debug(field, &format_args!("{value}"));
        } else {
            let sep = if self.0.is_empty() { "" } else { " " };
            let _ = write!(self.0, "{sep}{}={value}", field.name());
        }
    }
}

/// The body of every binary's `main`: install logging, run `body`, and on
/// failure print the whole error chain on one line (`error: what: why`) and
/// exit with status 1. No backtrace, whatever `RUST_BACKTRACE` says: the
/// context chain names what failed, where and with which value.
pub fn run_main(body: impl FnOnce() -> anyhow::Result<()>) -> std::process::ExitCode {
    // Output piped into `head` and closed early ends the process quietly, as
    // for any Unix tool, instead of a panic on the next print.
    // SAFETY: restoring the default disposition of one signal at start-up.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    init();
    match body() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_logins_are_named_and_the_open_file_hint_dropped() {
        let said = Logins::refusal("zenoh_transport::unicast::establishment::accept", Level::DEBUG, "Usrpwd extension - Recv OpenSyn. Invalid password.").unwrap();
        assert!(said.contains("user or password does not match") && said.contains("Invalid password"), "{said}");
        let said = Logins::refusal("zenoh_link_tls::unicast", Level::WARN, "received fatal alert: UnknownCA. Hint: increase the system open file limit.").unwrap();
        assert!(said.contains("TLS handshake") && said.contains("UnknownCA") && !said.contains("open file limit"), "{said}");
        assert_eq!(Logins::refusal("zenoh_transport::unicast::establishment::accept", Level::DEBUG, "Received a close message"), None);
        assert_eq!(Logins::refusal("zenoh_link_tls::unicast", Level::DEBUG, "Can not accept TLS connection"), None);
    }

    #[test]
    fn warnings_are_captured_with_their_fields_and_info_is_not() {
        init();
        let _ = take_captured();
        tracing::info!("not kept");
        tracing::warn!(batches = 3, actor = "a1", "lost some");
        let lines: Vec<LogLine> = take_captured().into_iter().filter(|l| l.target.contains("logging")).collect();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert_eq!(lines[0].level, "WARN");
        assert_eq!(lines[0].message, "lost some batches=3 actor=a1");
    }
}
