//! `cdp certs`: a certificate authority and one certificate per host, for a
//! run across hosts over mutual TLS (`network.tls_dir`).
//!
//! ```text
//! DIR/ca.pem, DIR/ca.key     the run's authority (made once; ca.key signs, keep it private)
//! DIR/<host>/ca.pem          the authority again: what each host trusts
//! DIR/<host>/host.pem        the host's certificate, signed by the authority; the hub's
//!                            names the address the others dial (network.hub's host)
//! DIR/<host>/host.key        its private key (mode 0600)
//! ```
//!
//! Copy `DIR/<host>/` to each machine and point `network.tls_dir` at it.
//! Run again with new host names to add hosts under the same authority.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rcgen::{BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};

/// The files of one host's folder, as `network.tls_dir` expects them.
pub const CA_FILE: &str = "ca.pem";
pub const CERT_FILE: &str = "host.pem";
pub const KEY_FILE: &str = "host.key";

/// What `cdp certs` was asked.
#[derive(Debug, Clone)]
pub struct CertsArgs {
    pub dir: PathBuf,
    /// The hub's address (IP or DNS name) as the spokes dial it; its folder is `hub`.
    pub hub: Option<String>,
    /// The other hosts' folder names.
    pub hosts: Vec<String>,
}

/// Make (or reuse) the authority in `args.dir` and a folder per host; the folders made.
pub fn make(args: &CertsArgs) -> Result<Vec<PathBuf>> {
    if args.hub.is_none() && args.hosts.is_empty() {
        bail!("nothing to make: name the hub's address (--hub) and/or the other hosts (--hosts)");
    }
    for name in &args.hosts {
        let ok = !name.is_empty() && name != "hub" && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.') && !name.starts_with('.');
        if !ok {
            bail!("--hosts {name:?}: a host's folder name is letters, digits, '-' and '.', and not 'hub' (the hub's folder)");
        }
    }
    std::fs::create_dir_all(&args.dir).with_context(|| format!("creating {}", args.dir.display()))?;
    let (ca_pem, ca_key) = authority(&args.dir)?;
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, ca_key).with_context(|| format!("reading the authority {}", args.dir.join(CA_FILE).display()))?;
    let mut made = Vec::new();
    let hub = args.hub.iter().map(|address| ("hub".to_string(), vec![address.clone()]));
    let others = args.hosts.iter().map(|h| (h.clone(), vec![h.clone()]));
    for (folder, names) in hub.chain(others) {
        let dir = args.dir.join(&folder);
        if dir.join(CERT_FILE).exists() {
            bail!("{} exists already: a host's certificate is never made twice (remove the folder to make it again)", dir.join(CERT_FILE).display());
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let key = KeyPair::generate().context("making a host key")?;
        let mut params = CertificateParams::new(names.clone()).with_context(|| format!("a certificate for {names:?}"))?;
        params.distinguished_name = name(&format!("cdp host {folder}"));
        params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        let cert = params.signed_by(&key, &issuer).with_context(|| format!("signing the certificate of {folder}"))?;
        write_new(&dir.join(CA_FILE), &ca_pem, 0o644)?;
        write_new(&dir.join(CERT_FILE), &cert.pem(), 0o644)?;
        write_new(&dir.join(KEY_FILE), &key.serialize_pem(), 0o600)?;
        made.push(dir);
    }
    Ok(made)
}

/// The authority in `dir`: read, or made when neither file is there.
fn authority(dir: &Path) -> Result<(String, KeyPair)> {
    let (pem, key) = (dir.join(CA_FILE), dir.join("ca.key"));
    match (pem.exists(), key.exists()) {
        (true, true) => {
            let text = std::fs::read_to_string(&key).with_context(|| format!("reading {}", key.display()))?;
            let pair = KeyPair::from_pem(&text).with_context(|| format!("{} is not a private key in PEM", key.display()))?;
            Ok((std::fs::read_to_string(&pem).with_context(|| format!("reading {}", pem.display()))?, pair))
        }
        (false, false) => {
            let pair = KeyPair::generate().context("making the authority's key")?;
            let mut params = CertificateParams::default();
            params.distinguished_name = name("cdp run authority");
            params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
            params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
            let cert = params.self_signed(&pair).context("making the authority's certificate")?;
            write_new(&pem, &cert.pem(), 0o644)?;
            write_new(&key, &pair.serialize_pem(), 0o600)?;
            Ok((cert.pem(), pair))
        }
        _ => bail!("{} holds one of {CA_FILE} and ca.key but not the other: an authority needs both", dir.display()),
    }
}

fn name(common: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, common);
    dn
}

/// Write `text` to `path` as a new file with `mode` (one there is replaced,
/// so that its old permissions never carry over to a key).
pub fn write_new(path: &Path, text: &str, mode: u32) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(mode).open(path).with_context(|| format!("creating {}", path.display()))?;
    f.write_all(text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// The TLS files of a host's folder (`network.tls_dir`), each checked to exist.
pub fn host_files(dir: &Path) -> Result<[PathBuf; 3]> {
    let files = [dir.join(CA_FILE), dir.join(CERT_FILE), dir.join(KEY_FILE)];
    for f in &files {
        if !f.is_file() {
            bail!("network.tls_dir {}: no {} (make a host's folder with `cdp certs`)", dir.display(), f.file_name().and_then(|n| n.to_str()).unwrap_or("?"));
        }
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_authority_signs_every_host_and_is_reused_for_new_ones() {
        let dir = std::env::temp_dir().join(format!("cdp-certs-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let made = make(&CertsArgs { dir: dir.clone(), hub: Some("10.0.0.1".into()), hosts: vec!["act".into()] }).unwrap();
        assert_eq!(made, [dir.join("hub"), dir.join("act")]);
        for d in &made {
            host_files(d).unwrap();
        }
        let ca = std::fs::read_to_string(dir.join(CA_FILE)).unwrap();
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(dir.join("act").join(KEY_FILE)).unwrap().permissions().mode() & 0o777, 0o600);
        // A host added later: the same authority; a host made twice: refused.
        make(&CertsArgs { dir: dir.clone(), hub: None, hosts: vec!["lab".into()] }).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("lab").join(CA_FILE)).unwrap(), ca);
        let e = make(&CertsArgs { dir: dir.clone(), hub: None, hosts: vec!["act".into()] }).unwrap_err().to_string();
        assert!(e.contains("never made twice"), "{e}");
        for bad in ["hub", "a/b", "", ".x"] {
            assert!(make(&CertsArgs { dir: dir.clone(), hub: None, hosts: vec![bad.into()] }).is_err(), "{bad:?}");
        }
        std::fs::remove_file(dir.join("lab").join(KEY_FILE)).unwrap();
        assert!(format!("{:#}", host_files(&dir.join("lab")).unwrap_err()).contains("no host.key"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
