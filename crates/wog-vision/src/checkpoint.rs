//! Opening checkpoints (single files, folders, sharded indexes), reading configs, and loading tensors
//! into a [`VarStore`] under the checkpoint's own names.

use crate::{Result, VisionError};
use serde::de::DeserializeOwned;
use std::collections::HashMap;
use std::path::{Path as FsPath, PathBuf};
use wog_nn::io::SafetensorsFile;
use wog_nn::{Device, NnError, Path, VarStore};

/// A model together with the [`VarStore`] that owns its weights (what `from_pretrained` returns).
/// Derefs to the model; `vs` is there to freeze, train, save or change the dtype.
pub struct Pretrained<M> {
    pub vs: VarStore,
    pub model: M,
}

impl<M> std::ops::Deref for Pretrained<M> {
    type Target = M;
    fn deref(&self) -> &M {
        &self.model
    }
}

impl<M> Pretrained<M> {
    /// Marks every weight as not trainable (frozen encoders).
    pub fn freeze(&mut self) {
        self.vs.freeze();
    }
}

/// The files of a Hugging Face style checkpoint: `config.json` and one or more safetensors files.
#[derive(Debug, Clone)]
pub struct CheckpointPaths {
    pub config: PathBuf,
    pub weights: Vec<PathBuf>,
}

/// Resolves `dir_or_file`: a folder (`config.json` + `model.safetensors` or `model.safetensors.index.json`),
/// a `.safetensors` file (config beside it) or a `.safetensors.index.json` file.
pub fn resolve(dir_or_file: impl AsRef<FsPath>) -> Result<CheckpointPaths> {
    let p = dir_or_file.as_ref();
    let (dir, weights) = if p.is_dir() {
        let single = p.join("model.safetensors");
        let index = p.join("model.safetensors.index.json");
        if single.is_file() {
            (p.to_path_buf(), vec![single])
        } else if index.is_file() {
            (p.to_path_buf(), shards_of(&index)?)
        } else {
            return Err(file_err(p, "no model.safetensors or model.safetensors.index.json in this folder"));
        }
    } else if p.is_file() {
        let dir = p.parent().map(|d| d.to_path_buf()).unwrap_or_else(|| PathBuf::from("."));
        if p.to_string_lossy().ends_with(".index.json") {
            (dir, shards_of(p)?)
        } else {
            (dir, vec![p.to_path_buf()])
        }
    } else {
        return Err(file_err(p, "no such file or folder"));
    };
    let config = dir.join("config.json");
    if !config.is_file() {
        return Err(file_err(&config, "missing: the checkpoint's config.json is expected beside its weights"));
    }
    Ok(CheckpointPaths { config, weights })
}

fn shards_of(index: &FsPath) -> Result<Vec<PathBuf>> {
    #[derive(serde::Deserialize)]
    struct Index {
        weight_map: HashMap<String, String>,
    }
    let idx: Index = read_json(index)?;
    let dir = index.parent().unwrap_or(FsPath::new("."));
    let mut files: Vec<String> = idx.weight_map.into_values().collect();
    files.sort();
    files.dedup();
    Ok(files.into_iter().map(|f| dir.join(f)).collect())
}

pub(crate) fn file_err(p: &FsPath, msg: impl Into<String>) -> VisionError {
    VisionError::File { file: p.display().to_string(), msg: msg.into() }
}

/// Reads a JSON file into `T`; a bad file gives one line naming it and the field.
pub fn read_json<T: DeserializeOwned>(path: impl AsRef<FsPath>) -> Result<T> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| file_err(path, format!("bad JSON for this config: {e}")))
}

/// Reads a JSON file as an untyped value.
pub fn read_json_value(path: impl AsRef<FsPath>) -> Result<serde_json::Value> {
    read_json(path)
}

/// Opens a safetensors file. A truncated file is reported with the first tensor whose bytes are missing.
pub fn open(path: impl AsRef<FsPath>) -> Result<SafetensorsFile> {
    let path = path.as_ref();
    match SafetensorsFile::open(path) {
        Ok(f) => Ok(f),
        Err(e) => Err(diagnose(path).unwrap_or(VisionError::Nn(e))),
    }
}

/// Opens every file of a checkpoint.
pub fn open_all(paths: &[PathBuf]) -> Result<Vec<SafetensorsFile>> {
    paths.iter().map(open).collect()
}

/// Reads the header of a safetensors file by hand to say which tensor a truncated file lacks.
fn diagnose(path: &FsPath) -> Option<VisionError> {
    let bytes = std::fs::read(path).ok()?;
    if bytes.len() < 8 {
        return Some(file_err(path, format!("truncated: {} bytes, not even the 8-byte header length", bytes.len())));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().ok()?) as usize;
    if bytes.len() < 8 + n {
        return Some(file_err(
            path,
            format!("truncated inside the header ({} of {} header bytes)", bytes.len() - 8, n),
        ));
    }
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).ok()?;
    let have = bytes.len() - 8 - n;
    let mut worst: Option<(String, usize)> = None;
    for (name, v) in &header {
        if name == "__metadata__" {
            continue;
        }
        let end = v.get("data_offsets")?.get(1)?.as_u64()? as usize;
        if end > have && worst.as_ref().is_none_or(|(_, e)| end < *e) {
            worst = Some((name.clone(), end));
        }
    }
    worst.map(|(name, end)| {
        VisionError::Nn(NnError::File {
            file: path.display().to_string(),
            msg: format!("truncated: tensor `{name}` needs data bytes up to {end} but the file holds only {have}"),
        })
    })
}

/// True when some file of `files` holds a tensor named `name`.
pub fn has(files: &[SafetensorsFile], name: &str) -> bool {
    files.iter().any(|f| f.shape(name).is_some())
}

/// Shape of tensor `name` in the first file that holds it.
pub fn shape_of(files: &[SafetensorsFile], name: &str) -> Option<Vec<i64>> {
    files.iter().find_map(|f| f.shape(name))
}

/// What a load did: how many variables were filled and which file tensors under the prefix were not used.
#[derive(Debug, Default, Clone)]
pub struct LoadReport {
    pub loaded: usize,
    pub unused: Vec<String>,
}

/// Fills every variable of `vs` whose name starts with `var_prefix` from the tensor
/// `file_prefix + rest`, where `rest` is the variable name after `var_prefix`.
///
/// Example: a model built under `vs.root() / "vision"` loads from an HF file with
/// `var_prefix = "vision."`, `file_prefix = ""`. Values are converted to the variable's dtype.
/// A missing tensor or a wrong shape is one error naming the file and the tensor.
pub fn load(vs: &VarStore, var_prefix: &str, files: &[SafetensorsFile], file_prefix: &str) -> Result<LoadReport> {
    let r =
        wog_nn::io::load_mapped(vs, files, |n| n.strip_prefix(var_prefix).map(|rest| format!("{file_prefix}{rest}")))?;
    let unused: Vec<String> = r.unused.into_iter().filter(|k| k.starts_with(file_prefix)).collect();
    if let (Some(first_unused), Some(f)) = (unused.first(), files.first()) {
        tracing::debug!(file = %f.path.display(), count = unused.len(), first = %first_unused, "tensors not used by this model");
    }
    Ok(LoadReport { loaded: r.loaded, unused })
}

/// Builds a model in a fresh [`VarStore`] on `device` with `build(root)`, then loads `files`.
pub fn build_and_load<M>(
    device: Device,
    files: &[SafetensorsFile],
    file_prefix: &str,
    build: impl FnOnce(Path) -> Result<M>,
) -> Result<Pretrained<M>> {
    let vs = VarStore::new(device);
    let model = build(vs.root())?;
    let report = load(&vs, "", files, file_prefix)?;
    tracing::info!(loaded = report.loaded, unused = report.unused.len(), "checkpoint loaded");
    Ok(Pretrained { vs, model })
}

/// `vs / "a" / "b" / "c"` for a dotted name `"a.b.c"` (tch forbids dots inside one path component).
pub fn sub<'a>(vs: &Path<'a>, dotted: &str) -> Path<'a> {
    let mut p = vs / dotted.split('.').next().unwrap_or(dotted);
    for part in dotted.split('.').skip(1) {
        p = &p / part;
    }
    p
}
