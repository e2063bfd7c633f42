//! The `Robot` trait, shaped for the FR3's 1 kHz real-time loop and libfranka's error model (a
//! motion either completes or stops with a fault that must be acknowledged with `recover`), with
//! two backends: the kinematic simulation ([`crate::sim`]) and the real FR3 over the Franka
//! Control Interface ([`crate::fci`], feature `fr3`).

use serde::Serialize;

use crate::fr3::Joints;
use crate::plan::GripperCommand;
use crate::trajectory::JointTrajectory;
use crate::Result;

/// What the robot reports each control tick (measured, for a real arm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RobotState {
    /// Time since the backend started (s).
    pub time: f64,
    /// Measured joint positions `q` (rad).
    pub joints: Joints,
    /// The position the controller holds or was last commanded (`q_d`); a motion must start
    /// exactly here (a real arm under gravity sags a little below it, so `q` will not do).
    pub commanded: Joints,
    pub velocities: Joints,
    pub gripper_width: f64,
    /// Set after a fault until `recover`.
    pub fault: Option<String>,
    /// The controller's mode (`idle`, `move`, `reflex`, ...).
    pub mode: String,
    /// The controller's active error flags (reflexes), by libfranka's names.
    pub errors: Vec<String>,
}

/// Summary of one executed trajectory.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Execution {
    pub samples: usize,
    pub duration: f64,
    /// Largest |planned - measured| joint position (rad).
    pub max_tracking_error: f64,
    /// Control cycles the robot had to extrapolate because no command arrived in time.
    pub lost_cycles: usize,
}

/// A robot arm with a parallel gripper.
pub trait Robot {
    /// Names the backend in messages ("the simulated FR3", "the FR3 at 172.16.0.2").
    fn name(&self) -> &'static str;
    /// The current (measured) state.
    fn state(&mut self) -> Result<RobotState>;
    /// Runs `trajectory` at 1 kHz; `observer` sees the (measured) state after every tick.
    fn execute(
        &mut self,
        trajectory: &JointTrajectory,
        observer: &mut dyn FnMut(&RobotState),
    ) -> Result<Execution>;
    /// Runs a gripper command; `true` when a grasp holds an object.
    fn gripper(&mut self, command: &GripperCommand) -> Result<bool>;
    /// Calibrates the gripper's width range (the Franka Hand's homing).
    fn home_gripper(&mut self) -> Result<()>;
    /// Stops any motion (the next `execute` starts from rest).
    fn stop(&mut self);
    /// Acknowledges a fault (libfranka `automaticErrorRecovery`).
    fn recover(&mut self) -> Result<()>;
}
