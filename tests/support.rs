//! Helpers shared by the integration tests.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};

/// The Python of the reference environment deploy/setup.sh made
/// (`$CDP_PYTHON` at run time, else the one compiled in).
pub fn python() -> Result<PathBuf> {
    let p = std::env::var_os("CDP_PYTHON")
        .map(PathBuf::from)
        .or_else(|| option_env!("CDP_PYTHON").map(PathBuf::from))
        .context("no reference Python: run deploy/setup.sh before building the tests")?;
    if !p.exists() {
        bail!("reference Python {} is missing: run deploy/setup.sh", p.display());
    }
    Ok(p)
}

/// A file of the tests folder, by its path relative to it.
pub fn tests_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Run a Python script of the tests folder with `input` as JSON on stdin and
/// parse its stdout as JSON.
pub fn run_python_json(script: &str, input: &serde_json::Value) -> Result<serde_json::Value> {
    let path = tests_file(script);
    let mut child = Command::new(python()?)
        .arg(&path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", path.display()))?;
    child.stdin.take().context("stdin")?.write_all(serde_json::to_string(input)?.as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("{} failed ({}): {}", path.display(), out.status, String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("parsing the output of {}", path.display()))
}

/// The path of a workspace binary (`cdp`, `cdp-actor`, ...). `cargo test
/// --workspace` builds them into the same folder as this test binary's parent.
pub fn bin(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the test binary")?;
    let dir = exe.parent().and_then(|deps| deps.parent()).context("the test binary has no target folder")?;
    let path = dir.join(name);
    if !path.is_file() {
        bail!("{} is missing: build with `cargo build --release --workspace`", path.display());
    }
    Ok(path)
}

/// Run a workspace binary with `args` and return (success, stdout, stderr).
pub fn run_bin(name: &str, args: &[&str]) -> Result<(bool, String, String)> {
    let out = Command::new(bin(name)?)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("running {name} {}", args.join(" ")))?;
    Ok((
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}
