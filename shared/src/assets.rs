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

/// The path of asset `name`, checked to exist.
pub fn file(name: &str) -> Result<PathBuf, String> {
    let path = dir()?.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(format!("asset {} is missing (run deploy/setup.sh, or set {ASSETS_ENV})", path.display()))
    }
}
