//! The GraspMolmo predictor as a library a robot program can depend on (no renderer, dataset
//! format or web server in its dependencies): turning processor outputs into model inputs
//! (`inputs`), Molmo on an image and a prompt (`runner`), candidate grasps from Contact-GraspNet
//! or a file (`proposer`), the matcher of a predicted point to a candidate (`matcher`),
//! `GraspPredictor` and the orchestration of a prediction (`predictor`), the frames' decoder
//! prefixes kept for their next tasks (`prefix_cache`), overlays (`draw`), the
//! prediction as a robot's grasp (`grasp_plan`), the service's wire types and its client (`api`,
//! `client`), and the benchmarks' synthetic inputs (`bench`). The `graspmolmo` binary is
//! `graspmolmo-infer`; the HTTP service is `graspmolmo-serve`.

pub mod api;
pub mod bench;
pub mod client;
pub mod draw;
pub mod error;
pub mod grasp_plan;
pub mod inputs;
pub mod matcher;
pub mod predictor;
pub mod prefix_cache;
pub mod proposer;
pub mod runner;

pub use error::InferError;
pub use predictor::{
    candidate_sets, CandidateSource, FrameRef, GraspPredictor, Outcome, PredictOptions, Prediction,
    Timings,
};
pub use prefix_cache::{FramePrefix, PrefixCache, PrefixCacheStats};
pub use proposer::{
    ContactGraspNetProposer, FileProposer, GraspProposer, Proposal, ProposeOptions, ProposerScene,
};
pub use runner::{GenerateOutput, MolmoRunner, PointOut};

pub type Result<T> = std::result::Result<T, InferError>;
