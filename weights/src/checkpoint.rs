//! Opening a model directory's safetensors (one file or an index plus shards), memory-mapped.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use memmap2::{Mmap, UncheckedAdvice};
use safetensors::SafeTensors;

use crate::{check_against, Mismatch, Result, TensorSpec, WeightsError};

pub const SINGLE_FILE: &str = "model.safetensors";
pub const INDEX_FILE: &str = "model.safetensors.index.json";

/// Where one tensor lives: which file, its stored dtype and shape, its absolute byte range.
#[derive(Debug, Clone)]
pub struct TensorEntry {
    pub file: usize,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub start: usize,
    pub end: usize,
}

/// The memory-mapped safetensors files of one checkpoint and the location of every tensor.
pub struct Checkpoint {
    files: Vec<(PathBuf, Mmap)>,
    tensors: BTreeMap<String, TensorEntry>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field(
                "files",
                &self.files.iter().map(|(p, _)| p).collect::<Vec<_>>(),
            )
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

fn map_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::F32 => DType::F32,
        S::BF16 => DType::BF16,
        S::F16 => DType::F16,
        S::F64 => DType::F64,
        S::I64 => DType::I64,
        S::I32 => DType::I32,
        S::U32 => DType::U32,
        S::U8 => DType::U8,
        _ => return None,
    })
}

fn mmap_file(path: &Path) -> Result<Mmap> {
    let io = |source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    // SAFETY: the file is opened read-only; a checkpoint modified while mapped is the user's
    // responsibility, as in every mmap-based loader (safetensors, candle, PyTorch).
    unsafe { Mmap::map(&file) }.map_err(io)
}

#[derive(serde::Deserialize)]
struct IndexFile {
    #[serde(default)]
    metadata: HashMap<String, serde_json::Value>,
    weight_map: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Opens `dir/model.safetensors.index.json` and its shards, or else `dir/model.safetensors`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let index = dir.join(INDEX_FILE);
        if index.is_file() {
            return Self::open_index(&index);
        }
        let single = dir.join(SINGLE_FILE);
        if single.is_file() {
            return Self::open_files(&[single]);
        }
        Err(WeightsError::NoCheckpoint {
            dir: dir.to_path_buf(),
        })
    }

    /// Opens a shard index; every tensor it lists must be in the shard it names.
    pub fn open_index(index_path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(index_path).map_err(|source| WeightsError::Io {
            path: index_path.to_path_buf(),
            source,
        })?;
        let bad = |reason: String| WeightsError::BadIndex {
            path: index_path.to_path_buf(),
            reason,
        };
        let index: IndexFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let dir = index_path.parent().unwrap_or(Path::new("."));
        let mut shard_names: Vec<&String> = index.weight_map.values().collect();
        shard_names.sort();
        shard_names.dedup();
        if shard_names
            .iter()
            .any(|s| s.contains('/') || s.contains('\\'))
        {
            return Err(bad("shard names must be plain file names".into()));
        }
        let paths: Vec<PathBuf> = shard_names.iter().map(|s| dir.join(s)).collect();
        let all = Self::open_files(&paths)?;
        let mut tensors = BTreeMap::new();
        for (name, shard) in &index.weight_map {
            let file = shard_names.iter().position(|s| *s == shard).unwrap_or(0);
            match all.tensors.get(name) {
                Some(e) if e.file == file => {
                    tensors.insert(name.clone(), e.clone());
                }
                Some(e) => {
                    return Err(bad(format!(
                        "{name} is listed in {shard} but stored in {}",
                        all.files[e.file].0.display()
                    )))
                }
                None => {
                    return Err(bad(format!(
                        "{name} is listed in {shard} but not stored there"
                    )))
                }
            }
        }
        let unlisted = all.tensors.len() - tensors.len();
        if unlisted > 0 {
            tracing::warn!(
                "{unlisted} tensor(s) in the shards are not listed in {}; ignoring them",
                index_path.display()
            );
        }
        let ckpt = Checkpoint {
            files: all.files,
            tensors,
        };
        if let Some(total) = index.metadata.get("total_size").and_then(|v| v.as_u64()) {
            let stored: u64 = ckpt
                .tensors
                .values()
                .map(|e| (e.end - e.start) as u64)
                .sum();
            if stored != total {
                return Err(bad(format!(
                    "metadata.total_size is {total} bytes but the listed tensors take {stored}"
                )));
            }
        }
        Ok(ckpt)
    }

    /// Opens the given safetensors files; a tensor name may appear in only one of them.
    pub fn open_files(paths: &[PathBuf]) -> Result<Self> {
        let mut files = Vec::with_capacity(paths.len());
        let mut tensors = BTreeMap::new();
        for (fi, path) in paths.iter().enumerate() {
            let mmap = mmap_file(path)?;
            let corrupt = |reason: String| WeightsError::Corrupt {
                path: path.clone(),
                reason,
            };
            let (header_len, meta) =
                SafeTensors::read_metadata(&mmap).map_err(|e| corrupt(format!("{e:?}")))?;
            let base = 8 + header_len;
            for (name, info) in meta.tensors() {
                let dtype =
                    map_dtype(info.dtype).ok_or_else(|| WeightsError::UnsupportedDtype {
                        name: name.clone(),
                        path: path.clone(),
                        dtype: format!("{:?}", info.dtype),
                    })?;
                let entry = TensorEntry {
                    file: fi,
                    dtype,
                    shape: info.shape.clone(),
                    start: base + info.data_offsets.0,
                    end: base + info.data_offsets.1,
                };
                if let Some(prev) = tensors.insert(name.clone(), entry) {
                    return Err(WeightsError::Duplicate {
                        name,
                        first: paths[prev.file].clone(),
                        second: path.clone(),
                    });
                }
            }
            files.push((path.clone(), mmap));
        }
        Ok(Checkpoint { files, tensors })
    }

    /// The files backing this checkpoint.
    pub fn paths(&self) -> Vec<&Path> {
        self.files.iter().map(|(p, _)| p.as_path()).collect()
    }

    pub fn entry(&self, name: &str) -> Option<&TensorEntry> {
        self.tensors.get(name)
    }

    /// Every stored tensor (name and shape), sorted by name.
    pub fn specs(&self) -> Vec<TensorSpec> {
        self.tensors
            .iter()
            .map(|(n, e)| TensorSpec {
                name: n.clone(),
                shape: e.shape.clone(),
            })
            .collect()
    }

    /// Compares the stored tensors with `expected`; one error lists every disagreement.
    pub fn validate(&self, expected: &[TensorSpec]) -> Result<()> {
        let found: BTreeMap<String, Vec<usize>> = self
            .tensors
            .iter()
            .map(|(n, e)| (n.clone(), e.shape.clone()))
            .collect();
        check_against(&found, expected)
    }

    /// Loads one tensor (one copy out of the mapping) converted to `dtype`.
    pub fn load(&self, name: &str, dtype: DType, device: &Device) -> Result<Tensor> {
        let e = self.tensors.get(name).ok_or_else(|| {
            WeightsError::Mismatch(vec![Mismatch::Missing {
                name: name.to_string(),
                shape: vec![],
            }])
        })?;
        let (_, mmap) = &self.files[e.file];
        let bytes = &mmap[e.start..e.end];
        let tensor = Tensor::from_raw_buffer(bytes, e.dtype, &e.shape, device)
            .and_then(|t| t.to_dtype(dtype))
            .map_err(|source| WeightsError::Tensor {
                name: name.to_string(),
                source,
            })?;
        release_pages(mmap, e.start, e.end);
        Ok(tensor)
    }

    /// A var builder that loads lazily from this checkpoint, checking each requested shape.
    pub fn into_var_builder(self, dtype: DType, device: &Device) -> candle_nn::VarBuilder<'static> {
        candle_nn::VarBuilder::from_backend(Box::new(self), dtype, device.clone())
    }
}

/// Drops the mapped pages of a range once it has been copied, so the page cache of a loaded
/// tensor does not stay in this process's resident set next to its copy.
fn release_pages(mmap: &Mmap, start: usize, end: usize) {
    const PAGE: usize = 4096;
    let lo = start.div_ceil(PAGE) * PAGE;
    let hi = end / PAGE * PAGE;
    if hi > lo {
        // SAFETY: the mapping is private and read-only; dropping its pages only makes later reads
        // fault them in again from the file.
        let _ = unsafe { mmap.unchecked_advise_range(UncheckedAdvice::DontNeed, lo, hi - lo) };
    }
}

impl SimpleBackend for Checkpoint {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            None => candle_core::bail!("missing tensor {name} (expected shape {:?})", s.dims()),
            Some(e) if e.shape != s.dims() => {
                candle_core::bail!(
                    "tensor {name}: expected shape {:?}, found {:?}",
                    s.dims(),
                    e.shape
                )
            }
            Some(_) => self
                .load(name, dtype, dev)
                .map_err(|e| candle_core::Error::Msg(e.to_string())),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A tensor a streamed safetensors file will hold.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SafetensorsEntry {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

fn safetensors_dtype(dtype: DType) -> Option<&'static str> {
    Some(match dtype {
        DType::F32 => "F32",
        DType::BF16 => "BF16",
        DType::F16 => "F16",
        _ => return None,
    })
}

/// Writes a safetensors file whose header lists `entries`, asking `produce(i)` for entry `i`'s
/// tensor only when its bytes are written: one tensor in memory at a time (a checkpoint gathered
/// tensor by tensor from the ranks). Atomic: a temp file beside `path`, renamed when complete.
pub fn write_safetensors_streaming(
    path: &Path,
    entries: &[SafetensorsEntry],
    mut produce: impl FnMut(usize) -> Result<Tensor>,
) -> Result<()> {
    use std::io::Write;
    crate::fsutil::write_atomic_with(path, |w, tmp| {
        let bad = |reason: String| WeightsError::Corrupt {
            path: tmp.to_path_buf(),
            reason,
        };
        let io = |source| WeightsError::Io {
            path: tmp.to_path_buf(),
            source,
        };
        let mut header = serde_json::Map::new();
        let mut offset = 0usize;
        for e in entries {
            let dtype = safetensors_dtype(e.dtype).ok_or_else(|| {
                bad(format!(
                    "tensor {}: dtype {:?} not written",
                    e.name, e.dtype
                ))
            })?;
            let size = e.shape.iter().product::<usize>() * e.dtype.size_in_bytes();
            header.insert(
                e.name.clone(),
                serde_json::json!({"dtype": dtype, "shape": e.shape, "data_offsets": [offset, offset + size]}),
            );
            offset += size;
        }
        header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
        let mut json = serde_json::to_vec(&header).map_err(|e| bad(e.to_string()))?;
        // The data starts 8-byte aligned, as the safetensors writer pads its header.
        json.resize(json.len().div_ceil(8) * 8, b' ');
        w.write_all(&(json.len() as u64).to_le_bytes())
            .map_err(io)?;
        w.write_all(&json).map_err(io)?;
        for (i, e) in entries.iter().enumerate() {
            let t = produce(i)?;
            if t.dtype() != e.dtype || t.dims() != e.shape.as_slice() {
                return Err(bad(format!(
                    "tensor {}: produced {:?} {:?}, the header says {:?} {:?}",
                    e.name,
                    t.dtype(),
                    t.dims(),
                    e.dtype,
                    e.shape
                )));
            }
            let tensor_err = |source| WeightsError::Tensor {
                name: e.name.clone(),
                source,
            };
            let flat = t.flatten_all().map_err(tensor_err)?;
            let bytes: Vec<u8> = match e.dtype {
                DType::F32 => flat
                    .to_vec1::<f32>()
                    .map_err(tensor_err)?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                DType::BF16 => flat
                    .to_vec1::<half::bf16>()
                    .map_err(tensor_err)?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                _ => flat
                    .to_vec1::<half::f16>()
                    .map_err(tensor_err)?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            };
            w.write_all(&bytes).map_err(io)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod streaming_tests {
    use super::*;

    #[test]
    fn a_streamed_file_reads_back_and_a_bad_tensor_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let a = Tensor::arange(0f32, 6.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3))
            .unwrap();
        let b = Tensor::new(&[1.5f32, -2.0, 3.25], &Device::Cpu)
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap();
        let entries = [
            SafetensorsEntry {
                name: "z.weight".into(),
                dtype: DType::F32,
                shape: vec![2, 3],
            },
            SafetensorsEntry {
                name: "a.bias".into(),
                dtype: DType::BF16,
                shape: vec![3],
            },
        ];
        let tensors = [a.clone(), b.clone()];
        write_safetensors_streaming(&path, &entries, |i| Ok(tensors[i].clone())).unwrap();
        let back = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        assert_eq!(
            back["z.weight"].to_vec2::<f32>().unwrap(),
            a.to_vec2::<f32>().unwrap()
        );
        assert_eq!(back["a.bias"].dtype(), DType::BF16);
        assert_eq!(
            back["a.bias"]
                .to_dtype(DType::F32)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            vec![1.5, -2.0, 3.25]
        );
        let other = dir.path().join("other.safetensors");
        let e = write_safetensors_streaming(&other, &entries, |_| Ok(a.clone())).unwrap_err();
        assert!(e.to_string().contains("a.bias"), "{e}");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no partial file left"
        );
    }
}
