//! Executing a chosen grasp on a Franka FR3: the arm's kinematics and limits ([`fr3`]), hand-eye
//! calibration ([`calibration`]), jerk-limited joint trajectories ([`trajectory`]), the grasp plan
//! with its safety checks ([`plan`]) and a camera-frame grasp planned through the calibration
//! ([`grasp`]), the `Robot` trait ([`backend`]) with a simulated backend ([`sim`]) and the real
//! FR3 over FCI ([`fci`], feature `fr3`), running a plan on it ([`execute`]), and episode logs in
//! MCAP with Foxglove schemas ([`log`]).

pub mod backend;
pub mod calibration;
pub mod execute;
#[cfg(feature = "fr3")]
pub mod fci;
pub mod fr3;
pub mod grasp;
pub mod log;
pub mod plan;
pub mod sim;

pub use backend::{Execution, Robot, RobotState};
pub mod trajectory;

/// Why a robot operation failed or was refused; nothing moved when planning fails.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("invalid {what}: {why}")]
    Input { what: &'static str, why: String },
    #[error("{what} is unreachable: {why}")]
    Unreachable { what: String, why: String },
    #[error("plan refused: {0}")]
    Refused(String),
    #[error("robot fault: {0}")]
    Fault(String),
    #[error("no connection to the robot: {0}")]
    Communication(String),
    #[error("the robot speaks another protocol: {0}")]
    Version(String),
    #[error("episode log {path}: {why}")]
    Log {
        path: std::path::PathBuf,
        why: String,
    },
}

pub type Result<T> = std::result::Result<T, RobotError>;

/// The seeded generator of IK restarts and tests.
pub use graspmolmo_core::rng::SplitMix64 as SplitMix;
