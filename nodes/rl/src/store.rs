//! Named tensors in safetensors files: VarStores (critics, temperature, optimiser
//! moments) and the replay buffer are written with this one module. Loading into a
//! VarStore is strict, as for the actor's checkpoint: every variable must be present with
//! its shape and dtype and finite values, and nothing else may be in the file; a refused
//! file leaves the VarStore unchanged.
//!
//! Files are written to `<path>.tmp` and renamed, so a crash never leaves half a file
//! under the real name.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, View};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// Why named tensors could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: safetensors: {problem}")]
    Format { path: PathBuf, problem: String },
    #[error("{path}: tensor {name}: {problem}")]
    Tensor { path: PathBuf, name: String, problem: String },
}

/// A contiguous CPU copy of a tensor as a safetensors view (f32, f64, i64 or u8).
#[derive(Debug)]
struct Owned {
    tensor: Tensor,
    shape: Vec<usize>,
    dtype: Dtype,
}

impl Owned {
    fn new(t: &Tensor) -> Result<Self, String> {
        let tensor = t.detach().to_device(Device::Cpu).contiguous();
        let dtype = match tensor.kind() {
            Kind::Float => Dtype::F32,
            Kind::Double => Dtype::F64,
            Kind::Int64 => Dtype::I64,
            Kind::Uint8 => Dtype::U8,
            k => return Err(format!("kind {k:?} is not stored")),
        };
        let shape = tensor.size().iter().map(|&d| d as usize).collect();
        Ok(Self { tensor, shape, dtype })
    }
}

impl View for Owned {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        // Copied one tensor at a time as the file is written, so at most one tensor's
        // bytes exist twice.
        let mut out = vec![0u8; self.data_len()];
        // Cannot fail: the tensor is contiguous, on the CPU, and `out` has its size.
        let _ = self.tensor.f_copy_data_u8(&mut out, self.tensor.numel());
        out.into()
    }
    fn data_len(&self) -> usize {
        self.tensor.numel() * self.tensor.kind().elt_size_in_bytes()
    }
}

/// Writes `tensors` (any device; copied to the CPU) and string `metadata` to `path`.
pub fn write(path: &Path, tensors: &[(String, Tensor)], metadata: HashMap<String, String>) -> Result<(), StoreError> {
    let views = tensors
        .iter()
        .map(|(name, t)| {
            Owned::new(t).map(|v| (name.clone(), v)).map_err(|problem| StoreError::Tensor {
                path: path.to_path_buf(),
                name: name.clone(),
                problem,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let io = |source| StoreError::Io { path: path.to_path_buf(), source };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = tmp_path(path);
    let meta = if metadata.is_empty() { None } else { Some(metadata) };
    safetensors::tensor::serialize_to_file(views, &meta, &tmp)
        .map_err(|e| StoreError::Format { path: path.to_path_buf(), problem: format!("{e:?}") })?;
    std::fs::rename(&tmp, path).map_err(io)
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Tensors by name.
pub type Named = HashMap<String, Tensor>;

/// A file's tensors (on the CPU) and string metadata.
pub fn read(path: &Path) -> Result<(Named, HashMap<String, String>), StoreError> {
    let bytes = std::fs::read(path).map_err(|source| StoreError::Io { path: path.to_path_buf(), source })?;
    let fmt =
        |e: safetensors::SafeTensorError| StoreError::Format { path: path.to_path_buf(), problem: format!("{e:?}") };
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(fmt)?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let st = SafeTensors::deserialize(&bytes).map_err(fmt)?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let t = Tensor::try_from(view).map_err(|e| StoreError::Tensor {
            path: path.to_path_buf(),
            name: name.clone(),
            problem: e.to_string(),
        })?;
        out.insert(name, t);
    }
    Ok((out, metadata))
}

/// The VarStore's variables, sorted by name.
pub fn named_variables(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Writes every variable of `vs` under its VarStore name.
pub fn save_vars(vs: &VarStore, path: &Path) -> Result<(), StoreError> {
    write(path, &named_variables(vs), HashMap::new())
}

/// Loads `path` into `vs` strictly (see the module doc).
pub fn load_vars(vs: &mut VarStore, path: &Path) -> Result<(), StoreError> {
    let (tensors, _) = read(path)?;
    load_named(vs, tensors, path)
}

/// Strictly copies `tensors` into the variables of `vs` (`path` names the source in
/// errors). Checks everything before changing anything.
pub fn load_named(vs: &mut VarStore, mut tensors: HashMap<String, Tensor>, path: &Path) -> Result<(), StoreError> {
    let err = |name: &str, problem: String| StoreError::Tensor { path: path.to_path_buf(), name: name.into(), problem };
    let vars = named_variables(vs);
    let mut pairs = Vec::with_capacity(vars.len());
    for (name, var) in vars {
        let t = tensors.remove(&name).ok_or_else(|| err(&name, "missing from the file".into()))?;
        if t.size() != var.size() {
            return Err(err(&name, format!("shape {:?}, the network needs {:?}", t.size(), var.size())));
        }
        if t.kind() != var.kind() {
            return Err(err(&name, format!("kind {:?}, the network needs {:?}", t.kind(), var.kind())));
        }
        let bad = t.isfinite().logical_not().sum(Kind::Int64).int64_value(&[]);
        if bad > 0 {
            return Err(err(&name, format!("{bad} non-finite values")));
        }
        pairs.push((var, t));
    }
    if let Some(extra) = tensors.keys().min() {
        return Err(err(extra, "not a variable of this network".into()));
    }
    tch::no_grad(|| {
        for (mut var, t) in pairs {
            var.copy_(&t.to_device(var.device()));
        }
    });
    Ok(())
}
