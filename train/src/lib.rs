//! The trainer: fine-tuning Molmo on a weighted mixture of pointing data with the loss, parameter
//! groups, clipping, schedule and AdamW of the original Molmo training code; checkpoints in the
//! Hugging Face layout with the optimizer, scheduler, sampler and RNG state beside them, so a run
//! resumes bit for bit; the paper's datasets as sources (PRISM, TaskGrasp-Image, PixMo); a
//! synthetic pointing set for showing that training learns; its curves (docs/training.md).
//!
//! - `config`: the run's TOML (`RunConfig`; each data source a `SourceKind`).
//! - `data/`: examples, the mixture sampler, the sources (`sources`, `synthetic`) and image
//!   loading (`images`); `batch`: an example as token ids, labels and loss weights.
//! - `trainer`: the trainable model (`TrainModel`) and one example's loss and gradients;
//!   `recompute`: activation checkpointing; `lora`: adapters, their PEFT files and the merge.
//! - `optim` (AdamW, schedule, clipping), `flat` (the flat parameter vector), `groups`.
//! - `dist/`: launch detection and collectives (MPI, NCCL) and the data-parallel step with
//!   ZeRO-1 (`dist::parallel`).
//! - `run`: a run's loop (sources, model, checkpoints, eval); `checkpoint`: their files.
//! - `plan` (memory per GPU), `inspect` (the mixture without a model), `curves` (the PNG).

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod curves;
pub mod data;
pub mod dist;
mod error;
pub mod flat;
pub mod groups;
pub mod inspect;
pub mod lora;
pub mod optim;
pub mod plan;
pub mod recompute;
pub mod run;
pub mod trainer;

pub use error::TrainError;

pub type Result<T> = std::result::Result<T, TrainError>;
