//! Quantized checkpoints: one GGUF file (llama.cpp's container, read and written by candle) holding
//! every tensor of a model, the decoder's matrices in block formats (Q8_0, Q4_K, Q4_0) and the rest
//! in F32/F16/BF16. Opening checks the file's length against every tensor's byte range, so a
//! truncated file is an error naming the first tensor it cuts, before anything is loaded.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Write};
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
            let elems = info
                .shape
                .dims()
                .iter()
                .try_fold(1usize, |n, &d| n.checked_mul(d))
                .ok_or_else(|| {
                    bad(
                        path,
                        format!(
                            "tensor {name} {:?} has more elements than fit in memory",
                            info.shape.dims()
                        ),
                    )
                })?;
            if elems == 0 {
                return Err(bad(
                    path,
                    format!("tensor {name} {:?} has no elements", info.shape.dims()),
                ));
            }
            if !elems.is_multiple_of(t.block_size()) {
                return Err(bad(
                    path,
                    format!(
                        "tensor {name} {:?} is not a whole number of {t:?} blocks",
                        info.shape.dims()
                    ),
                ));
            }
            let end = (elems / t.block_size())
                .checked_mul(t.type_size())
                .and_then(|bytes| content.tensor_data_offset.checked_add(bytes as u64))
                .and_then(|end| end.checked_add(info.offset));
            if end.is_none_or(|end| end > len) {
                return Err(bad(
                    path,
                    format!(
                        "truncated: tensor {name} needs bytes up to {}, the file has {len}",
                        end.map_or("beyond 2^64".to_string(), |e| e.to_string())
                    ),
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

/// A tensor's entry in a GGUF header: name, shape and block type, known before its data.
#[derive(Debug, Clone)]
pub struct GgufEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: GgmlDType,
}

impl GgufEntry {
    /// Bytes of the tensor's data (whole blocks; an error if the row length does not divide).
    fn bytes(&self, path: &Path) -> Result<usize> {
        let elems: usize = self.shape.iter().product();
        let block = self.dtype.block_size();
        if !elems.is_multiple_of(block) {
            return Err(bad(
                path,
                format!(
                    "tensor {}: {elems} values are not whole {:?} blocks of {block}",
                    self.name, self.dtype
                ),
            ));
        }
        Ok(elems / block * self.dtype.type_size())
    }
}

/// ggml's type id of a block type (candle keeps its table private; these are ggml.h's).
fn type_id(t: GgmlDType) -> u32 {
    match t {
        GgmlDType::F32 => 0,
        GgmlDType::F16 => 1,
        GgmlDType::Q4_0 => 2,
        GgmlDType::Q4_1 => 3,
        GgmlDType::Q5_0 => 6,
        GgmlDType::Q5_1 => 7,
        GgmlDType::Q8_0 => 8,
        GgmlDType::Q8_1 => 9,
        GgmlDType::Q2K => 10,
        GgmlDType::Q3K => 11,
        GgmlDType::Q4K => 12,
        GgmlDType::Q5K => 13,
        GgmlDType::Q6K => 14,
        GgmlDType::Q8K => 15,
        GgmlDType::BF16 => 30,
    }
}

/// GGUF aligns the data section and each tensor to this many bytes (candle's and llama.cpp's
/// default).
const ALIGNMENT: usize = 32;

fn padding(len: usize) -> usize {
    (ALIGNMENT - len % ALIGNMENT) % ALIGNMENT
}

/// Writes `tensors` (in this order) and string `metadata` to `path` atomically.
pub fn write(
    path: &Path,
    metadata: &[(&str, String)],
    tensors: &[(String, Arc<QTensor>)],
) -> Result<()> {
    let entries: Vec<GgufEntry> = tensors
        .iter()
        .map(|(name, t)| GgufEntry {
            name: name.clone(),
            shape: t.shape().dims().to_vec(),
            dtype: t.dtype(),
        })
        .collect();
    write_streaming(path, metadata, &entries, |i| Ok(tensors[i].1.clone()))
}

/// Writes a GGUF file (version 2, the layout of candle's writer) whose header lists `entries`,
/// asking `produce(i)` for entry `i`'s tensor only when its data is written: one tensor in
/// memory at a time. Atomic: a temp file beside `path`, renamed when complete.
pub fn write_streaming(
    path: &Path,
    metadata: &[(&str, String)],
    entries: &[GgufEntry],
    mut produce: impl FnMut(usize) -> Result<Arc<QTensor>>,
) -> Result<()> {
    crate::fsutil::write_atomic_with(path, |w, tmp| {
        let io = |source| WeightsError::Io {
            path: tmp.to_path_buf(),
            source,
        };
        let mut header = Vec::new();
        let string = |out: &mut Vec<u8>, s: &str| {
            out.extend((s.len() as u64).to_le_bytes());
            out.extend(s.as_bytes());
        };
        header.extend(0x4655_4747u32.to_le_bytes());
        header.extend(2u32.to_le_bytes());
        header.extend((entries.len() as u64).to_le_bytes());
        header.extend((metadata.len() as u64).to_le_bytes());
        for (key, value) in metadata {
            string(&mut header, key);
            header.extend(8u32.to_le_bytes()); // value type: string
            string(&mut header, value);
        }
        let mut sizes = Vec::with_capacity(entries.len());
        let mut offset = 0usize;
        for e in entries {
            string(&mut header, &e.name);
            header.extend((e.shape.len() as u32).to_le_bytes());
            for &d in e.shape.iter().rev() {
                header.extend((d as u64).to_le_bytes());
            }
            header.extend(type_id(e.dtype).to_le_bytes());
            header.extend((offset as u64).to_le_bytes());
            let size = e.bytes(tmp)?;
            sizes.push(size);
            offset += size + padding(size);
        }
        header.resize(header.len() + padding(header.len()), 0);
        w.write_all(&header).map_err(io)?;
        for (i, (e, &size)) in entries.iter().zip(&sizes).enumerate() {
            let t = produce(i)?;
            if t.dtype() != e.dtype || t.shape().dims() != e.shape.as_slice() {
                return Err(bad(
                    tmp,
                    format!(
                        "tensor {}: produced {:?} {:?}, the header says {:?} {:?}",
                        e.name,
                        t.dtype(),
                        t.shape().dims(),
                        e.dtype,
                        e.shape
                    ),
                ));
            }
            let data = t.data().map_err(|source| WeightsError::Tensor {
                name: e.name.clone(),
                source,
            })?;
            if data.len() != size {
                return Err(bad(
                    tmp,
                    format!("tensor {}: {} bytes, expected {size}", e.name, data.len()),
                ));
            }
            w.write_all(&data).map_err(io)?;
            w.write_all(&[0u8; ALIGNMENT][..padding(size)])
                .map_err(io)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_without_elements_or_past_the_file_are_refused_on_open() {
        // Found by the `gguf` target (docs/fuzzing.md): a tensor of shape [2^57 + 3, 0]; loading
        // it reached candle's reader with a dangling pointer for no data (an abort).
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fuzz/regressions/gguf/crash-f35aa4a1e368a1");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.gguf");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        let e = GgufCheckpoint::open(&path).unwrap_err().to_string();
        assert!(
            e.contains("model.gguf")
                && e.contains("tensor model.a.weight")
                && e.contains("has no elements"),
            "{e}"
        );
        // The same with a second dimension of 2: 2^60 bytes, past the file's end.
        let mut big = bytes.clone();
        let at = bytes
            .windows(14)
            .position(|w| w == b"model.a.weight")
            .unwrap()
            + 14
            + 4
            + 8;
        big[at..at + 8].copy_from_slice(&2u64.to_le_bytes());
        std::fs::write(&path, &big).unwrap();
        let e = GgufCheckpoint::open(&path).unwrap_err().to_string();
        assert!(e.contains("truncated: tensor model.a.weight"), "{e}");
    }

    /// Our streaming writer gives the bytes of candle's writer, which candle reads back.
    #[test]
    fn streaming_writer_matches_candles_writer() {
        let dir = std::env::temp_dir().join(format!("gguf-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let dev = Device::Cpu;
        let values: Vec<f32> = (0..64 * 96)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let t = Tensor::from_vec(values, (64, 96), &dev).unwrap();
        let tensors: Vec<(String, Arc<QTensor>)> = [
            ("a.weight", GgmlDType::Q8_0),
            ("b.weight", GgmlDType::Q4_0),
            ("c", GgmlDType::F32),
            ("d", GgmlDType::BF16),
        ]
        .into_iter()
        .map(|(n, ty)| {
            let src = if ty == GgmlDType::BF16 {
                t.to_dtype(DType::BF16).unwrap()
            } else {
                Tensor::from_vec(
                    t.narrow(0, 0, 33)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                    (33, 96),
                    &dev,
                )
                .unwrap()
            };
            (
                n.to_string(),
                Arc::new(QTensor::quantize(&src, ty).unwrap()),
            )
        })
        .collect();
        let meta = [
            (QUANTIZATION_KEY, "q8".to_string()),
            ("general.architecture", "molmo".into()),
        ];
        let ours = dir.join("ours.gguf");
        write(&ours, &meta, &tensors).unwrap();
        let mut theirs = std::io::Cursor::new(Vec::new());
        let values: Vec<(&str, gguf_file::Value)> = meta
            .iter()
            .map(|(k, v)| (*k, gguf_file::Value::String(v.clone())))
            .collect();
        let meta_refs: Vec<(&str, &gguf_file::Value)> =
            values.iter().map(|(k, v)| (*k, v)).collect();
        let refs: Vec<(&str, &QTensor)> = tensors
            .iter()
            .map(|(n, t)| (n.as_str(), t.as_ref()))
            .collect();
        gguf_file::write(&mut theirs, &meta_refs, &refs).unwrap();
        assert_eq!(std::fs::read(&ours).unwrap(), theirs.into_inner());
        let g = GgufCheckpoint::open(&ours).unwrap();
        assert_eq!(g.metadata(QUANTIZATION_KEY), Some("q8"));
        assert_eq!(g.block_type("b.weight"), Some(GgmlDType::Q4_0));
        // A produced tensor that disagrees with its header entry is an error, and no file stays.
        let bad_path = dir.join("bad.gguf");
        let entries = vec![GgufEntry {
            name: "a.weight".into(),
            shape: vec![64, 96],
            dtype: GgmlDType::Q8_0,
        }];
        let err = write_streaming(&bad_path, &meta, &entries, |_| Ok(tensors[0].1.clone()))
            .unwrap_err()
            .to_string();
        assert!(err.contains("a.weight"), "{err}");
        assert!(!bad_path.exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
