//! Running a checked grasp plan ([`crate::grasp::PlannedGrasp`]) on a [`Robot`]: each move at
//! 1 kHz and each gripper command in order, the episode written to an MCAP log as it happens
//! (the frame, the grasp, joints at every tick, the TCP every 10th, gripper widths, events), and
//! on a fault the arm stopped and the log finished with the fault and the robot's flags, so a
//! failed episode is as readable as a good one. The loop `graspmolmo execute` runs.

use std::path::PathBuf;

use graspmolmo_core::{DepthImage, RgbImage};
use nalgebra::Isometry3;

use crate::fr3::{Fr3, Joints};
use crate::grasp::PlannedGrasp;
use crate::log::EpisodeLog;
use crate::plan::{GripperCommand, Step};
use crate::{Robot, RobotError, RobotState};

/// How one move of the plan ended: where it was to end and where the arm is.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MoveReport {
    #[serde(rename = "move")]
    pub name: String,
    pub planned_end: Joints,
    pub measured_end: Joints,
    /// Flange position (m) and rotation (rad) between the planned and the measured end.
    pub flange_error_m: f64,
    pub flange_error_rad: f64,
    /// Largest |planned - measured| joint position during the move (rad).
    pub max_tracking_error_rad: f64,
    /// Control cycles the robot extrapolated because no command came in time.
    pub lost_cycles: usize,
}

/// A plan that ran to its end.
#[derive(Debug, Clone, PartialEq)]
pub struct Executed {
    pub moves: Vec<MoveReport>,
    /// Whether the grasp command closed on an object.
    pub grasped: bool,
    /// Robot time from the first command to the end (s).
    pub duration_s: f64,
    pub final_joints: Joints,
    /// The finished episode log, when one was written.
    pub log: Option<PathBuf>,
}

/// Why a plan did not run to its end. `moved` tells whether the arm had started: then it was
/// stopped and the log finished with the fault (`moves`: the moves that completed,
/// `robot_errors`: the robot's flags when it could still be read); before, nothing moved.
#[derive(Debug)]
pub struct ExecuteFailure {
    pub error: RobotError,
    pub moved: bool,
    pub moves: Vec<MoveReport>,
    pub robot_errors: Option<Vec<String>>,
}

impl ExecuteFailure {
    fn before_motion(error: RobotError) -> Box<Self> {
        Box::new(Self {
            error,
            moved: false,
            moves: Vec::new(),
            robot_errors: None,
        })
    }
}

/// What the episode log holds besides the motion: the camera frame the grasp came from.
#[derive(Debug, Clone, Copy, Default)]
pub struct EpisodeFrame<'a> {
    pub rgb: Option<&'a RgbImage>,
    pub depth: Option<&'a DepthImage>,
}

/// Runs `planned` on `robot` (the arm `arm`), logging to `log` when given (the frame, the
/// grasp and the plan's start first). The plan must start where the controller holds the arm.
pub fn execute_plan(
    robot: &mut dyn Robot,
    arm: &Fr3,
    planned: &PlannedGrasp,
    mut log: Option<EpisodeLog>,
    frame: EpisodeFrame<'_>,
) -> Result<Executed, Box<ExecuteFailure>> {
    if let Some(l) = log.as_mut() {
        write_episode_start(l, planned, frame).map_err(ExecuteFailure::before_motion)?;
    }
    let t0 = robot.state().map_err(ExecuteFailure::before_motion)?.time;
    let stamp = |t: f64| ((t - t0).max(0.0) * 1e9) as u64;
    let mut grasped = false;
    let mut moves = Vec::new();
    let result = run_steps(
        robot,
        arm,
        planned,
        &mut log,
        &stamp,
        &mut grasped,
        &mut moves,
    );
    if let Err(error) = result {
        robot.stop();
        let st = robot.state().ok();
        if let Some(mut l) = log.take() {
            let t = st.as_ref().map_or(0, |s| stamp(s.time));
            let flags = st.as_ref().map(|s| s.errors.join(", ")).unwrap_or_default();
            let flags = if flags.is_empty() {
                String::new()
            } else {
                format!(" [robot flags: {flags}]")
            };
            let _ = l.event(t, 4, &format!("{error}{flags}"));
            let _ = l.finish();
        }
        return Err(Box::new(ExecuteFailure {
            error,
            moved: true,
            moves,
            robot_errors: st.map(|s| s.errors),
        }));
    }
    let finished = (|| {
        let st = robot.state()?;
        let written = match log {
            Some(mut l) => {
                l.event(stamp(st.time), 2, "done")?;
                Some(l.finish()?)
            }
            None => None,
        };
        Ok((st, written))
    })();
    let (st, written) = finished.map_err(|error| {
        Box::new(ExecuteFailure {
            error,
            moved: true,
            moves: moves.clone(),
            robot_errors: None,
        })
    })?;
    Ok(Executed {
        moves,
        grasped,
        duration_s: st.time - t0,
        final_joints: st.joints,
        log: written,
    })
}

fn write_episode_start(
    l: &mut EpisodeLog,
    planned: &PlannedGrasp,
    frame: EpisodeFrame<'_>,
) -> Result<(), RobotError> {
    if let Some(img) = frame.rgb {
        l.rgb(0, "camera", img)?;
    }
    if let Some(d) = frame.depth {
        l.depth(0, "camera", d.width, d.height, &d.data)?;
    }
    if let Some(c) = &planned.cloud_base {
        l.cloud(0, "base", c)?;
    }
    l.transform(0, "base", "camera", &planned.base_from_camera)?;
    l.grasps(0, "base", &[planned.base_from_grasp], Some(0))?;
    l.event(0, 2, "plan checked; executing")
}

/// The plan's steps in order; the first error ends them.
fn run_steps(
    robot: &mut dyn Robot,
    arm: &Fr3,
    planned: &PlannedGrasp,
    log: &mut Option<EpisodeLog>,
    stamp: &dyn Fn(f64) -> u64,
    grasped: &mut bool,
    moves: &mut Vec<MoveReport>,
) -> Result<(), RobotError> {
    for step in &planned.plan.steps {
        let now = stamp(robot.state()?.time);
        match step {
            Step::Move { name, trajectory } => {
                if let Some(l) = log.as_mut() {
                    let _ = l.event(now, 2, &format!("move: {name}"));
                }
                let mut tick = 0usize;
                let mut log_error = None;
                let mut observer = |s: &RobotState| {
                    if let Some(l) = log.as_mut() {
                        let t = stamp(s.time);
                        if let Err(e) = l.joints(t, s) {
                            log_error = Some(e);
                        }
                        if tick.is_multiple_of(10) {
                            let _ = l.transform(t, "base", "tcp", &arm.tcp(&s.joints));
                        }
                    }
                    tick += 1;
                };
                let r = robot.execute(trajectory, &mut observer);
                if let Some(e) = log_error {
                    return Err(e);
                }
                let x = r?;
                let measured = robot.state()?.joints;
                let planned_end = *trajectory.positions.last().unwrap_or(&measured);
                let (dp, dr) = pose_error(&arm.flange(&planned_end), &arm.flange(&measured));
                moves.push(MoveReport {
                    name: name.to_string(),
                    planned_end,
                    measured_end: measured,
                    flange_error_m: dp,
                    flange_error_rad: dr,
                    max_tracking_error_rad: x.max_tracking_error,
                    lost_cycles: x.lost_cycles,
                });
            }
            Step::Gripper(c) => {
                let ok = robot.gripper(c)?;
                if matches!(c, GripperCommand::Grasp { .. }) {
                    *grasped = ok;
                }
                if let Some(l) = log.as_mut() {
                    let name = match c {
                        GripperCommand::Move { .. } => "move",
                        GripperCommand::Grasp { .. } => "grasp",
                    };
                    let width = robot.state()?.gripper_width;
                    l.gripper(now, width, name, *grasped)?;
                }
            }
        }
    }
    Ok(())
}

/// Position (m) and rotation (rad) difference of two poses.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle())
}
