//! Where run-time files that are not in the repository live.
//!
//! `deploy/setup.sh` takes Gymnasium's `half_cheetah.xml` from the gymnasium
//! wheel into a cache folder and records that folder at build time
//! (`CDP_ASSETS_DIR` in the generated `.cargo/config.toml`). Setting
//! `CDP_ASSETS_DIR` when a binary runs overrides the compiled-in folder.

use std::path::PathBuf;

/// The environment variable that names the assets folder.
pub const ASSETS_ENV: &str = "CDP_ASSETS_DIR";

/// The assets folder: `$CDP_ASSETS_DIR` at run time, else the one compiled in.
pub fn dir() -> Result<PathBuf, String> {
    if let Some(d) = std::env::var_os(ASSETS_ENV) {
        return Ok(PathBuf::from(d));
    }
    option_env!("CDP_ASSETS_DIR")
        .map(PathBuf::from)
        .ok_or_else(|| format!("no assets folder: set {ASSETS_ENV} or build after running deploy/setup.sh"))
}

/// The source folder of the package whose tests or benches run now:
/// `$CARGO_MANIFEST_DIR` as cargo sets it when it runs them, else `compiled`
/// (the caller's `env!("CARGO_MANIFEST_DIR")`, fixed at build time). The
/// run-time value wins because every clone on a machine shares one target
/// folder (`deploy/setup.sh`), and cargo reuses a build of unchanged sources
/// made in another clone, with that clone's path compiled in.
pub fn package_dir(compiled: &str) -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(compiled))
}

/// The path of asset `name`, checked to exist.
pub fn file(name: &str) -> Result<PathBuf, String> {
    let path = dir()?.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(format!("asset {} is missing (run deploy/setup.sh, or set {ASSETS_ENV})", path.display()))
    }
}
