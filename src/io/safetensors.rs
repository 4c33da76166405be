//! Safetensors files <-> tch tensors, with metadata, fsync and errors that name the file and
//! the tensor. Files written here load in Python's `safetensors` package.
//!
//! tch ships its own helpers, but on safetensors 0.3 without metadata or fsync, and it reads
//! whole files into memory; this module memory-maps on read.

use anyhow::{anyhow, bail, Context, Result};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use tch::{Device, Kind, Tensor};

fn dtype_of(kind: Kind) -> Result<Dtype> {
    Ok(match kind {
        Kind::Bool => Dtype::BOOL,
        Kind::Uint8 => Dtype::U8,
        Kind::Int8 => Dtype::I8,
        Kind::Int16 => Dtype::I16,
        Kind::Int => Dtype::I32,
        Kind::Int64 => Dtype::I64,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Half => Dtype::F16,
        Kind::Float => Dtype::F32,
        Kind::Double => Dtype::F64,
        k => bail!("tensor kind {k:?} cannot be stored in safetensors"),
    })
}

fn kind_of(dtype: Dtype) -> Result<Kind> {
    Ok(match dtype {
        Dtype::BOOL => Kind::Bool,
        Dtype::U8 => Kind::Uint8,
        Dtype::I8 => Kind::Int8,
        Dtype::I16 => Kind::Int16,
        Dtype::I32 => Kind::Int,
        Dtype::I64 => Kind::Int64,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::F16 => Kind::Half,
        Dtype::F32 => Kind::Float,
        Dtype::F64 => Kind::Double,
        d => bail!("safetensors dtype {d:?} is not supported"),
    })
}

/// Host bytes of a tensor (copied to CPU, made contiguous).
pub fn tensor_bytes(t: &Tensor) -> Result<Vec<u8>> {
    let t = t.to_device(Device::Cpu).contiguous();
    let numel = t.numel();
    let mut data = vec![0u8; numel * t.kind().elt_size_in_bytes()];
    t.f_copy_data_u8(&mut data, numel)?;
    Ok(data)
}

/// A host-resident, contiguous tensor seen as a safetensors view: its bytes are borrowed, not
/// copied, so a file is streamed to disk straight from the tensors' memory.
struct HostView<'a> {
    tensor: &'a Tensor,
    dtype: Dtype,
    shape: Vec<usize>,
}

impl safetensors::View for HostView<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        if self.data_len() == 0 {
            return std::borrow::Cow::Borrowed(&[]); // an empty tensor may have no storage at all
        }
        // SAFETY: the tensor is on the host and contiguous (`save` makes it so) and borrowed for
        // the view's lifetime, so its `data_len` bytes at `data_ptr` stay valid and unchanged.
        std::borrow::Cow::Borrowed(unsafe { std::slice::from_raw_parts(self.tensor.data_ptr() as *const u8, self.data_len()) })
    }
    fn data_len(&self) -> usize {
        self.tensor.numel() * self.tensor.kind().elt_size_in_bytes()
    }
}

/// Writes `tensors` (any device) to `path` with optional string metadata: to a temporary name,
/// fsynced, then renamed into place, so a reader that has `path` memory-mapped keeps its
/// (unchanged) old file and never sees a half-written one. Host tensors are streamed from their
/// own memory (no second copy of a multi-GB checkpoint); device tensors are copied to the host
/// first.
pub fn save(path: &Path, tensors: &[(String, Tensor)], metadata: Option<HashMap<String, String>>) -> Result<()> {
    let host: Vec<(&str, Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t.to_device(Device::Cpu).contiguous())).collect();
    let views = host
        .iter()
        .map(|(n, t)| {
            let dtype = dtype_of(t.kind()).with_context(|| format!("tensor {n}"))?;
            Ok((*n, HostView { tensor: t, dtype, shape: t.size().iter().map(|&d| d as usize).collect() }))
        })
        .collect::<Result<Vec<_>>>()?;
    super::durable::replace_atomic_with(path, |tmp| {
        safetensors::serialize_to_file(views, &metadata, tmp).map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
    })
}

/// A memory-mapped safetensors file.
pub struct SafetensorsFile {
    path: std::path::PathBuf,
    mmap: memmap2::Mmap,
    /// Its entry in the SIGBUS handler's list of mappings (see [`super::sigbus`]).
    sigbus_slot: Option<usize>,
}

impl Drop for SafetensorsFile {
    fn drop(&mut self) {
        if let Some(slot) = self.sigbus_slot {
            super::sigbus::unregister(slot);
        }
    }
}

impl SafetensorsFile {
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
        // SAFETY: the file is opened read-only; pwm never writes a file in place (checkpoints and
        // shards are written to temporary names and renamed), so the mapping cannot change
        // under us through pwm itself. Another program truncating it raises SIGBUS, which
        // `sigbus` turns into a message naming the file.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.with_context(|| format!("cannot map {}", path.display()))?;
        safetensors::SafeTensors::deserialize(&mmap)
            .map_err(|e| anyhow!("{} is not a valid safetensors file: {e}", path.display()))?;
        let sigbus_slot = super::sigbus::register(mmap.as_ptr(), mmap.len(), path);
        Ok(Self { path: path.to_path_buf(), mmap, sigbus_slot })
    }

    fn parsed(&self) -> safetensors::SafeTensors<'_> {
        safetensors::SafeTensors::deserialize(&self.mmap).expect("validated in open")
    }

    /// Names of the tensors in the file.
    pub fn names(&self) -> Vec<String> {
        let mut n: Vec<String> = self.parsed().names().into_iter().cloned().collect();
        n.sort();
        n
    }

    /// The string metadata of the header.
    pub fn metadata(&self) -> HashMap<String, String> {
        safetensors::SafeTensors::read_metadata(&self.mmap)
            .ok()
            .and_then(|(_, m)| m.metadata().clone())
            .unwrap_or_default()
    }

    /// Shape and kind of a tensor without reading its data.
    pub fn info(&self, name: &str) -> Result<(Vec<i64>, Kind)> {
        let v = self.view(name)?;
        Ok((v.shape().iter().map(|&d| d as i64).collect(), kind_of(v.dtype())?))
    }

    fn view(&self, name: &str) -> Result<TensorView<'_>> {
        self.parsed().tensor(name).map_err(|_| anyhow!("{}: no tensor named `{name}`", self.path.display()))
    }

    /// Raw little-endian bytes, shape and kind of a tensor, borrowed from the mapping (no copy).
    pub fn raw(&self, name: &str) -> Result<(&[u8], Vec<i64>, Kind)> {
        let v = self.view(name)?;
        let shape = v.shape().iter().map(|&d| d as i64).collect();
        let kind = kind_of(v.dtype())?;
        // Re-borrow the data from the mmap itself so the slice lives as long as `self`.
        let start = v.data().as_ptr() as usize - self.mmap.as_ptr() as usize;
        Ok((&self.mmap[start..start + v.data().len()], shape, kind))
    }

    /// Reads one tensor onto the CPU.
    pub fn tensor(&self, name: &str) -> Result<Tensor> {
        let v = self.view(name)?;
        let shape: Vec<i64> = v.shape().iter().map(|&d| d as i64).collect();
        let kind = kind_of(v.dtype()).with_context(|| format!("{}: tensor `{name}`", self.path.display()))?;
        Tensor::f_from_data_size(v.data(), &shape, kind).with_context(|| format!("{}: tensor `{name}`", self.path.display()))
    }
}

/// Reads every tensor of a file onto the CPU.
pub fn load_all(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let f = SafetensorsFile::open(path)?;
    f.names().into_iter().map(|n| Ok((n.clone(), f.tensor(&n)?))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let a = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]);
        let b = Tensor::from_slice(&[1i64, 2, 3]).to_kind(Kind::Int64);
        let meta = HashMap::from([("format".to_string(), "pwm".to_string())]);
        save(&p, &[("a".into(), a.shallow_clone()), ("b".into(), b.shallow_clone())], Some(meta)).unwrap();
        let f = SafetensorsFile::open(&p).unwrap();
        assert_eq!(f.names(), vec!["a", "b"]);
        assert_eq!(f.metadata()["format"], "pwm");
        assert!(f.tensor("a").unwrap().equal(&a));
        assert!(f.tensor("b").unwrap().equal(&b));
        let e = f.tensor("c").err().unwrap().to_string();
        assert!(e.contains("`c`") && e.contains("t.safetensors"), "{e}");
    }

    #[test]
    fn truncated_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        save(&p, &[("a".into(), Tensor::zeros([100], (Kind::Float, Device::Cpu)))], None).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = SafetensorsFile::open(&p).err().unwrap().to_string();
        assert!(e.contains("t.safetensors") && e.contains("not a valid"), "{e}");
    }
}
