//! The grasp plan: from the current joints to a pre-grasp pose (backed off along the approach
//! axis), a straight-line approach, closing the gripper, a lift, and an optional retreat. Every
//! motion is a jerk-limited joint trajectory. Before anything moves the plan is checked, with the
//! reason on failure: finite rigid target, reachability (IK), joint limits along every sample,
//! velocity/acceleration/jerk at 1 kHz, the workspace box (the table top is its floor, so a grasp
//! through the table is refused; so is one behind the robot), straight-line deviation, and
//! collisions of the hand and open fingers with the scene cloud. Self-collision of the arm is not
//! modelled.

use graspmolmo_core::hand::{HandCollisionModel, FINGER_TIP_DEPTH};
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::fr3::{flange_from_grasp, Fr3, JointLimits, Joints, DOF, HAND_TCP_OFFSET};
use crate::trajectory::{point_to_point, through_waypoints, JointTrajectory, DT};
use crate::{Result, RobotError};

/// Settings of a grasp plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanConfig {
    /// Pre-grasp distance behind the grasp along its approach axis (m).
    pub pre_grasp_offset: f64,
    /// Lift after closing, along base +z (m).
    pub lift_height: f64,
    /// Straight segments are split until the TCP stays this close to the line (m).
    pub max_line_deviation: f64,
    /// TCP and fingertips must stay in this base-frame box (m); its floor is the table top.
    pub workspace_min: [f64; 3],
    pub workspace_max: [f64; 3],
    /// Fraction of the joint velocity limits trajectories may use. Half by default: the robot
    /// judges the measured velocity as well as the commanded one (under the joint impedance
    /// controller the measured one overshoots, ~7% in franka-sim).
    pub limit_safety: f64,
    /// Fraction of the joint acceleration and jerk limits (a tenth by default). A late or lost
    /// 1 kHz cycle is extrapolated by the robot and the resumed command differenced against
    /// the guess; on franka-sim on 2 cores that read up to ~3x the commanded acceleration
    /// (reflexes seen with 5, 2.4 and 1.8 rad/s^2 planned, none in moves at 1 rad/s^2).
    pub acceleration_safety: f64,
    /// Gripper opening on the approach (m) and the grasp command.
    pub open_width: f64,
    pub grasp_force: f64,
    pub grasp_speed: f64,
    /// Joints to retreat to after the lift (e.g. a hand-over pose).
    pub retreat: Option<Joints>,
    /// Grow the hand boxes by this much for the cloud collision check (m).
    pub clearance: f64,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            pre_grasp_offset: 0.10,
            lift_height: 0.10,
            max_line_deviation: 0.002,
            workspace_min: [0.15, -0.7, 0.0],
            workspace_max: [0.9, 0.7, 1.0],
            limit_safety: 0.5,
            acceleration_safety: 0.1,
            open_width: 0.08,
            grasp_force: 20.0,
            grasp_speed: 0.05,
            retreat: None,
            clearance: 0.0,
        }
    }
}

impl PlanConfig {
    /// The limits trajectories are timed against: the arm's, scaled by the safety fractions.
    pub fn planning_limits(&self, l: &JointLimits) -> JointLimits {
        let scale = |v: [f64; DOF], f: f64| v.map(|x| x * f);
        let f = self.limit_safety;
        JointLimits {
            velocity: scale(l.velocity, f),
            acceleration: scale(l.acceleration, self.acceleration_safety),
            jerk: scale(l.jerk, self.acceleration_safety),
            // f * (-o + sqrt(2 d x)) = -(f o) + sqrt(2 (f^2 d) x): the curves, scaled exactly.
            velocity_curves: l.velocity_curves.map(|c| {
                c.map(|c| crate::fr3::VelocityCurve {
                    offset: c.offset * f,
                    deceleration: c.deceleration * f * f,
                    ..c
                })
            }),
            ..l.clone()
        }
    }
}

/// One step of a plan.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    Move {
        name: &'static str,
        trajectory: JointTrajectory,
    },
    Gripper(GripperCommand),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum GripperCommand {
    Move { width: f64, speed: f64 },
    Grasp { width: f64, speed: f64, force: f64 },
}

/// A checked plan and the key poses.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspPlan {
    pub steps: Vec<Step>,
    pub base_from_grasp: Isometry3<f64>,
    pub pre_grasp: Joints,
    pub grasp: Joints,
    pub lift: Joints,
}

impl GraspPlan {
    pub fn trajectories(&self) -> impl Iterator<Item = (&'static str, &JointTrajectory)> {
        self.steps.iter().filter_map(|s| match s {
            Step::Move { name, trajectory } => Some((*name, trajectory)),
            _ => None,
        })
    }

    pub fn duration(&self) -> f64 {
        self.trajectories().map(|(_, t)| t.duration()).sum()
    }
}

fn refuse(why: String) -> RobotError {
    RobotError::Refused(why)
}

/// Points of the hand checked against the workspace: TCP and the two open fingertips.
fn hand_points(grasp: &Isometry3<f64>, open: f64) -> [Point3<f64>; 3] {
    [
        grasp * Point3::new(0.0, 0.0, HAND_TCP_OFFSET),
        grasp * Point3::new(open / 2.0, 0.0, FINGER_TIP_DEPTH),
        grasp * Point3::new(-open / 2.0, 0.0, FINGER_TIP_DEPTH),
    ]
}

fn check_workspace(cfg: &PlanConfig, grasp: &Isometry3<f64>, what: &str) -> Result<()> {
    for p in hand_points(grasp, cfg.open_width) {
        for a in 0..3 {
            if p[a] < cfg.workspace_min[a] || p[a] > cfg.workspace_max[a] {
                let axis = ["x", "y", "z"][a];
                let hint = match (a, p[a] < cfg.workspace_min[a]) {
                    (2, true) => " (below the table top)",
                    (0, true) => " (behind the robot or too close to its base)",
                    _ => "",
                };
                return Err(refuse(format!(
                    "{what}: the hand reaches {axis} = {:.3} m, outside the workspace [{:.3}, {:.3}]{hint}",
                    p[a], cfg.workspace_min[a], cfg.workspace_max[a]
                )));
            }
        }
    }
    Ok(())
}

/// Cloud points (base frame) inside the open hand at `grasp`, per part.
fn hand_hits(
    hand: &HandCollisionModel,
    grasp: &Isometry3<f64>,
    cloud: &[[f64; 3]],
) -> std::collections::BTreeMap<&'static str, usize> {
    let inv = grasp.inverse();
    let r = hand.bounding_radius();
    let c = grasp.translation.vector;
    let mut hits = std::collections::BTreeMap::new();
    for p in cloud {
        let d = Vector3::new(p[0] - c.x, p[1] - c.y, p[2] - c.z);
        if d.norm_squared() <= r * r {
            let q = inv * Point3::new(p[0], p[1], p[2]);
            if let Some(part) = hand.part_at([q.x, q.y, q.z]) {
                *hits.entry(part).or_insert(0) += 1;
            }
        }
    }
    hits
}

/// One joint-space move through IK waypoints on the line from `a` to `b` (base-from-flange),
/// with more waypoints until every sampled TCP stays within `max_line_deviation` of the line.
fn straight_line(
    arm: &Fr3,
    from: &Joints,
    a: &Isometry3<f64>,
    b: &Isometry3<f64>,
    cfg: &PlanConfig,
    what: &str,
) -> Result<(JointTrajectory, Joints)> {
    let mut pieces = 1usize;
    loop {
        let mut waypoints = vec![*from];
        let mut ok = true;
        for k in 1..=pieces {
            let t = k as f64 / pieces as f64;
            let target = a.lerp_slerp(b, t);
            let seed = waypoints[waypoints.len() - 1];
            let sol = arm.ik(&target, &seed).map_err(|e| match e {
                RobotError::Unreachable { why, .. } => RobotError::Unreachable {
                    what: format!("{what} waypoint {k}/{pieces}"),
                    why,
                },
                e => e,
            })?;
            waypoints.push(sol.joints);
        }
        let q = waypoints[waypoints.len() - 1];
        let traj = through_waypoints(&waypoints, &cfg.planning_limits(&arm.limits), 1.0);
        // Deviation of the TCP from the straight line.
        let (pa, pb) = (a.translation.vector, b.translation.vector);
        let dir = (pb - pa).normalize();
        for s in traj.positions.iter().step_by(10) {
            let p = arm.flange(s).translation.vector;
            let off = (p - pa) - dir * (p - pa).dot(&dir);
            if off.norm() > cfg.max_line_deviation {
                ok = false;
                break;
            }
        }
        if ok {
            return Ok((traj, q));
        }
        pieces *= 2;
        if pieces > 64 {
            return Err(refuse(format!(
                "{what}: cannot keep the hand on a straight line (redundancy flips)"
            )));
        }
    }
}

/// Plans and checks the grasp of `base_from_grasp` (ACRONYM convention) from `start`. `cloud` is
/// the scene in the base frame (points between the open fingers are the object and allowed).
/// A parallel gripper grasps the same way turned 180 deg about its approach axis; both are tried
/// and the plan with less joint travel is kept (the other often runs joint 7 into its limit).
pub fn plan_grasp(
    arm: &Fr3,
    start: &Joints,
    base_from_grasp: &Isometry3<f64>,
    cloud: Option<&[[f64; 3]]>,
    cfg: &PlanConfig,
) -> Result<GraspPlan> {
    let flip = Isometry3::rotation(Vector3::z() * std::f64::consts::PI);
    let a = plan_one(arm, start, base_from_grasp, cloud, cfg);
    let b = plan_one(arm, start, &(base_from_grasp * flip), cloud, cfg);
    let travel = |p: &GraspPlan| -> f64 {
        p.trajectories()
            .map(|(_, t)| {
                t.positions
                    .windows(2)
                    .map(|w| (0..DOF).map(|j| (w[1][j] - w[0][j]).abs()).sum::<f64>())
                    .sum::<f64>()
            })
            .sum()
    };
    match (a, b) {
        (Ok(pa), Ok(pb)) => Ok(if travel(&pb) < travel(&pa) { pb } else { pa }),
        (Ok(p), Err(_)) | (Err(_), Ok(p)) => Ok(p),
        (Err(e), Err(_)) => Err(e),
    }
}

fn plan_one(
    arm: &Fr3,
    start: &Joints,
    base_from_grasp: &Isometry3<f64>,
    cloud: Option<&[[f64; 3]]>,
    cfg: &PlanConfig,
) -> Result<GraspPlan> {
    if !arm.limits.within(start, 0.0) {
        return Err(RobotError::Input {
            what: "start joints",
            why: format!("{start:?} are outside the joint limits"),
        });
    }
    let g = *base_from_grasp;
    let approach = g.rotation * Vector3::z();
    let pre = Isometry3::from_parts(
        (g.translation.vector - approach * cfg.pre_grasp_offset).into(),
        g.rotation,
    );
    let lift = Isometry3::from_parts(
        (g.translation.vector + Vector3::z() * cfg.lift_height).into(),
        g.rotation,
    );
    for (pose, what) in [(&pre, "pre-grasp"), (&g, "grasp"), (&lift, "lift")] {
        check_workspace(cfg, pose, what)?;
    }
    if let Some(cloud) = cloud {
        let hand = HandCollisionModel::franka(cfg.open_width, cfg.clearance);
        let steps = ((cfg.pre_grasp_offset / 0.01).ceil() as usize).max(1);
        for k in 0..=steps {
            let pose = pre.lerp_slerp(&g, k as f64 / steps as f64);
            let hits = hand_hits(&hand, &pose, cloud);
            if !hits.is_empty() {
                let d = cfg.pre_grasp_offset * (1.0 - k as f64 / steps as f64);
                let parts: Vec<String> = hits
                    .iter()
                    .map(|(p, n)| format!("{n} in the {p}"))
                    .collect();
                return Err(refuse(format!(
                    "the open hand collides with scene points ({}) {d:.3} m before the grasp pose",
                    parts.join(", ")
                )));
            }
        }
    }
    let f = flange_from_grasp();
    let (pre_f, g_f, lift_f) = (pre * f.inverse(), g * f.inverse(), lift * f.inverse());
    let pre_q = arm
        .ik(&pre_f, start)
        .map_err(|e| match e {
            RobotError::Unreachable { why, .. } => RobotError::Unreachable {
                what: "pre-grasp pose".into(),
                why,
            },
            e => e,
        })?
        .joints;
    let to_pre = point_to_point(start, &pre_q, &cfg.planning_limits(&arm.limits), 1.0);
    let (approach_traj, grasp_q) = straight_line(arm, &pre_q, &pre_f, &g_f, cfg, "approach")?;
    let (lift_traj, lift_q) = straight_line(arm, &grasp_q, &g_f, &lift_f, cfg, "lift")?;
    let mut steps = vec![
        Step::Gripper(GripperCommand::Move {
            width: cfg.open_width,
            speed: cfg.grasp_speed,
        }),
        Step::Move {
            name: "to pre-grasp",
            trajectory: to_pre,
        },
        Step::Move {
            name: "approach",
            trajectory: approach_traj,
        },
        Step::Gripper(GripperCommand::Grasp {
            width: 0.0,
            speed: cfg.grasp_speed,
            force: cfg.grasp_force,
        }),
        Step::Move {
            name: "lift",
            trajectory: lift_traj,
        },
    ];
    if let Some(r) = &cfg.retreat {
        if !arm.limits.within(r, 0.0) {
            return Err(RobotError::Input {
                what: "retreat joints",
                why: format!("{r:?} are outside the joint limits"),
            });
        }
        steps.push(Step::Move {
            name: "retreat",
            trajectory: point_to_point(&lift_q, r, &cfg.planning_limits(&arm.limits), 1.0),
        });
    }
    let plan = GraspPlan {
        steps,
        base_from_grasp: g,
        pre_grasp: pre_q,
        grasp: grasp_q,
        lift: lift_q,
    };
    check_limits(arm, &plan)?;
    Ok(plan)
}

/// Every sample within the position limits and every finite difference within the velocity,
/// acceleration and jerk limits.
pub fn check_limits(arm: &Fr3, plan: &GraspPlan) -> Result<()> {
    for (name, t) in plan.trajectories() {
        check_trajectory(arm, name, t)?;
    }
    Ok(())
}

/// A checked joint-space move from `q0` to `q1` (e.g. to the ready pose).
pub fn plan_move(arm: &Fr3, q0: &Joints, q1: &Joints, cfg: &PlanConfig) -> Result<JointTrajectory> {
    for (what, q) in [("start", q0), ("goal", q1)] {
        if !arm.limits.within(q, 0.0) {
            return Err(refuse(format!(
                "the {what} {q:?} is outside the joint limits"
            )));
        }
    }
    let t = crate::trajectory::point_to_point(q0, q1, &cfg.planning_limits(&arm.limits), 1.0);
    check_trajectory(arm, "move", &t)?;
    Ok(t)
}

/// One trajectory within the limits (see [`check_limits`]).
pub fn check_trajectory(arm: &Fr3, name: &str, t: &JointTrajectory) -> Result<()> {
    let l = &arm.limits;
    {
        if let Some((k, q)) = t
            .positions
            .iter()
            .enumerate()
            .find(|(_, q)| !l.within(q, 0.0))
        {
            return Err(refuse(format!(
                "{name}: sample {k} leaves the joint limits ({q:?})"
            )));
        }
        // Velocity sample by sample against the position-based limit where it is commanded.
        for (k, w) in t.positions.windows(2).enumerate() {
            for (i, (a, b)) in w[0].iter().zip(&w[1]).enumerate() {
                let v = (b - a) / DT;
                let max = l.velocity_at(i, *b, v > 0.0);
                if v.abs() > max {
                    return Err(refuse(format!(
                        "{name}: joint {} velocity {:.3} at sample {} exceeds {max:.3} (the limit at {b:.3} rad)",
                        i + 1,
                        v.abs(),
                        k + 1,
                    )));
                }
            }
        }
        let [v, a, j] = t.peak_derivatives();
        for i in 0..DOF {
            for (what, got, max) in [
                ("velocity", v[i], l.velocity[i]),
                ("acceleration", a[i], l.acceleration[i]),
                ("jerk", j[i], l.jerk[i]),
            ] {
                if got > max {
                    return Err(refuse(format!(
                        "{name}: joint {} {what} {got:.3} exceeds {max}",
                        i + 1
                    )));
                }
            }
        }
    }
    Ok(())
}
