//! `[network]`: one run across several hosts.
//!
//! The learner's host (the hub: learner, recorder, launcher) runs `cdp run`;
//! every other host (a spoke: some actors, or the labeler) runs `cdp join`
//! with the same configuration file and run id. On each host a bridge process
//! carries the run's streams over Zenoh (`deploy/bridge/src/`); locally
//! everything stays iceoryx2 shared memory. Left empty (`hub = ""`), a run
//! stays on one host and no bridge starts.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use crate::config::{ensure, ConfigError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// The hub's Zenoh endpoint, `tcp/HOST:PORT` (or `tls/HOST:PORT` with
    /// `tls_dir`), that the other hosts connect to; "" keeps the run on one host.
    pub hub: String,
    /// Where the hub listens, if not on `hub` itself (e.g. "tcp/0.0.0.0:7447").
    pub listen: String,
    /// This host's TLS folder, made by `cdp certs` (ca.pem: the run's
    /// authority; host.pem, host.key: this host's certificate and key), the
    /// same path on every host, each with its own files. Set, the run goes
    /// over mutual TLS: the endpoints read `tls/HOST:PORT`, every host
    /// proves itself with a certificate of the run's authority, and the
    /// hub's certificate must name the address in `hub`. "": plain TCP.
    pub tls_dir: String,
    /// Actor ids that run on other hosts: `cdp run` does not start them, `cdp join` does.
    pub remote_actors: Vec<usize>,
    /// The labeler runs on another host (`cdp join --labeler`).
    pub remote_labeler: bool,
    /// The user name every host presents (Zenoh user/password authentication).
    pub user: String,
    /// A file holding the password (its first line, without the spaces and
    /// tabs around it), the same on every host; "" reads the environment
    /// variable CDP_NETWORK_PASSWORD instead (trimmed alike). Required
    /// unless every endpoint is on loopback: a hub reachable from other
    /// machines refuses peers without it.
    pub password_file: String,
    /// Seconds a joining host waits for the hub to answer before it gives up.
    /// The hub, in turn, runs a remote actor itself once the actor's owner
    /// token has been gone for host_timeout + 15 s (its host's bridge stops
    /// carrying the actor as soon as it loses the hub, so one actor never
    /// sends twice).
    pub host_timeout: f64,
    /// Seconds a blocked sender waits for its peer to take a message before
    /// the link is closed and redialled (what was in flight is then lost and
    /// counted). Longer than the learner's longest pause; it is also how long
    /// a broken link can go unnoticed.
    pub block_timeout: f64,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self { hub: String::new(), listen: String::new(), tls_dir: String::new(), remote_actors: vec![], remote_labeler: false, user: "cdp".into(), password_file: String::new(), host_timeout: 30.0, block_timeout: 30.0 }
    }
}

/// The environment variable that holds the password when `password_file` is "".
pub const PASSWORD_ENV: &str = "CDP_NETWORK_PASSWORD";

impl NetworkConfig {
    /// Does the run span hosts?
    pub fn enabled(&self) -> bool {
        !self.hub.is_empty()
    }

    /// Where the hub listens.
    pub fn listen_endpoint(&self) -> &str {
        if self.listen.is_empty() { &self.hub } else { &self.listen }
    }

    pub fn validate(&self, actors: usize) -> Result<(), ConfigError> {
        if !self.enabled() {
            let unhubbed = [
                ("network.listen", !self.listen.is_empty(), format!("{:?}", self.listen)),
                ("network.tls_dir", !self.tls_dir.is_empty(), format!("{:?}", self.tls_dir)),
                ("network.remote_actors", !self.remote_actors.is_empty(), format!("{:?}", self.remote_actors)),
                ("network.remote_labeler", self.remote_labeler, "true".into()),
            ];
            for (field, set, value) in unhubbed {
                ensure(!set, field, value, "needs network.hub (the learner's host, tcp/HOST:PORT)")?;
            }
            return Ok(());
        }
        for (name, e) in [("network.hub", &self.hub), ("network.listen", &self.listen)] {
            if !e.is_empty() {
                endpoint_host(e).map_err(|err| ConfigError::new(name, format!("{e:?}"), format!("{err:#}")))?;
                let tls = e.starts_with("tls/");
                ensure(tls || self.tls_dir.is_empty(), name, format!("{e:?}"), "must read tls/HOST:PORT: network.tls_dir is set, so the run goes over TLS")?;
                ensure(!tls || !self.tls_dir.is_empty(), name, format!("{e:?}"), "is a TLS endpoint, but network.tls_dir (this host's certificates, made by `cdp certs`) is not set")?;
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        let ids = format!("{:?}", self.remote_actors);
        for &a in &self.remote_actors {
            ensure(a < actors, "network.remote_actors", &ids, &format!("names actor {a}, but the run has {actors} (runtime.actors; ids 0..{actors})"))?;
            ensure(seen.insert(a), "network.remote_actors", &ids, &format!("names actor {a} twice"))?;
        }
        ensure(!self.user.is_empty() && !self.user.contains(':'), "network.user", format!("{:?}", self.user), "must be a non-empty name without ':'")?;
        for (name, v) in [("network.host_timeout", self.host_timeout), ("network.block_timeout", self.block_timeout)] {
            ensure(v.is_finite() && v > 0.0 && v <= 86400.0, name, v, "must be a number of seconds in (0, 86400]")?;
        }
        Ok(())
    }

    /// Is every endpoint on loopback (so that no other machine can reach the hub)?
    pub fn loopback_only(&self) -> bool {
        [self.hub.as_str(), self.listen.as_str()].iter().filter(|e| !e.is_empty()).all(|e| endpoint_host(e).is_ok_and(is_loopback))
    }

    /// Does the run go over mutual TLS (`tls_dir`)?
    pub fn tls(&self) -> bool {
        !self.tls_dir.is_empty()
    }

    /// The shared password: from `password_file`, else from CDP_NETWORK_PASSWORD;
    /// `None` when neither gives one. A run reachable from other machines
    /// refuses to start without one.
    pub fn password(&self) -> Result<Option<String>> {
        let password = if self.password_file.is_empty() {
            std::env::var(PASSWORD_ENV).ok()
        } else {
            let path = PathBuf::from(&self.password_file);
            let text = std::fs::read_to_string(&path).with_context(|| format!("reading the password file {} (network.password_file)", path.display()))?;
            text.lines().next().map(str::to_string)
        };
        // Trimmed on every host alike: a stray space or a Windows line end
        // in one host's file would otherwise fail every login there.
        let password = password.map(|p| p.trim().to_string()).filter(|p| !p.is_empty());
        if password.is_none() && !self.loopback_only() && !self.tls() {
            bail!(
                "network.hub {:?} is reachable from other machines, and neither a password nor TLS was given: \
                 set network.password_file (a file whose first line is the password, the same on every host) or {PASSWORD_ENV}, \
                 or network.tls_dir (certificates made by `cdp certs`)",
                self.listen_endpoint()
            );
        }
        Ok(password)
    }
}

/// The host part of a Zenoh endpoint `tcp/HOST:PORT` or `tls/HOST:PORT` (IPv6 in brackets).
pub fn endpoint_host(endpoint: &str) -> Result<&str> {
    let rest = endpoint.strip_prefix("tcp/").or_else(|| endpoint.strip_prefix("tls/")).with_context(|| "a Zenoh endpoint must read tcp/HOST:PORT (or tls/HOST:PORT)")?;
    let (host, port) = rest.rsplit_once(':').with_context(|| "a Zenoh endpoint must read tcp/HOST:PORT (no port given)")?;
    port.parse::<u16>().with_context(|| format!("port {port:?} is not a number in 0..65535"))?;
    let host = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
    if host.is_empty() {
        bail!("a Zenoh endpoint must read tcp/HOST:PORT (no host given)");
    }
    Ok(host)
}

/// 127.0.0.0/8, ::1 and localhost.
fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(hub: &str) -> NetworkConfig {
        NetworkConfig { hub: hub.into(), ..Default::default() }
    }

    #[test]
    fn endpoints_are_checked_and_loopback_is_recognised() {
        assert_eq!(endpoint_host("tcp/10.0.0.2:7447").unwrap(), "10.0.0.2");
        assert_eq!(endpoint_host("tcp/[::1]:7447").unwrap(), "::1");
        for bad in ["10.0.0.2:7447", "tcp/10.0.0.2", "tcp/:7447", "tcp/h:port", "udp/h:1"] {
            assert!(endpoint_host(bad).is_err(), "{bad}");
        }
        assert!(net("tcp/127.0.0.5:7447").loopback_only());
        assert!(net("tcp/[::1]:7447").loopback_only());
        assert!(!net("tcp/10.0.0.2:7447").loopback_only());
        let wide = NetworkConfig { listen: "tcp/0.0.0.0:7447".into(), ..net("tcp/127.0.0.1:7447") };
        assert!(!wide.loopback_only(), "listening on every address is not loopback");
    }

    #[test]
    fn a_reachable_hub_without_a_password_is_refused() {
        let dir = std::env::temp_dir().join(format!("cdp-net-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("password");
        std::fs::write(&file, "s3cret\n").unwrap();
        let with_file = NetworkConfig { password_file: file.display().to_string(), ..net("tcp/10.0.0.2:7447") };
        assert_eq!(with_file.password().unwrap().as_deref(), Some("s3cret"));
        // The same password however the file's line ends or is padded.
        for text in ["  s3cret \r\n", "\ts3cret", "s3cret"] {
            std::fs::write(&file, text).unwrap();
            assert_eq!(with_file.password().unwrap().as_deref(), Some("s3cret"), "{text:?}");
        }
        std::fs::write(&file, "   \n").unwrap();
        assert!(format!("{:#}", with_file.password().unwrap_err()).contains("neither a password nor TLS was given"));
        // Without a file the environment decides; this test's process does not set it.
        if std::env::var(PASSWORD_ENV).is_err() {
            let e = format!("{:#}", net("tcp/10.0.0.2:7447").password().unwrap_err());
            assert!(e.contains("reachable from other machines") && e.contains(PASSWORD_ENV), "{e}");
            assert_eq!(net("tcp/127.0.0.1:7447").password().unwrap(), None);
        }
        let missing = NetworkConfig { password_file: dir.join("nope").display().to_string(), ..net("tcp/10.0.0.2:7447") };
        assert!(format!("{:#}", missing.password().unwrap_err()).contains("network.password_file"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn remote_parts_need_a_hub_and_name_real_actors() {
        assert!(NetworkConfig::default().validate(2).is_ok());
        let e = NetworkConfig { remote_actors: vec![1], ..Default::default() }.validate(2).unwrap_err().to_string();
        assert!(e.starts_with("network.remote_actors = [1]: needs network.hub"), "{e}");
        let e = NetworkConfig { remote_actors: vec![2], ..net("tcp/127.0.0.1:7447") }.validate(2).unwrap_err().to_string();
        assert!(e.contains("actor 2") && e.contains("runtime.actors"), "{e}");
        let e = NetworkConfig { remote_actors: vec![1, 1], ..net("tcp/127.0.0.1:7447") }.validate(2).unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
        assert!(NetworkConfig { hub: "tcp/x".into(), ..Default::default() }.validate(2).is_err());
    }

    #[test]
    fn tls_endpoints_and_the_tls_folder_go_together() {
        assert_eq!(endpoint_host("tls/10.0.0.2:7447").unwrap(), "10.0.0.2");
        let tls = NetworkConfig { tls_dir: "/etc/cdp/tls".into(), ..net("tls/10.0.0.2:7447") };
        assert!(tls.validate(2).is_ok());
        // Reachable, and no password: TLS authenticates every host.
        if std::env::var(PASSWORD_ENV).is_err() {
            assert_eq!(tls.password().unwrap(), None);
        }
        let e = NetworkConfig { tls_dir: "/etc/cdp/tls".into(), ..net("tcp/10.0.0.2:7447") }.validate(2).unwrap_err().to_string();
        assert!(e.starts_with("network.hub") && e.contains("tls/HOST:PORT"), "{e}");
        let e = net("tls/10.0.0.2:7447").validate(2).unwrap_err().to_string();
        assert!(e.contains("network.tls_dir") && e.contains("cdp certs"), "{e}");
        let e = NetworkConfig { tls_dir: "x".into(), ..Default::default() }.validate(2).unwrap_err().to_string();
        assert!(e.starts_with("network.tls_dir"), "{e}");
    }
}
