//! The trainer: fine-tuning Molmo on a weighted mixture of pointing data with the loss, parameter
//! groups, clipping, schedule and AdamW of the original Molmo training code; checkpoints in the
//! Hugging Face layout with the optimizer, scheduler, sampler and RNG state beside them, so a run
//! resumes bit for bit; the paper's datasets as sources (PRISM, TaskGrasp-Image); and a synthetic
//! pointing dataset for showing that training learns; its curves (`curves`: metrics.jsonl drawn
//! as a PNG).

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod curves;
pub mod data;
pub mod dist;
mod error;
pub mod flat;
pub mod groups;
pub mod images;
pub mod inspect;
pub mod optim;
pub mod parallel;
pub mod plan;
pub mod recompute;
pub mod run;
pub mod sources;
pub mod synthetic;
pub mod trainer;

pub use error::TrainError;

pub type Result<T> = std::result::Result<T, TrainError>;
