//! Quantized checkpoints: one GGUF file (llama.cpp's container, read and written by candle) holding
//! every tensor of a model, the decoder's matrices in block formats (Q8_0, Q4_K, Q4_0) and the rest
//! in F32/F16/BF16. Opening checks the file's length against every tensor's byte range, so a
//! truncated file is an error naming the first tensor it cuts, before anything is loaded.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::quantized::{gguf_file, GgmlDType, QTensor};
use candle_core::{DType, Device, Tensor};

use crate::{check_against, Result, TensorSpec, WeightsError};

/// The file name of a quantized model folder's weights.
pub const QUANTIZED_FILE: &str = "model.gguf";

/// Metadata key naming the quantization (`q8` or `q4`).
pub const QUANTIZATION_KEY: &str = "graspmolmo.quantization";

/// An opened GGUF file: its header (names, block types, shapes, offsets), not its data.
pub struct GgufCheckpoint {
    path: PathBuf,
    content: gguf_file::Content,
}

impl std::fmt::Debug for GgufCheckpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GgufCheckpoint")
            .field("path", &self.path)
            .field("tensors", &self.content.tensor_infos.len())
            .finish()
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> WeightsError {
    WeightsError::BadGguf {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl GgufCheckpoint {
    /// Reads the header of `path` and checks that every tensor's bytes are in the file.
    pub fn open(path: &Path) -> Result<Self> {
        let io = |source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut reader = BufReader::new(file);
        let content =
            gguf_file::Content::read(&mut reader).map_err(|e| bad(path, e.to_string()))?;
        // Sorted, so the error names the same tensor every time.
        let infos: BTreeMap<&String, &gguf_file::TensorInfo> =
            content.tensor_infos.iter().collect();
        for (name, info) in infos {
            let t = info.ggml_dtype;
            let elems = info.shape.elem_count();
            if !elems.is_multiple_of(t.block_size()) {
                return Err(bad(
                    path,
                    format!(
                        "tensor {name} {:?} is not a whole number of {t:?} blocks",
                        info.shape.dims()
                    ),
                ));
            }
            let end = content.tensor_data_offset
                + info.offset
                + (elems / t.block_size() * t.type_size()) as u64;
            if end > len {
                return Err(bad(
                    path,
                    format!("truncated: tensor {name} needs bytes up to {end}, the file has {len}"),
                ));
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            content,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A string metadata entry.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.content
            .metadata
            .get(key)
            .and_then(|v| v.to_string().ok())
            .map(String::as_str)
    }

    /// The stored block type of `name`.
    pub fn block_type(&self, name: &str) -> Option<GgmlDType> {
        self.content.tensor_infos.get(name).map(|i| i.ggml_dtype)
    }

    /// Every stored tensor's name and shape.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.content
            .tensor_infos
            .iter()
            .map(|(n, i)| (n.clone(), i.shape.dims().to_vec()))
            .collect()
    }

    /// Compares the stored tensors with `expected`; one error lists every disagreement.
    pub fn validate(&self, expected: &[TensorSpec]) -> Result<()> {
        check_against(&self.shapes(), expected)
    }

    /// Reads every tensor: block-quantized ones as [`QTensor`]s, the others as tensors in `dtype`.
    pub fn load(&self, dtype: DType, device: &Device) -> Result<QuantizedTensors> {
        let io = |source| WeightsError::Io {
            path: self.path.clone(),
            source,
        };
        let mut reader = BufReader::new(File::open(&self.path).map_err(io)?);
        let mut out = QuantizedTensors::default();
        let mut names: Vec<&String> = self.content.tensor_infos.keys().collect();
        names.sort();
        for name in names {
            let tensor = |e| WeightsError::Tensor {
                name: name.clone(),
                source: e,
            };
            let q = self
                .content
                .tensor(&mut reader, name, device)
                .map_err(tensor)?;
            match q.dtype() {
                GgmlDType::F32 | GgmlDType::F16 | GgmlDType::BF16 => {
                    let t = q
                        .dequantize(device)
                        .and_then(|t| t.to_dtype(dtype))
                        .map_err(tensor)?;
                    out.dense.insert(name.clone(), t);
                }
                _ => {
                    out.blocks.insert(name.clone(), Arc::new(q));
                }
            }
        }
        Ok(out)
    }
}

/// A quantized checkpoint in memory: block-quantized matrices by name, and the other tensors.
#[derive(Debug, Default)]
pub struct QuantizedTensors {
    pub blocks: HashMap<String, Arc<QTensor>>,
    pub dense: HashMap<String, Tensor>,
}

/// Writes `tensors` (in this order) and string `metadata` to `path` atomically.
pub fn write(
    path: &Path,
    metadata: &[(&str, String)],
    tensors: &[(String, Arc<QTensor>)],
) -> Result<()> {
    let tmp = graspmolmo_data::fsutil::temp_beside(path).map_err(|source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let result = (|| -> Result<()> {
        let io = |source| WeightsError::Io {
            path: tmp.clone(),
            source,
        };
        let file = File::create(&tmp).map_err(io)?;
        let mut w = BufWriter::new(file);
        let values: Vec<(&str, gguf_file::Value)> = metadata
            .iter()
            .map(|(k, v)| (*k, gguf_file::Value::String(v.clone())))
            .collect();
        let meta: Vec<(&str, &gguf_file::Value)> = values.iter().map(|(k, v)| (*k, v)).collect();
        let refs: Vec<(&str, &QTensor)> = tensors
            .iter()
            .map(|(n, t)| (n.as_str(), t.as_ref()))
            .collect();
        gguf_file::write(&mut w, &meta, &refs).map_err(|e| bad(&tmp, e.to_string()))?;
        let file = w.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        })
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
