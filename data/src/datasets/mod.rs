//! Readers of the paper's datasets, as the reference builds samples from them
//! (`docs/design/graspmolmo-pipeline.md` §3.7-§3.13, §4): [`prism`] (the allenai/PRISM Hugging Face
//! layout, scenes read straight out of the tar shards) and [`taskgrasp`] (TaskGrasp-Image). Each
//! yields evaluation samples (frame, cloud, candidates, label) and training examples (image,
//! prompt, target). Nothing is loaded whole: a sample reads only its scene and view.

pub mod parquet;
pub mod pixmo;
pub mod prism;
pub mod synthetic;
pub mod tar_index;
pub mod taskgrasp;

use std::path::PathBuf;

/// The prompt prefix of every GraspMolmo sample (§3.10).
pub const PROMPT_PREFIX: &str = "Point to the grasp that would accomplish the following task: ";

/// Why one sample cannot be built; an evaluation counts it as incorrect and goes on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    #[error("scene {scene_path} is in no tar of the dataset")]
    MissingScene { scene_path: String },
    #[error("{path}: not a readable HDF5 scene: {reason}")]
    CorruptHdf5 { path: String, reason: String },
    #[error("{path}: the scene has no {what}")]
    Missing { path: String, what: String },
    #[error("{path}: {reason}")]
    BadView { path: String, reason: String },
    #[error("{path}: cannot read {what}: {reason}")]
    Io {
        path: PathBuf,
        what: String,
        reason: String,
    },
}

impl SampleError {
    /// The short reason code that results files and summaries use.
    pub fn code(&self) -> &'static str {
        match self {
            SampleError::MissingScene { .. } => "missing_scene",
            SampleError::CorruptHdf5 { .. } => "corrupt_hdf5",
            SampleError::Missing { what, .. } if what.starts_with("obs") => "missing_obs",
            SampleError::Missing { what, .. } if what.starts_with("view") => "missing_view",
            SampleError::Missing { .. } => "missing_data",
            SampleError::BadView { .. } => "bad_view",
            SampleError::Io { .. } => "io_error",
        }
    }
}

/// Runs `f`, a call into a third-party reader (the HDF5 and parquet crates) that can panic on
/// malformed files, turning such a panic into its message so that the caller returns a typed
/// error naming the file. Only for those readers: a panic in our own code is a bug to fix.
pub(crate) fn third_party<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic".into())
    })
}
