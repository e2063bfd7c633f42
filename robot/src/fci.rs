//! The real Franka FR3 (or a server speaking its protocol, such as franka-sim) as a [`Robot`],
//! over the Franka Control Interface through `franka-rs` (pure Rust, FCI v10 for the FR3 and v5
//! for the FER). Our checked jerk-limited trajectories run through joint-position control with
//! the robot's joint impedance controller; the first command is the measured `q_d`, and a
//! trajectory that does not start there is refused before anything moves. Collision behaviour
//! and impedances come from a [`SafetyProfile`]. Reflexes and communication faults become typed
//! errors carrying the robot's own error flags; nothing here retries a motion. The hand's
//! commands wait for its answer at most [`HAND_STOP_TIMEOUT`] / [`HAND_COMMAND_TIMEOUT`]: over a
//! cut link a TCP answer never comes (the kernel retransmits for ~15 minutes), and an executor
//! that stops a faulted motion must not hang in the hand's stop.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use franka::{ControllerMode, FrankaError, JointPositions, RealtimeConfig};
use serde::{Deserialize, Serialize};

use crate::backend::{Execution, Robot, RobotState};
use crate::fr3::{Joints, DOF};
use crate::plan::GripperCommand;
use crate::trajectory::{law, JointTrajectory, DT};
use crate::{Result, RobotError};

/// The robot's protected ports: the arm on 1337 (TCP + UDP), the hand on 1338.
pub const ARM_PORT: u16 = 1337;

/// The hand's port.
pub const HAND_PORT: u16 = 1338;

/// Longest wait for the hand to acknowledge a stop.
pub const HAND_STOP_TIMEOUT: Duration = Duration::from_secs(2);

/// Longest wait for the hand to finish a move, grasp or homing (homing takes a few seconds).
pub const HAND_COMMAND_TIMEOUT: Duration = Duration::from_secs(30);

/// The Franka Hand's stroke (m).
pub const MAX_WIDTH: f64 = 0.08;

/// How close (rad, every joint) a trajectory's first sample must be to the measured `q_d`.
pub const START_TOLERANCE: f64 = 5e-3;

/// Collision thresholds, impedances and gripper settings a run uses; conservative by default
/// (libfranka's example values: the robot stops on 20 Nm / 20 N of unexpected load).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyProfile {
    /// Joint torque thresholds (Nm): contact above `lower`, reflex above `upper`, for the
    /// acceleration phase and for constant velocity.
    pub lower_torque_acceleration: [f64; DOF],
    pub upper_torque_acceleration: [f64; DOF],
    pub lower_torque_nominal: [f64; DOF],
    pub upper_torque_nominal: [f64; DOF],
    /// Cartesian force/torque thresholds (N, Nm), likewise.
    pub lower_force_acceleration: [f64; 6],
    pub upper_force_acceleration: [f64; 6],
    pub lower_force_nominal: [f64; 6],
    pub upper_force_nominal: [f64; 6],
    /// Joint impedance of the internal controller (Nm/rad).
    pub joint_impedance: [f64; DOF],
    /// Cartesian impedance (N/m for x, y, z; Nm/rad for the rotations).
    pub cartesian_impedance: [f64; 6],
    /// Gripper: the fastest finger speed (m/s) and the largest grasp force (N) a command may
    /// use (the plan's values are capped at these).
    pub gripper_speed: f64,
    pub grasp_force: f64,
    /// Grasp tolerances (m) around a commanded object width: the hand reports "grasped" when
    /// the fingers stall within `(width - inner, width + outer)`.
    pub grasp_epsilon_inner: f64,
    pub grasp_epsilon_outer: f64,
    /// A grasp commanded at width 0 ("whatever is between the fingers") counts as holding an
    /// object when the fingers stall wider than this (m); closing on nothing reads ~0 m.
    pub min_object_width: f64,
}

impl Default for SafetyProfile {
    fn default() -> Self {
        Self {
            lower_torque_acceleration: [20.0; DOF],
            upper_torque_acceleration: [20.0; DOF],
            lower_torque_nominal: [10.0; DOF],
            upper_torque_nominal: [10.0; DOF],
            lower_force_acceleration: [20.0; 6],
            upper_force_acceleration: [20.0; 6],
            lower_force_nominal: [10.0; 6],
            upper_force_nominal: [10.0; 6],
            joint_impedance: [3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0],
            cartesian_impedance: [3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0],
            gripper_speed: 0.05,
            grasp_force: 20.0,
            grasp_epsilon_inner: 0.005,
            grasp_epsilon_outer: 0.005,
            min_object_width: 0.003,
        }
    }
}

impl SafetyProfile {
    /// Reads a JSON override (any subset of the fields; the rest stay at the defaults).
    pub fn from_file(path: &Path) -> Result<Self> {
        let bad = |why: String| RobotError::Input {
            what: "safety profile",
            why: format!("{}: {why}", path.display()),
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let p: Self = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let all = p
            .lower_torque_acceleration
            .iter()
            .chain(&p.upper_torque_acceleration)
            .chain(&p.lower_torque_nominal)
            .chain(&p.upper_torque_nominal)
            .chain(&p.lower_force_acceleration)
            .chain(&p.upper_force_acceleration)
            .chain(&p.lower_force_nominal)
            .chain(&p.upper_force_nominal)
            .chain(&p.joint_impedance)
            .chain(&p.cartesian_impedance);
        let gripper = [
            p.gripper_speed,
            p.grasp_force,
            p.grasp_epsilon_inner,
            p.grasp_epsilon_outer,
            p.min_object_width,
        ];
        if all.chain(&gripper).any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(bad(
                "every threshold, impedance and gripper setting must be positive".into(),
            ));
        }
        Ok(p)
    }
}

/// Which FCI version to speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FciVersion {
    /// v10 (FR3), falling back to v5 when the control box reports it.
    #[default]
    Auto,
    /// Exactly v10 (FR3).
    Fr3,
    /// Exactly v5 (FER/Panda).
    Fer,
}

/// Whether the control loop demands real-time scheduling (a `PREEMPT_RT` kernel).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Realtime {
    #[default]
    Enforce,
    Ignore,
}

/// A connected FR3 with its hand.
pub struct Fr3Robot {
    robot: franka::Robot,
    gripper: Option<Arc<franka::Gripper>>,
    /// Why the hand is no longer used (it stopped answering); `None` while it answers.
    hand_lost: Option<String>,
    pub host: String,
    pub profile: SafetyProfile,
    start: Option<f64>,
    fault: Option<String>,
}

/// What the control loop keeps of each state (the observer sees them after the motion).
struct Sample {
    time: f64,
    q: Joints,
    dq: Joints,
    q_d: Joints,
}

/// The robot's error flags as names.
fn flags(e: &franka::Errors) -> Vec<String> {
    e.names().into_iter().map(String::from).collect()
}

fn mode_name(m: franka::robot_state::RobotMode) -> String {
    format!("{m:?}").to_lowercase()
}

/// The arm an FCI protocol version belongs to.
fn robot_kind(version: u16) -> &'static str {
    match version {
        5 => "FER/Panda",
        10 => "FR3",
        _ => "unknown arm",
    }
}

/// libfranka's multi-line messages on one line.
fn one_line(m: &str) -> String {
    m.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

/// A franka-rs error as ours, with the robot's reflex flags when it has them.
fn franka_err(what: &str, e: FrankaError) -> RobotError {
    match e {
        FrankaError::Control(c) => {
            let f = flags(&c.last_motion_errors);
            RobotError::Fault(format!(
                "{what}: {}{}",
                one_line(&c.message),
                if f.is_empty() {
                    String::new()
                } else {
                    format!(" (reflexes: {})", f.join(", "))
                }
            ))
        }
        FrankaError::Network(m) | FrankaError::Protocol(m) => {
            RobotError::Communication(format!("{what}: {}", one_line(&m)))
        }
        FrankaError::IncompatibleVersion {
            server_version,
            library_version,
        } => RobotError::Version(format!(
            "{what}: the control box speaks FCI v{server_version} ({}), this run asked for v{library_version} ({}); pass --fci-version auto or {server_version}",
            robot_kind(server_version),
            robot_kind(library_version)
        )),
        FrankaError::Realtime(m) => RobotError::Input {
            what: "realtime",
            why: format!(
                "{what}: {m}; the FR3 needs a PREEMPT_RT kernel (--realtime ignore is for simulators and benches only)"
            ),
        },
        other => RobotError::Fault(format!("{what}: {}", one_line(&other.to_string()))),
    }
}

impl Fr3Robot {
    /// Connects to the arm at `host` (and its hand, unless `gripper` is false), checks the
    /// protocol version and applies the safety profile. Nothing moves.
    pub fn connect(
        host: &str,
        version: FciVersion,
        realtime: Realtime,
        profile: SafetyProfile,
        gripper: bool,
    ) -> Result<Self> {
        let rt = match realtime {
            Realtime::Enforce => RealtimeConfig::Enforce,
            Realtime::Ignore => RealtimeConfig::Ignore,
        };
        let policy = match version {
            FciVersion::Auto => franka::robot::options::VersionPolicy::Auto,
            FciVersion::Fr3 => {
                franka::robot::options::VersionPolicy::Exact(franka::FciVersion::V10)
            }
            FciVersion::Fer => franka::robot::options::VersionPolicy::Exact(franka::FciVersion::V5),
        };
        let options = franka::robot::options::RobotOptions::new(rt).with_version(policy);
        let robot = franka::Robot::with_options(host, options)
            .map_err(|e| franka_err(&format!("connecting to {host}:{ARM_PORT}"), e))?;
        let p = &profile;
        robot
            .set_collision_behavior(
                p.lower_torque_acceleration,
                p.upper_torque_acceleration,
                p.lower_torque_nominal,
                p.upper_torque_nominal,
                p.lower_force_acceleration,
                p.upper_force_acceleration,
                p.lower_force_nominal,
                p.upper_force_nominal,
            )
            .map_err(|e| franka_err("setting the collision behaviour", e))?;
        robot
            .set_joint_impedance(p.joint_impedance)
            .map_err(|e| franka_err("setting the joint impedance", e))?;
        robot
            .set_cartesian_impedance(p.cartesian_impedance)
            .map_err(|e| franka_err("setting the Cartesian impedance", e))?;
        let gripper = if gripper {
            Some(
                franka::Gripper::new(host)
                    .map(Arc::new)
                    .map_err(|e| franka_err(&format!("connecting to the hand at {host}"), e))?,
            )
        } else {
            None
        };
        Ok(Self {
            robot,
            gripper,
            hand_lost: None,
            host: host.to_string(),
            profile,
            start: None,
            fault: None,
        })
    }

    /// The protocol version the control box announced.
    pub fn server_version(&self) -> u16 {
        self.robot.server_version()
    }

    fn state_of(&mut self, s: &franka::RobotState) -> RobotState {
        let t = s.time.as_secs_f64();
        let t0 = *self.start.get_or_insert(t);
        let errors = flags(&s.current_errors);
        RobotState {
            time: t - t0,
            joints: s.q,
            commanded: s.q_d,
            velocities: s.dq,
            gripper_width: f64::NAN,
            fault: self.fault.clone(),
            mode: mode_name(s.robot_mode),
            errors,
        }
    }

    fn hand(&self) -> Result<Arc<franka::Gripper>> {
        if let Some(lost) = &self.hand_lost {
            return Err(RobotError::Communication(lost.clone()));
        }
        self.gripper.clone().ok_or_else(|| RobotError::Input {
            what: "gripper",
            why: "connected without the hand".into(),
        })
    }

    /// Runs one of the hand's blocking commands on a thread of its own and waits at most
    /// `timeout` for it. Past that the hand counts as lost: the error names it, and every later
    /// command of this connection fails at once instead of blocking too.
    fn hand_call<T: Send + 'static>(
        &mut self,
        what: &str,
        timeout: Duration,
        f: impl FnOnce(&franka::Gripper) -> std::result::Result<T, FrankaError> + Send + 'static,
    ) -> Result<T> {
        let hand = self.hand()?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("fr3-hand".into())
            .spawn(move || {
                let _ = tx.send(f(&hand));
            })
            .map_err(|e| {
                RobotError::Communication(format!("{what}: cannot start a thread: {e}"))
            })?;
        match rx.recv_timeout(timeout) {
            Ok(r) => r.map_err(|e| franka_err(what, e)),
            Err(_) => {
                let lost = format!(
                    "{what}: the hand at {}:{HAND_PORT} did not answer within {:.0} s (the link is down or the hand stopped answering)",
                    self.host,
                    timeout.as_secs_f64()
                );
                self.hand_lost = Some(lost.clone());
                self.gripper = None;
                Err(RobotError::Communication(lost))
            }
        }
    }

    /// The hand's width (m), or NaN without one.
    fn width(&self) -> f64 {
        self.gripper
            .as_ref()
            .and_then(|g| g.read_once().ok())
            .map_or(f64::NAN, |s| s.width)
    }

    /// The measured state, including the commanded `q_d`.
    pub fn read(&self) -> Result<franka::RobotState> {
        self.robot
            .read_once()
            .map_err(|e| franka_err(&format!("reading the state of {}", self.host), e))
    }
}

impl Robot for Fr3Robot {
    fn name(&self) -> &'static str {
        "the FR3"
    }

    fn state(&mut self) -> Result<RobotState> {
        let s = self.read()?;
        let mut st = self.state_of(&s);
        st.gripper_width = self.width();
        Ok(st)
    }

    fn execute(
        &mut self,
        t: &JointTrajectory,
        observer: &mut dyn FnMut(&RobotState),
    ) -> Result<Execution> {
        if let Some(f) = &self.fault {
            return Err(RobotError::Fault(format!(
                "{f} (run `graspmolmo robot recover` first)"
            )));
        }
        let Some(first) = t.positions.first().copied() else {
            return Ok(Execution::default());
        };
        // Re-check against the measured commanded position before anything moves.
        let now = self.read()?;
        self.start.get_or_insert(now.time.as_secs_f64());
        let q_d = now.q_d;
        let off = (0..DOF)
            .map(|j| (first[j] - q_d[j]).abs())
            .fold(0.0, f64::max);
        if off > START_TOLERANCE {
            return Err(RobotError::Refused(format!(
                "the trajectory starts {off:.4} rad from the robot's commanded position (more than {START_TOLERANCE}); re-plan from the measured joints"
            )));
        }
        let last = t.positions.len() - 1;
        let t0 = self.start.unwrap_or(0.0);
        let mut time = 0.0;
        let mut max_err = 0f64;
        // Allocated up front: growing a buffer inside the 1 kHz loop stalls it for
        // milliseconds (page faults), and the robot counts every cycle it has to extrapolate.
        let mut samples: Vec<Sample> = Vec::with_capacity(t.positions.len() + 256);
        let inject = fault_injection();
        let result = self.robot.control_joint_positions(
            |state, period| {
                time += period.as_secs_f64();
                let k = ((time / DT).round() as usize).min(last);
                // The plan, with its (checked, small) offset from q_d faded out along the
                // septic law: the first command is exactly q_d, the end the plan's.
                let fade = 1.0 - law(k as f64 / last.max(1) as f64);
                let mut q: Joints =
                    std::array::from_fn(|j| t.positions[k][j] + fade * (q_d[j] - first[j]));
                if let Some((at, rad)) = inject {
                    if k >= at {
                        q[0] += rad;
                    }
                }
                let err = (0..DOF)
                    .map(|j| (t.positions[k][j] - state.q[j]).abs())
                    .fold(0.0, f64::max);
                max_err = max_err.max(err);
                samples.push(Sample {
                    time: state.time.as_secs_f64() - t0,
                    q: state.q,
                    dq: state.dq,
                    q_d: state.q_d,
                });
                let mut out = JointPositions::new(q);
                out.motion_finished = k == last;
                out
            },
            ControllerMode::JointImpedance,
            false,
            franka::lowpass_filter::MAX_CUTOFF_FREQUENCY,
        );
        let span = samples
            .last()
            .zip(samples.first())
            .map_or(0.0, |(b, a)| b.time - a.time);
        let lost_cycles = ((span / DT).round() as usize + 1).saturating_sub(samples.len());
        if lost_cycles > 0 {
            tracing::info!(
                "{lost_cycles} of {} control cycles went unanswered",
                samples.len() + lost_cycles
            );
        }
        for s in &samples {
            observer(&RobotState {
                time: s.time,
                joints: s.q,
                commanded: s.q_d,
                velocities: s.dq,
                gripper_width: f64::NAN,
                fault: None,
                mode: "move".into(),
                errors: Vec::new(),
            });
        }
        match result {
            Ok(()) => Ok(Execution {
                samples: t.positions.len(),
                duration: t.duration(),
                max_tracking_error: max_err,
                lost_cycles,
            }),
            Err(e) => {
                let e = franka_err("the motion stopped", e);
                self.fault = Some(e.to_string());
                Err(e)
            }
        }
    }

    fn gripper(&mut self, command: &GripperCommand) -> Result<bool> {
        let p = self.profile.clone();
        match *command {
            GripperCommand::Move { width, speed } => {
                if !(0.0..=MAX_WIDTH).contains(&width) {
                    return Err(RobotError::Input {
                        what: "gripper width",
                        why: format!("{width} m is outside [0, {MAX_WIDTH}]"),
                    });
                }
                let speed = speed.min(p.gripper_speed);
                self.hand_call("moving the fingers", HAND_COMMAND_TIMEOUT, move |h| {
                    h.move_gripper(width, speed)
                })
            }
            GripperCommand::Grasp {
                width,
                speed,
                force,
            } => {
                // Width 0: anything between `min_object_width` and fully open is an object.
                let (w, inner, outer) = if width < p.min_object_width {
                    let mid = 0.5 * (p.min_object_width + MAX_WIDTH);
                    (mid, mid - p.min_object_width, MAX_WIDTH - mid + 1e-3)
                } else {
                    (width, p.grasp_epsilon_inner, p.grasp_epsilon_outer)
                };
                let (speed, force) = (speed.min(p.gripper_speed), force.min(p.grasp_force));
                self.hand_call("grasping", HAND_COMMAND_TIMEOUT, move |h| {
                    h.grasp(w, speed, force, inner, outer)
                })
            }
        }
    }

    fn home_gripper(&mut self) -> Result<()> {
        self.hand_call("homing the hand", HAND_COMMAND_TIMEOUT, |h| h.homing())?;
        Ok(())
    }

    fn stop(&mut self) {
        let _ = self.robot.stop();
        if self.gripper.is_some() {
            let _ = self.hand_call("stopping the hand", HAND_STOP_TIMEOUT, |h| h.stop());
        }
    }

    fn recover(&mut self) -> Result<()> {
        self.robot
            .automatic_error_recovery()
            .map_err(|e| franka_err("error recovery", e))?;
        self.fault = None;
        Ok(())
    }
}

/// Environment variable for fault-injection tests: `SAMPLE:RAD` adds RAD to joint 1 of every
/// command from sample SAMPLE on (a step the robot's reflexes must catch).
pub const FAULT_ENV: &str = "GRASPMOLMO_FR3_INJECT_STEP";

fn fault_injection() -> Option<(usize, f64)> {
    let v = std::env::var(FAULT_ENV).ok()?;
    let (a, b) = v.split_once(':')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}
