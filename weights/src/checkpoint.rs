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
