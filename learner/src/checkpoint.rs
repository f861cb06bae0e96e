//! Named-tensor state of every model, and the checkpoint file that holds it.
//!
//! Each model lists its tensors under a prefix (`explore.actor.pi.l0.weight`,
//! `explore.actor_opt.m3`, ...); a checkpoint is one libtorch tensor archive
//! of all of them (`Tensor::save_multi`) plus a JSON file of the counters and
//! the RNG state, written side by side in a folder.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{nn::VarStore, Tensor};

/// Every variable of `vs`, sorted by name, as `prefix.name`.
pub fn save_vars(prefix: &str, vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut vars: Vec<_> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter().map(|(name, t)| (format!("{prefix}.{name}"), t.detach())).collect()
}

/// Copy the saved `prefix.name` tensors into the variables of `vs`.
pub fn load_vars(prefix: &str, vs: &VarStore, saved: &HashMap<String, Tensor>) -> Result<()> {
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            let src = get(saved, &format!("{prefix}.{name}"))?;
            if src.size() != t.size() {
                bail!("checkpoint tensor {prefix}.{name} has shape {:?}, the model has {:?}", src.size(), t.size());
            }
            t.copy_(src);
        }
        Ok(())
    })
}

/// A trained network's state: its variables under `prefix.vars`, its Adam under `prefix.opt`.
pub fn save_trained(prefix: &str, vs: &VarStore, opt: &crate::adam::Adam) -> Vec<(String, Tensor)> {
    let mut out = save_vars(&format!("{prefix}.vars"), vs);
    out.extend(opt.state(&format!("{prefix}.opt")));
    out
}

/// Restore what [`save_trained`] saved.
pub fn load_trained(prefix: &str, vs: &VarStore, opt: &mut crate::adam::Adam, saved: &HashMap<String, Tensor>) -> Result<()> {
    load_vars(&format!("{prefix}.vars"), vs, saved)?;
    opt.load_state(&format!("{prefix}.opt"), saved)
}

/// The saved tensor `name`, or an error naming it.
pub fn get<'a>(saved: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor> {
    saved.get(name).with_context(|| format!("checkpoint has no tensor {name}"))
}

/// Write the tensors to `dir/tensors.pt` (on the CPU) and `meta` to
/// `dir/meta.json`. The pair is written to `dir.tmp` first and swapped in,
/// so a crash leaves either the old checkpoint or the new one, never a mix.
pub fn write(dir: &Path, tensors: &[(String, Tensor)], meta: &serde_json::Value) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    let old = dir.with_extension("old");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating the checkpoint folder {}", tmp.display()))?;
    let cpu: Vec<(String, Tensor)> = tensors.iter().map(|(n, t)| (n.clone(), t.to_device(tch::Device::Cpu))).collect();
    let path = tmp.join("tensors.pt");
    Tensor::save_multi(&cpu, &path).with_context(|| format!("writing {}", path.display()))?;
    let meta_path = tmp.join("meta.json");
    std::fs::write(&meta_path, serde_json::to_vec_pretty(meta)?).with_context(|| format!("writing {}", meta_path.display()))?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).with_context(|| format!("moving the previous checkpoint {} aside", dir.display()))?;
    }
    std::fs::rename(&tmp, dir).with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Read what [`write`] wrote, tensors moved to `device`.
pub fn read(dir: &Path, device: tch::Device) -> Result<(HashMap<String, Tensor>, serde_json::Value)> {
    let path = dir.join("tensors.pt");
    let tensors = Tensor::load_multi_with_device(&path, device)
        .with_context(|| format!("reading the checkpoint tensors {}", path.display()))?;
    let meta_path = dir.join("meta.json");
    let meta = std::fs::read(&meta_path).with_context(|| format!("reading {}", meta_path.display()))?;
    let meta = serde_json::from_slice(&meta).with_context(|| format!("parsing {}", meta_path.display()))?;
    Ok((tensors.into_iter().collect(), meta))
}
