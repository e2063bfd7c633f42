//! The GraspMolmo inference side: turning processor outputs into model inputs, running Molmo on an
//! image and a prompt, proposing candidate grasps (Contact-GraspNet or a file), the paper's
//! benchmarks (`eval`), and the `graspmolmo` command-line tool (see `main.rs`).

pub mod api;
pub mod bench;
pub mod client;
pub mod draw;
pub mod error;
pub mod eval;
pub mod grasp_plan;
pub mod inputs;
pub mod matcher;
pub mod predictor;
pub mod proposer;
pub mod runner;
pub mod serve;

pub use error::InferError;
pub use predictor::{
    candidate_sets, CandidateSource, FrameRef, GraspPredictor, Outcome, PredictOptions, Prediction,
    Timings,
};
pub use proposer::{
    ContactGraspNetProposer, FileProposer, GraspProposer, Proposal, ProposeOptions, ProposerScene,
};
pub use runner::{GenerateOutput, MolmoRunner, PointOut};

pub type Result<T> = std::result::Result<T, InferError>;
