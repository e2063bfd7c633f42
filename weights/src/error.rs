//! Errors of checkpoint discovery, validation and loading; each names the file or tensor at fault.

use std::fmt;
use std::path::PathBuf;

/// One checkpoint-versus-model disagreement.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mismatch {
    /// The model needs this tensor; the checkpoint lacks it.
    Missing { name: String, shape: Vec<usize> },
    /// The checkpoint holds a tensor the model does not use.
    Unexpected { name: String, shape: Vec<usize> },
    /// Both have it, with different shapes.
    WrongShape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Mismatch::Missing { name, shape } => write!(f, "missing tensor {name} {shape:?}"),
            Mismatch::Unexpected { name, shape } => write!(f, "unexpected tensor {name} {shape:?}"),
            Mismatch::WrongShape {
                name,
                expected,
                found,
            } => {
                write!(
                    f,
                    "wrong shape for {name}: expected {expected:?}, found {found:?}"
                )
            }
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid safetensors file (truncated or corrupt?): {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path} is not a valid GGUF file (truncated or corrupt?): {reason}")]
    BadGguf { path: PathBuf, reason: String },
    #[error("shard index {path} is invalid: {reason}")]
    BadIndex { path: PathBuf, reason: String },
    #[error("no checkpoint in {dir}: expected model.safetensors or model.safetensors.index.json")]
    NoCheckpoint { dir: PathBuf },
    #[error("tensor {name} is in both {first} and {second}")]
    Duplicate {
        name: String,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("tensor {name} in {path} has dtype {dtype}, which is not supported (F32, BF16, F16, F64, I64, I32, U32, U8 are)")]
    UnsupportedDtype {
        name: String,
        path: PathBuf,
        dtype: String,
    },
    #[error("checkpoint does not match the model ({} problem(s)):\n  {}", .0.len(), .0.iter().map(|m| m.to_string()).collect::<Vec<_>>().join("\n  "))]
    Mismatch(Vec<Mismatch>),
    #[error("model {repo} (revision {revision}): cannot get {file}: {reason}")]
    Hub {
        repo: String,
        revision: String,
        file: String,
        reason: String,
    },
    #[error("{path}: sha256 is {found}, expected {expected} (corrupt or not the published file)")]
    Checksum {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("cannot get {what}: {reason}")]
    Fetch { what: String, reason: String },
    #[error("model folder {dir} {reason}")]
    NotAModel { dir: PathBuf, reason: String },
    #[error("tensor {name}: {source}")]
    Tensor {
        name: String,
        #[source]
        source: candle_core::Error,
    },
}
