//! From a prediction to a checked grasp plan: the chosen camera-frame grasp of a `predict --json`
//! answer, through the hand-eye calibration into the robot's base frame, planned and checked by
//! `graspmolmo_robot::plan`. Shared by `execute` and the service's `/v1/plan`; nothing moves here.

use graspmolmo_data::PointCloud;
use graspmolmo_robot::calibration::{isometry, matrix, HandEye};
use graspmolmo_robot::fr3::{Fr3, Joints};
use graspmolmo_robot::plan::{plan_grasp, GraspPlan, PlanConfig, Step};
use graspmolmo_robot::RobotError;
use nalgebra::{Isometry3, Point3};

use crate::InferError;

/// The chosen camera-frame grasp of a prediction (the first task of a list); `source` (a file
/// or a request field) prefixes the error when there is none or it is not rigid.
pub fn chosen_grasp(
    prediction: &serde_json::Value,
    source: &str,
) -> Result<Isometry3<f64>, InferError> {
    let bad = |why: String| InferError::Argument {
        what: "prediction",
        why: format!("{source}: {why}"),
    };
    let p = match prediction {
        serde_json::Value::Array(v) => v.first().ok_or_else(|| bad("an empty list".into()))?,
        v => v,
    };
    let outcome = &p["outcome"];
    if outcome["status"].as_str() != Some("chosen") {
        return Err(bad(format!(
            "no chosen grasp (outcome {}): nothing to execute",
            outcome["status"].as_str().unwrap_or("missing")
        )));
    }
    let m: [[f64; 4]; 4] = serde_json::from_value(outcome["pose"].clone())
        .map_err(|e| bad(format!("outcome.pose is not a 4x4 matrix: {e}")))?;
    isometry(&m, "chosen grasp pose").map_err(|e| bad(e.to_string()))
}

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
pub fn plan_prediction(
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
