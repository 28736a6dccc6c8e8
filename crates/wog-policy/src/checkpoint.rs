//! Checkpoints: weights, optimizer state, EMA, resolved config, model config, normalisation stats and the
//! run state (step, data position, seed) in one folder `checkpoints/step-NNNNNNNN/`, written to a temp
//! folder, fsynced and renamed, with a manifest of sizes and hashes so a file cut at any byte is refused.

use crate::{PolicyError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use wog_nn::io::{save_safetensors, write_atomic, SafetensorsFile};
use wog_nn::Tensor;

/// The run's position, enough to continue exactly.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunState {
    /// Optimizer steps completed.
    pub step: u64,
    /// Samples drawn from the training source.
    pub data_position: u64,
    /// The run seed; the RNG of step s is seeded from (seed, s), so (seed, step) is the RNG state.
    pub seed: u64,
    pub optimizer_step: u64,
}

/// What goes into a checkpoint.
pub struct CheckpointData<'a> {
    pub model: Vec<(String, Tensor)>,
    pub optimizer: Vec<(String, Tensor)>,
    pub ema: Option<&'a [(String, Tensor)]>,
    pub resolved_config: &'a str,
    pub policy_config: &'a str,
    pub norm_stats: Option<&'a str>,
    pub state: RunState,
}

const MANIFEST: &str = "manifest.json";

/// FNV-1a 64: enough to detect a cut or corrupted file (not a security hash).
pub fn fnv64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    files: BTreeMap<String, (u64, String)>,
    state: RunState,
}

fn err(path: &Path, msg: impl std::fmt::Display) -> PolicyError {
    PolicyError::Checkpoint(format!("{}: {msg}", path.display()))
}

/// Writes a checkpoint under `root` (`<out_dir>/checkpoints`), updates `latest`, keeps the newest `keep_last`.
pub fn save(root: &Path, data: &CheckpointData, keep_last: usize) -> Result<PathBuf> {
    let name = format!("step-{:08}", data.state.step);
    let final_dir = root.join(&name);
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    let meta = BTreeMap::from([("format".to_string(), "wog-checkpoint-1".to_string())]);
    save_safetensors(tmp.join("model.safetensors"), &data.model, meta.clone())?;
    let mut opt: Vec<(String, Tensor)> = data.optimizer.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect();
    if let Some(ema) = &data.ema {
        opt.extend(ema.iter().map(|(n, t)| (format!("ema.{n}"), t.shallow_clone())));
    }
    save_safetensors(tmp.join("optimizer.safetensors"), &opt, meta)?;
    write_atomic(&tmp.join("config.toml"), data.resolved_config.as_bytes())?;
    write_atomic(&tmp.join("policy.toml"), data.policy_config.as_bytes())?;
    if let Some(ns) = data.norm_stats {
        write_atomic(&tmp.join("norm_stats.json"), ns.as_bytes())?;
    }
    let state = serde_json::to_string_pretty(&data.state).expect("serialisable");
    write_atomic(&tmp.join("state.json"), state.as_bytes())?;
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(&tmp).map_err(|e| err(&tmp, e))? {
        let p = entry.map_err(|e| err(&tmp, e))?.path();
        let bytes = std::fs::read(&p).map_err(|e| err(&p, e))?;
        files.insert(
            p.file_name().unwrap().to_string_lossy().into_owned(),
            (bytes.len() as u64, format!("{:016x}", fnv64(&bytes))),
        );
    }
    let manifest = Manifest { files, state: data.state.clone() };
    write_atomic(&tmp.join(MANIFEST), serde_json::to_string_pretty(&manifest).expect("json").as_bytes())?;
    if final_dir.exists() {
        std::fs::remove_dir_all(&final_dir).map_err(|e| err(&final_dir, e))?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(|e| err(&final_dir, e))?;
    if let Ok(d) = std::fs::File::open(root) {
        let _ = d.sync_all();
    }
    write_atomic(&root.join("latest"), name.as_bytes())?;
    prune(root, keep_last.max(1))?;
    Ok(final_dir)
}

/// Checkpoint folders under `root`, oldest first.
pub fn list(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-")))
        .collect();
    v.sort();
    v
}

fn prune(root: &Path, keep: usize) -> Result<()> {
    let all = list(root);
    if all.len() > keep {
        for p in &all[..all.len() - keep] {
            std::fs::remove_dir_all(p).map_err(|e| err(p, e))?;
        }
    }
    Ok(())
}

/// A verified checkpoint folder.
#[derive(Debug)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub state: RunState,
}

impl Checkpoint {
    /// Opens `path`: a checkpoint folder, a `checkpoints/` folder or a run's out_dir (→ its latest).
    /// Every file is checked against the manifest (size and hash).
    pub fn open(path: &Path) -> Result<Self> {
        let dir = resolve(path)?;
        let mpath = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&mpath)
            .map_err(|e| err(&mpath, format!("cannot read ({e}): not a complete checkpoint")))?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| err(&mpath, format!("corrupt manifest ({e}): the checkpoint is incomplete")))?;
        for (file, (size, hash)) in &manifest.files {
            let p = dir.join(file);
            let bytes = std::fs::read(&p).map_err(|e| err(&p, format!("missing ({e})")))?;
            if bytes.len() as u64 != *size {
                return Err(err(
                    &p,
                    format!(
                        "has {} bytes, the manifest says {size}: truncated checkpoint, use an earlier one",
                        bytes.len()
                    ),
                ));
            }
            if format!("{:016x}", fnv64(&bytes)) != *hash {
                return Err(err(
                    &p,
                    "content does not match the manifest's hash: corrupt checkpoint, use an earlier one",
                ));
            }
        }
        Ok(Self { dir, state: manifest.state })
    }

    pub fn model(&self) -> Result<SafetensorsFile> {
        Ok(SafetensorsFile::open(self.dir.join("model.safetensors"))?)
    }

    pub fn optimizer(&self) -> Result<SafetensorsFile> {
        Ok(SafetensorsFile::open(self.dir.join("optimizer.safetensors"))?)
    }

    pub fn read_text(&self, name: &str) -> Result<Option<String>> {
        let p = self.dir.join(name);
        if !p.exists() {
            return Ok(None);
        }
        std::fs::read_to_string(&p).map(Some).map_err(|e| err(&p, e))
    }
}

fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join(MANIFEST).exists() {
        return Ok(path.to_path_buf());
    }
    for root in [path.to_path_buf(), path.join("checkpoints")] {
        let latest = root.join("latest");
        if let Ok(name) = std::fs::read_to_string(&latest) {
            return Ok(root.join(name.trim()));
        }
    }
    Err(err(
        path,
        "no checkpoint here (expected a step-N folder with manifest.json, or a run folder with checkpoints/latest)",
    ))
}
