//! A simulated backend of [`Robot`]: integrates trajectories kinematically, enforces the joint
//! limits like the controller's reflexes, and reports what happened.

use crate::backend::{Execution, Robot, RobotState};
use crate::fr3::{Fr3, Joints, DOF};
use crate::plan::GripperCommand;
use crate::trajectory::{JointTrajectory, DT};
use crate::{Result, RobotError};

/// Kinematic simulation of an FR3 with a Franka hand.
#[derive(Debug, Clone)]
pub struct SimRobot {
    pub arm: Fr3,
    state: RobotState,
    /// Width the simulated object stops the fingers at during a grasp (None: empty grasp).
    pub object_width: Option<f64>,
}

impl SimRobot {
    pub fn new(arm: Fr3, joints: Joints) -> Self {
        Self {
            arm,
            state: RobotState {
                time: 0.0,
                joints,
                commanded: joints,
                velocities: [0.0; DOF],
                gripper_width: 0.08,
                fault: None,
                mode: "idle".into(),
                errors: vec![],
            },
            object_width: Some(0.03),
        }
    }

    fn fault(&mut self, why: String) -> RobotError {
        self.state.velocities = [0.0; DOF];
        self.state.fault = Some(why.clone());
        RobotError::Fault(why)
    }
}

impl Robot for SimRobot {
    fn name(&self) -> &'static str {
        "the simulated FR3"
    }

    fn state(&mut self) -> Result<RobotState> {
        Ok(self.state.clone())
    }

    fn execute(
        &mut self,
        t: &JointTrajectory,
        observer: &mut dyn FnMut(&RobotState),
    ) -> Result<Execution> {
        if let Some(f) = &self.state.fault {
            return Err(RobotError::Fault(format!("{f} (call recover first)")));
        }
        let Some(first) = t.positions.first() else {
            return Ok(Execution::default());
        };
        let start_err = (0..DOF)
            .map(|j| (first[j] - self.state.joints[j]).abs())
            .fold(0.0, f64::max);
        if start_err > 1e-6 {
            return Err(self.fault(format!(
                "trajectory starts {start_err:.2e} rad away from the current joints"
            )));
        }
        let l = self.arm.limits.clone();
        let mut prev_v = [0.0; DOF];
        let mut prev_a = [0.0; DOF];
        for (k, q) in t.positions.iter().enumerate().skip(1) {
            let mut v = [0.0; DOF];
            let mut a = [0.0; DOF];
            for j in 0..DOF {
                v[j] = (q[j] - self.state.joints[j]) / DT;
                a[j] = (v[j] - prev_v[j]) / DT;
                let jerk = (a[j] - prev_a[j]) / DT;
                let why = if q[j] < l.position_min[j] || q[j] > l.position_max[j] {
                    Some("joint_position_limits_violation")
                } else if v[j].abs() > l.velocity[j] {
                    Some("joint_velocity_violation")
                } else if a[j].abs() > l.acceleration[j] {
                    Some("joint_acceleration_violation")
                } else if k > 2 && jerk.abs() > l.jerk[j] {
                    Some("joint_jerk_violation")
                } else {
                    None
                };
                if let Some(w) = why {
                    return Err(self.fault(format!("{w} at joint {} on sample {k}", j + 1)));
                }
            }
            self.state.joints = *q;
            self.state.commanded = *q;
            self.state.velocities = v;
            self.state.time += DT;
            prev_v = v;
            prev_a = a;
            observer(&self.state);
        }
        self.state.velocities = [0.0; DOF];
        Ok(Execution {
            samples: t.positions.len(),
            duration: t.duration(),
            max_tracking_error: 0.0,
            lost_cycles: 0,
        })
    }

    fn gripper(&mut self, command: &GripperCommand) -> Result<bool> {
        match *command {
            GripperCommand::Move { width, .. } => {
                if !(0.0..=0.08).contains(&width) {
                    return Err(RobotError::Input {
                        what: "gripper width",
                        why: format!("{width} m is outside [0, 0.08]"),
                    });
                }
                self.state.gripper_width = width;
                Ok(true)
            }
            GripperCommand::Grasp { width, .. } => {
                let stop = self.object_width.unwrap_or(width).max(width);
                self.state.gripper_width = stop;
                Ok(self.object_width.is_some())
            }
        }
    }

    fn stop(&mut self) {
        self.state.velocities = [0.0; DOF];
    }

    fn recover(&mut self) -> Result<()> {
        self.state.fault = None;
        Ok(())
    }

    fn home_gripper(&mut self) -> Result<()> {
        self.state.gripper_width = 0.08;
        Ok(())
    }
}
