//! Errors of building and running the networks; messages name the field, tensor or index at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read config {path}: {reason}")]
    Config { path: PathBuf, reason: String },
    #[error("unsupported config: {field} = {value} ({why})")]
    Unsupported {
        field: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("{what} has shape {found:?}, expected {expected}")]
    Shape {
        what: &'static str,
        found: Vec<usize>,
        expected: String,
    },
    #[error("image_input_idx entry {entry} is {value}, past the sequence of length {seq_len}")]
    ImageIndexOutOfRange {
        entry: usize,
        value: i64,
        seq_len: usize,
    },
    #[error("image_input_idx position {value} is used twice")]
    ImageIndexDuplicate { value: i64 },
    #[error("token id {id} at position {position} is outside the embedding table of {rows} rows")]
    TokenOutOfRange {
        id: u32,
        position: usize,
        rows: usize,
    },
    #[error("sequence of {len} positions exceeds max_position_embeddings = {max}")]
    TooLong { len: usize, max: usize },
    #[error("empty prompt: at least one token is needed")]
    EmptyPrompt,
    #[error("invalid generation setting: {0}")]
    Generation(String),
    #[error("generation was cancelled after {tokens} tokens")]
    Cancelled { tokens: usize },
    #[error("point {index} of the cloud is not finite (NaN or infinite coordinates); drop such points first")]
    NonFinitePoint { index: usize },
    #[error(
        "the cloud has {found} points; the proposer samples {needed} and needs at least that many"
    )]
    TooFewPoints { found: usize, needed: usize },
    #[error("invalid sampling: {0}")]
    Sampling(String),
    #[error("{path} holds {stored} weights, but {requested} was asked for (pass --dtype {stored}, or quantize the dense checkpoint again)")]
    FormatMismatch {
        path: PathBuf,
        stored: String,
        requested: String,
    },
    #[error(transparent)]
    Weights(#[from] graspmolmo_weights::WeightsError),
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;
