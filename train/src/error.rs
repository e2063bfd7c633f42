//! Errors of the trainer; each names the config key, file, example or tensor at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid run config: {0}")]
    Config(String),
    #[error("data source {source_name}: {reason}")]
    Data { source_name: String, reason: String },
    #[error("example {index} of {source_name}: {reason}")]
    Example {
        source_name: String,
        index: usize,
        reason: String,
    },
    #[error("distributed run: {0}")]
    Distributed(String),
    #[error("non-finite value: {0}; stopping (the last good checkpoint is kept)")]
    NonFinite(String),
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The run folder is another process's (or cannot be locked).
    #[error(transparent)]
    Lock(#[from] graspmolmo_data::lock::LockError),
    #[error(transparent)]
    DataPipeline(#[from] graspmolmo_data::DataError),
    #[error(transparent)]
    Model(#[from] graspmolmo_model::ModelError),
    #[error(transparent)]
    Weights(#[from] graspmolmo_weights::WeightsError),
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}
