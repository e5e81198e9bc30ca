//! Checkpoints: every parameter, optimiser moment, the value normaliser and the codebook
//! snapshots in one safetensors file, with a small TOML file saying what it is and the SHA-256
//! of that tensor file. A load takes the pair only when the digest matches, so it is always one
//! save, never the tensors of one and the step count of another.
//!
//! The pair before is kept until the new one is whole (`previous.safetensors`,
//! `previous.toml`); a save goes: new tensors into a temporary file; the description of the
//! current pair copied to `previous.toml` and its tensors renamed to `previous.safetensors`; the
//! new tensors renamed to `latest.safetensors`; their description written to `latest.toml`.
//! Each file is written atomically, so whatever moment a save is cut short at, one pair is whole:
//! `latest`, or else `previous`, which a load then falls back to and says so.

use std::{
    collections::HashMap,
    path::{Path, PathBuf},
};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::Digest;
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

/// A description file: the meta and the digest of its tensor file (absent in checkpoints
/// written before digests were kept, which are taken as they are).
#[derive(Serialize, Deserialize)]
struct Description {
    #[serde(flatten)]
    meta: CheckpointMeta,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    sha256: Option<String>,
}

/// One of the two pairs a run folder keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pair {
    Latest,
    Previous,
}

impl Pair {
    fn stem(self) -> &'static str {
        match self {
            Pair::Latest => "latest",
            Pair::Previous => "previous",
        }
    }

    fn tensors(self, dir: &Path) -> PathBuf {
        dir.join("checkpoints").join(format!("{}.safetensors", self.stem()))
    }

    fn description(self, dir: &Path) -> PathBuf {
        dir.join("checkpoints").join(format!("{}.toml", self.stem()))
    }
}

/// The latest checkpoint's tensor file (the one a load takes when that pair is whole).
pub fn tensors_path(dir: &Path) -> PathBuf {
    Pair::Latest.tensors(dir)
}

/// The latest checkpoint's description.
pub fn meta_path(dir: &Path) -> PathBuf {
    Pair::Latest.description(dir)
}

/// Whether the run folder holds a checkpoint description at all (whole or not).
pub fn exists(dir: &Path) -> bool {
    meta_path(dir).exists() || Pair::Previous.description(dir).exists()
}

/// The hex SHA-256 of a file.
pub fn sha256_of(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
}

/// Writes the checkpoint of a run folder (see the module's description for the order).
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
    let folder = dir.join("checkpoints");
    std::fs::create_dir_all(&folder).with_context(|| format!("cannot create {}", folder.display()))?;
    // The temporary keeps the .safetensors ending: tch picks the format by it. One left by a
    // writer that died mid-save goes now (the run folder's lock says there is no other).
    let tmp = folder.join(format!(".latest-{}.safetensors", std::process::id()));
    for stale in std::fs::read_dir(&folder)?.filter_map(|e| e.ok()).map(|e| e.path()) {
        let name = stale.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if name.starts_with(".latest-") && name.ends_with(".safetensors") && stale != tmp {
            let _ = std::fs::remove_file(&stale);
        }
    }
    let written = (|| -> Result<String> {
        Tensor::write_safetensors(&named, &tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::File::open(&tmp)?.sync_all()?;
        let digest = sha256_of(&tmp)?;
        crate::fault::inject("checkpoint-before-swap");
        if whole(dir, Pair::Latest).is_ok() {
            let latest = std::fs::read(meta_path(dir))?;
            crate::io::write_atomic(&Pair::Previous.description(dir), &latest)?;
            std::fs::rename(tensors_path(dir), Pair::Previous.tensors(dir))
                .with_context(|| format!("cannot keep {} as the previous checkpoint", tensors_path(dir).display()))?;
        }
        crate::fault::inject("checkpoint-between-halves");
        std::fs::rename(&tmp, tensors_path(dir))
            .with_context(|| format!("cannot write {}", tensors_path(dir).display()))?;
        std::fs::File::open(&folder)?.sync_all()?;
        Ok(digest)
    })();
    let digest = match written {
        Ok(digest) => digest,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    crate::fault::inject("checkpoint-before-description");
    let description = Description { meta: meta.clone(), sha256: Some(digest) };
    crate::io::write_atomic(&meta_path(dir), toml::to_string(&description)?.as_bytes())
}

/// The description of `pair` if that pair is whole: its description reads and its tensor file
/// has the digest it records.
fn whole(dir: &Path, pair: Pair) -> Result<CheckpointMeta> {
    let path = pair.description(dir);
    let text = std::fs::read_to_string(&path).with_context(|| format!("missing {}", path.display()))?;
    let description: Description =
        toml::from_str(&text).with_context(|| format!("unreadable checkpoint description {}", path.display()))?;
    let tensors = pair.tensors(dir);
    if !tensors.exists() {
        bail!("{} is missing", tensors.display());
    }
    if let Some(want) = &description.sha256 {
        let got = sha256_of(&tensors)?;
        if &got != want {
            bail!("{} is not the file {} describes (a save was cut short)", tensors.display(), path.display());
        }
    }
    Ok(description.meta)
}

/// The pair a load takes: the latest when whole, else the previous one, with a note saying why.
fn choose(dir: &Path) -> Result<(Pair, CheckpointMeta, Option<String>)> {
    match whole(dir, Pair::Latest) {
        Ok(meta) => Ok((Pair::Latest, meta, None)),
        Err(latest) => match whole(dir, Pair::Previous) {
            Ok(meta) => {
                let note = format!(
                    "the latest checkpoint in {} is not whole ({latest:#}); using the previous one, at step {}",
                    dir.display(),
                    meta.step
                );
                Ok((Pair::Previous, meta, Some(note)))
            }
            Err(_) if !exists(dir) => {
                bail!("no checkpoint in {} (missing {})", dir.display(), meta_path(dir).display())
            }
            Err(previous) => {
                bail!("no whole checkpoint in {}: {latest:#}; and the previous one: {previous:#}", dir.display())
            }
        },
    }
}

/// What the checkpoint a load would take says (and, on stderr, that it is the previous one
/// when the latest is not whole).
pub fn load_meta(dir: &Path) -> Result<CheckpointMeta> {
    let (_, meta, note) = choose(dir)?;
    if let Some(note) = note {
        eprintln!("warning: {note}");
    }
    Ok(meta)
}

/// Where training stood by the latest description (else the previous one), without reading the
/// tensors: for reports over run folders that keep only their descriptions and CSVs.
pub fn described(dir: &Path) -> Result<CheckpointMeta> {
    let path = [Pair::Latest, Pair::Previous].map(|p| p.description(dir)).into_iter().find(|p| p.exists());
    let path =
        path.with_context(|| format!("no checkpoint in {} (missing {})", dir.display(), meta_path(dir).display()))?;
    let text = std::fs::read_to_string(&path)?;
    let description: Description =
        toml::from_str(&text).with_context(|| format!("unreadable checkpoint description {}", path.display()))?;
    Ok(description.meta)
}

/// Marks the checkpoint a load would take as finished (its description rewritten, its tensors
/// and digest kept); returns its meta.
pub fn mark_finished(dir: &Path) -> Result<CheckpointMeta> {
    let (pair, meta, _) = choose(dir)?;
    let path = pair.description(dir);
    let mut description: Description = toml::from_str(&std::fs::read_to_string(&path)?)?;
    description.meta.finished = true;
    crate::io::write_atomic(&path, toml::to_string(&description)?.as_bytes())?;
    Ok(CheckpointMeta { finished: true, ..meta })
}

/// Reads the checkpoint's tensors (the whole pair: see [`load_meta`]) and copies the parameters
/// into `vs`; returns the rest (optimiser and normaliser states) by name.
pub fn load(dir: &Path, vs: &mut VarStore) -> Result<HashMap<String, Tensor>> {
    let (pair, _, _) = choose(dir)?;
    let path = pair.tensors(dir);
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
