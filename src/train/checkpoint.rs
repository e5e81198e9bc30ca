//! Checkpoints: every parameter, optimiser moment, the value normaliser and the codebook
//! snapshots in one safetensors file, with a small TOML file saying what it is. Both are written
//! atomically; the TOML goes last, so it never names a file that is not whole.

use std::{
    collections::HashMap,
    path::{Path, PathBuf},
};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};

use crate::config::Variant;
use crate::env::EnvInfo;

/// What a checkpoint holds and where training stood.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub scenario: String,
    pub variant: Variant,
    pub env_info: EnvInfo,
    /// Environment steps trained.
    pub step: u64,
    pub update: u64,
    pub episodes: u64,
    pub wall_s: f64,
    /// How many times the run was started (1 + resumes).
    pub segments: u64,
    /// Whether training reached its total.
    pub finished: bool,
}

pub fn tensors_path(dir: &Path) -> PathBuf {
    dir.join("checkpoints").join("latest.safetensors")
}

pub fn meta_path(dir: &Path) -> PathBuf {
    dir.join("checkpoints").join("latest.toml")
}

/// Writes the checkpoint of a run folder.
pub fn save(dir: &Path, vs: &VarStore, extra: Vec<(String, Tensor)>, meta: &CheckpointMeta) -> Result<()> {
    // Device-independent: whatever device trained, the file holds host tensors, and `load`
    // copies them onto the device of the model they are loaded into.
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (format!("param.{k}"), v))
        .chain(extra)
        .map(|(k, v)| (k, v.to_device(tch::Device::Cpu).contiguous()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in &named {
        if t.isfinite().logical_not().any().int64_value(&[]) != 0 {
            bail!("refusing to checkpoint non-finite values in {name}");
        }
    }
    let path = tensors_path(dir);
    std::fs::create_dir_all(path.parent().unwrap())?;
    // The temporary keeps the .safetensors ending: tch picks the format by it.
    let tmp = path.with_file_name(format!(".latest-{}.safetensors", std::process::id()));
    Tensor::write_safetensors(&named, &tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::File::open(&tmp)?.sync_all()?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
    crate::io::write_atomic(&meta_path(dir), toml::to_string(meta)?.as_bytes())
}

pub fn load_meta(dir: &Path) -> Result<CheckpointMeta> {
    let path = meta_path(dir);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("no checkpoint in {} (missing {})", dir.display(), path.display()))?;
    toml::from_str(&text).with_context(|| format!("unreadable checkpoint description {}", path.display()))
}

/// Reads a checkpoint's tensors and copies the parameters into `vs`; returns the rest (optimiser
/// and normaliser states) by name.
pub fn load(dir: &Path, vs: &mut VarStore) -> Result<HashMap<String, Tensor>> {
    let path = tensors_path(dir);
    let mut saved: HashMap<String, Tensor> = Tensor::read_safetensors(&path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?
        .into_iter()
        .collect();
    let mut variables = vs.variables();
    let mut names: Vec<_> = variables.keys().cloned().collect();
    names.sort();
    for name in names {
        let key = format!("param.{name}");
        let Some(value) = saved.remove(&key) else {
            bail!("checkpoint {} has no parameter {name}: it was made by another variant or version", path.display())
        };
        let target = variables.get_mut(&name).unwrap();
        if value.size() != target.size() {
            bail!("checkpoint parameter {name} has shape {:?}, this model's is {:?}", value.size(), target.size());
        }
        tch::no_grad(|| target.copy_(&value));
    }
    Ok(saved)
}

/// The run folder a checkpoint argument points at: the folder itself, its `checkpoints/`, or
/// one of the checkpoint files.
pub fn run_dir_of(path: &Path) -> PathBuf {
    let is_checkpoint_file = path.extension().is_some_and(|e| e == "safetensors" || e == "toml");
    let dir = if is_checkpoint_file { path.parent().unwrap_or(path) } else { path };
    if dir.file_name().is_some_and(|n| n == "checkpoints") {
        dir.parent().unwrap_or(dir).to_path_buf()
    } else {
        dir.to_path_buf()
    }
}
/// The target networks of an off-policy learner, as checkpoint tensors `target.NAME`.
pub fn target_state(target: &VarStore) -> Vec<(String, Tensor)> {
    target.variables().into_iter().map(|(name, t)| (format!("target.{name}"), t)).collect()
}

/// Loads what [`target_state`] saved into `target`.
pub fn load_target_state(target: &mut VarStore, saved: &HashMap<String, Tensor>) -> Result<()> {
    for (name, mut t) in target.variables() {
        let key = format!("target.{name}");
        let value = saved.get(&key).with_context(|| format!("checkpoint lacks {key}"))?;
        tch::no_grad(|| t.copy_(value));
    }
    Ok(())
}
