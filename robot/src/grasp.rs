//! A camera-frame grasp as a checked plan in the robot's base frame: through the hand-eye
//! calibration, planned and checked by [`crate::plan`] against the frame's cloud when there is
//! one. Shared by `graspmolmo execute` and the service's `/v1/plan`; nothing moves here
//! ([`crate::execute`] runs the plan).

use graspmolmo_core::PointCloud;
use nalgebra::{Isometry3, Point3};

use crate::calibration::{matrix, HandEye};
use crate::fr3::{Fr3, Joints};
use crate::plan::{plan_grasp, GraspPlan, PlanConfig, Step};
use crate::RobotError;

/// A checked plan and the frames it was made in.
#[derive(Debug, Clone)]
pub struct PlannedGrasp {
    pub plan: GraspPlan,
    pub start: Joints,
    pub base_from_camera: Isometry3<f64>,
    pub base_from_grasp: Isometry3<f64>,
    /// The frame's cloud in the base frame (when a depth frame was given), for the checks and logs.
    pub cloud_base: Option<Vec<[f64; 3]>>,
}

/// Plans the grasp `camera_from_grasp` from `start` (the joints the controller holds), checked
/// against the cloud when one is given. Refusals are `RobotError::Refused` / `Unreachable`.
pub fn plan_camera_grasp(
    arm: &Fr3,
    start: &Joints,
    camera_from_grasp: &Isometry3<f64>,
    hand_eye: &HandEye,
    cloud_camera: Option<&PointCloud>,
    cfg: &PlanConfig,
) -> Result<PlannedGrasp, RobotError> {
    let base_from_camera = hand_eye.base_from_camera(arm);
    let base_from_grasp = base_from_camera * camera_from_grasp;
    let cloud_base: Option<Vec<[f64; 3]>> = cloud_camera.map(|c| {
        c.points
            .iter()
            .map(|p| {
                let q = base_from_camera * Point3::new(p[0], p[1], p[2]);
                [q.x, q.y, q.z]
            })
            .collect()
    });
    let plan = plan_grasp(arm, start, &base_from_grasp, cloud_base.as_deref(), cfg)?;
    Ok(PlannedGrasp {
        plan,
        start: *start,
        base_from_camera,
        base_from_grasp,
        cloud_base,
    })
}

impl PlannedGrasp {
    /// One JSON object per step: moves with their duration, sample count and peak joint
    /// velocity, acceleration and jerk (per joint, at 1 kHz), gripper commands.
    pub fn steps_summary(&self) -> Vec<serde_json::Value> {
        self.plan
            .steps
            .iter()
            .map(|s| match s {
                Step::Move { name, trajectory } => {
                    let [v, a, j] = trajectory.peak_derivatives();
                    serde_json::json!({"move": name,
                    "duration_s": trajectory.duration(), "samples": trajectory.positions.len(),
                    "peak_velocity": v, "peak_acceleration": a, "peak_jerk": j})
                }
                Step::Gripper(c) => serde_json::to_value(c).unwrap_or_default(),
            })
            .collect()
    }

    /// What `execute --dry-run --json` prints (and `/v1/plan` answers).
    pub fn dry_run_json(&self) -> serde_json::Value {
        serde_json::json!({"status": "planned", "dry_run": true, "steps": self.steps_summary(),
            "start_joints": self.start, "base_from_grasp": matrix(&self.base_from_grasp),
            "grasp_joints": self.plan.grasp})
    }
}
