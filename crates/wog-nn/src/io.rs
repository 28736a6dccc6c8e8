//! safetensors checkpoints: load into a [`VarStore`] under the checkpoint's own names, and save atomically.

use crate::{Kind, NnError, Result, Tensor, VarStore};
use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path as FsPath, PathBuf};

/// A memory-mapped safetensors file.
pub struct SafetensorsFile {
    pub path: PathBuf,
    mmap: memmap2::Mmap,
}

impl SafetensorsFile {
    pub fn open(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = std::fs::File::open(&path).map_err(|e| file_err(&path, format!("cannot open: {e}")))?;
        // SAFETY: the file is opened read-only and is not expected to change while mapped.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| file_err(&path, format!("cannot map: {e}")))?;
        SafeTensors::deserialize(&mmap)
            .map_err(|e| file_err(&path, format!("not a valid safetensors file (truncated or corrupt?): {e}")))?;
        Ok(Self { path, mmap })
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.mmap).expect("validated in open")
    }

    pub fn names(&self) -> Vec<String> {
        self.st().names().into_iter().cloned().collect()
    }

    /// The file's `__metadata__` map.
    pub fn metadata(&self) -> HashMap<String, String> {
        SafeTensors::read_metadata(&self.mmap).ok().and_then(|(_, m)| m.metadata().clone()).unwrap_or_default()
    }

    pub fn shape(&self, name: &str) -> Option<Vec<i64>> {
        self.st().tensor(name).ok().map(|v| v.shape().iter().map(|&d| d as i64).collect())
    }

    /// Reads one tensor (on the CPU, in its stored dtype).
    pub fn get(&self, name: &str) -> Result<Tensor> {
        let st = self.st();
        let view = st
            .tensor(name)
            .map_err(|_| NnError::MissingTensor { file: self.path.display().to_string(), name: name.to_string() })?;
        view_to_tensor(&self.path, name, &view)
    }
}

fn file_err(path: &FsPath, msg: String) -> NnError {
    NnError::File { file: path.display().to_string(), msg }
}

fn view_to_tensor(path: &FsPath, name: &str, view: &TensorView) -> Result<Tensor> {
    let kind = match view.dtype() {
        Dtype::F32 => Kind::Float,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::F64 => Kind::Double,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        d => {
            return Err(NnError::Dtype { file: path.display().to_string(), name: name.into(), dtype: format!("{d:?}") })
        }
    };
    let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
    Ok(Tensor::f_from_data_size(view.data(), &shape, kind)?)
}

/// What a load did: tensors of the file that no parameter took.
#[derive(Debug, Default)]
pub struct LoadReport {
    pub loaded: usize,
    pub unused: Vec<String>,
}

/// Copies tensors from safetensors files into every variable of `vs` whose name passes `want`.
///
/// A variable named `n` is read from the tensor `prefix + n` (e.g. prefix `vision_model.`).
/// Values are converted to the variable's dtype. A missing tensor or a wrong shape is an error that
/// names the file and the tensor.
pub fn load_into(
    vs: &VarStore,
    files: &[SafetensorsFile],
    prefix: &str,
    want: impl Fn(&str) -> bool,
) -> Result<LoadReport> {
    let mut report = load_mapped(vs, files, |n| want(n).then(|| format!("{prefix}{n}")))?;
    report.unused.retain(|k| k.starts_with(prefix));
    Ok(report)
}

/// Like [`load_into`], with a free mapping from a variable's name to the file's tensor name
/// (`None`: leave that variable as it is). `unused` lists every tensor of the files nobody took.
pub fn load_mapped(
    vs: &VarStore,
    files: &[SafetensorsFile],
    map: impl Fn(&str) -> Option<String>,
) -> Result<LoadReport> {
    let mut index: HashMap<String, usize> = HashMap::new();
    for (i, f) in files.iter().enumerate() {
        for n in f.names() {
            index.insert(n, i);
        }
    }
    let mut used = std::collections::HashSet::new();
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let first_file = files.first().map(|f| f.path.display().to_string()).unwrap_or_else(|| "<no file>".into());
    let mut report = LoadReport::default();
    for (name, mut var) in vars {
        let Some(key) = map(&name) else { continue };
        let Some(&fi) = index.get(&key) else {
            return Err(NnError::MissingTensor { file: first_file, name: key });
        };
        let file = &files[fi];
        let src = file.get(&key)?;
        if src.size() != var.size() {
            return Err(NnError::ShapeMismatch {
                file: file.path.display().to_string(),
                name: key,
                got: src.size(),
                expected: var.size(),
            });
        }
        crate::no_grad(|| var.copy_(&src.to_kind(var.kind()).to_device(var.device())));
        used.insert(key);
        report.loaded += 1;
    }
    let mut unused: Vec<String> = index.into_keys().filter(|k| !used.contains(k)).collect();
    unused.sort();
    report.unused = unused;
    Ok(report)
}

fn kind_to_dtype(kind: Kind) -> Result<Dtype> {
    Ok(match kind {
        Kind::Float => Dtype::F32,
        Kind::Half => Dtype::F16,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Double => Dtype::F64,
        Kind::Int64 => Dtype::I64,
        Kind::Int => Dtype::I32,
        Kind::Uint8 => Dtype::U8,
        Kind::Bool => Dtype::BOOL,
        k => return Err(NnError::Shape(format!("cannot save tensors of kind {k:?}"))),
    })
}

/// Raw little-endian bytes of a tensor (moved to the CPU, made contiguous).
pub fn tensor_bytes(t: &Tensor) -> Vec<u8> {
    let t = t.detach().to_device(crate::Device::Cpu).contiguous();
    let numel = t.numel();
    let mut buf = vec![0u8; numel * t.kind().elt_size_in_bytes()];
    t.copy_data_u8(&mut buf, numel);
    buf
}

/// Writes `tensors` to `path` atomically: a temp file beside it, fsync, rename, fsync of the folder.
/// Either the old file or the complete new one exists at every moment.
pub fn save_safetensors(
    path: impl AsRef<FsPath>,
    tensors: &[(String, Tensor)],
    metadata: BTreeMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    let mut data: Vec<(String, Vec<u8>, Dtype, Vec<usize>)> = Vec::with_capacity(tensors.len());
    for (n, t) in tensors {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        data.push((n.clone(), tensor_bytes(t), kind_to_dtype(t.kind())?, shape));
    }
    let views: Vec<(String, TensorView)> = data
        .iter()
        .map(|(n, b, d, s)| (n.clone(), TensorView::new(*d, s.clone(), b).expect("consistent sizes")))
        .collect();
    let meta: HashMap<String, String> = metadata.into_iter().collect();
    let bytes = safetensors::serialize(views, &Some(meta)).map_err(|e| file_err(path, format!("serialize: {e}")))?;
    write_atomic(path, &bytes)
}

/// Writes bytes to `path` atomically (temp file in the same folder, fsync, rename, folder fsync).
pub fn write_atomic(path: &FsPath, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(FsPath::new("."));
    std::fs::create_dir_all(dir).map_err(|e| file_err(path, format!("cannot create folder: {e}")))?;
    let tmp =
        dir.join(format!(".{}.tmp{}", path.file_name().and_then(|s| s.to_str()).unwrap_or("file"), std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, format!("cannot create: {e}")))?;
        f.write_all(bytes).map_err(|e| file_err(&tmp, format!("write: {e}")))?;
        f.sync_all().map_err(|e| file_err(&tmp, format!("fsync: {e}")))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, format!("rename from temp file: {e}")))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// All variables of a store, sorted by name.
pub fn named_variables(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}
