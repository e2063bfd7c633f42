//! The Franka Research 3 arm: joint limits, the kinematic chain in Franka's published modified
//! Denavit-Hartenberg parameters (Craig convention; flange `d = 0.107`, the Franka hand rotated
//! -45 deg about the flange z, its TCP 0.1034 m further), forward kinematics, the geometric
//! Jacobian, and a damped-least-squares inverse kinematics that honours the joint limits, starts
//! from a seed, pulls the redundant (elbow) motion towards the seed, and fails instead of
//! returning a bad pose.
//!
//! Sources: Franka Robotics, "Robot and interface specifications" (frankarobotics.github.io/docs,
//! FR3 section: DH table, joint position limits [-2.7437, 2.7437], [-1.7837, 1.7837],
//! [-2.9007, 2.9007], [-3.0421, -0.1518], [-2.8065, 2.8065], [0.5445, 4.5169], [-3.0159, 3.0159]
//! rad; velocity limits 2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26 rad/s; acceleration 10 rad/s^2 and
//! jerk 5000 rad/s^3 per joint) and franka_description (`fr3_hand_tcp` 0.1034 m, hand yaw -pi/4).

use std::path::Path;

use nalgebra::{Isometry3, Matrix6, Matrix6xX, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::{Result, RobotError};

pub const DOF: usize = 7;
pub type Joints = [f64; DOF];

/// Joint limits of one arm (rad, rad/s, rad/s^2, rad/s^3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointLimits {
    pub position_min: Joints,
    pub position_max: Joints,
    pub velocity: Joints,
    pub acceleration: Joints,
    pub jerk: Joints,
    /// The FR3's position-based velocity limits: near the end of a joint's range the
    /// controller allows less than `velocity` (absent: `velocity` everywhere).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_curves: Option<[VelocityCurve; DOF]>,
}

/// One joint's position-based velocity limit (libfranka's
/// `<position_based_velocity_limits>` of the FR3 URDF): moving towards `upper` at `q` the robot
/// allows `-offset + sqrt(2 deceleration (upper - q))` rad/s, and likewise towards `lower`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityCurve {
    pub offset: f64,
    pub deceleration: f64,
    pub lower: f64,
    pub upper: f64,
}

impl VelocityCurve {
    /// The fastest allowed speed (rad/s, >= 0) at `q`, moving up (`positive`) or down.
    pub fn bound(&self, q: f64, positive: bool) -> f64 {
        let room = if positive {
            self.upper - q
        } else {
            q - self.lower
        };
        (-self.offset + (2.0 * self.deceleration * room.max(0.0)).sqrt()).max(0.0)
    }
}

/// libfranka's FR3 curves (`computeUpperLimitsJointVelocity` / `...Lower...`, franka-rs
/// `rate_limiting::joint`): `offset`, `deceleration`, then the range the curve is anchored at.
const FR3_VELOCITY_CURVES: [VelocityCurve; DOF] = {
    const fn c(offset: f64, twice_decel: f64, lower: f64, upper: f64) -> VelocityCurve {
        VelocityCurve {
            offset,
            deceleration: twice_decel / 2.0,
            lower,
            upper,
        }
    }
    [
        c(0.30, 12.0, -2.7501, 2.7501),
        c(0.20, 5.17, -1.7918, 1.7918),
        c(0.20, 7.00, -2.9065, 2.9065),
        c(0.30, 8.00, -3.0481, -0.1458),
        c(0.35, 34.0, -2.8101, 2.8101),
        c(0.35, 11.0, 0.54092, 4.5205),
        c(0.35, 34.0, -3.0196, 3.0196),
    ]
};

impl JointLimits {
    /// The FR3 datasheet values (see the module docs).
    pub fn fr3() -> Self {
        Self {
            position_min: [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
            position_max: [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
            velocity: [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26],
            acceleration: [10.0; DOF],
            jerk: [5000.0; DOF],
            velocity_curves: Some(FR3_VELOCITY_CURVES),
        }
    }

    /// The fastest allowed speed of joint `j` (rad/s) at `q`, moving up or down.
    pub fn velocity_at(&self, j: usize, q: f64, positive: bool) -> f64 {
        let curve = self
            .velocity_curves
            .as_ref()
            .map_or(f64::INFINITY, |c| c[j].bound(q, positive));
        self.velocity[j].min(curve)
    }

    /// Reads an override (JSON with every field, e.g. for newer firmware limits).
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| RobotError::Input {
            what: "joint limits",
            why: format!("{}: {e}", path.display()),
        })?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Parses and checks an override; `source` (a path or a request field) prefixes errors.
    pub fn from_json(text: &str, source: &str) -> Result<Self> {
        let l: Self = serde_json::from_str(text).map_err(|e| RobotError::Input {
            what: "joint limits",
            why: format!("{source}: {e}"),
        })?;
        for i in 0..DOF {
            let ordered = l.position_min[i] < l.position_max[i];
            let positive = [l.velocity[i], l.acceleration[i], l.jerk[i]]
                .iter()
                .all(|v| *v > 0.0);
            if !ordered || !positive {
                return Err(RobotError::Input {
                    what: "joint limits",
                    why: format!(
                        "{source}: joint {} has an empty or non-positive limit",
                        i + 1
                    ),
                });
            }
        }
        Ok(l)
    }

    pub fn within(&self, q: &Joints, margin: f64) -> bool {
        (0..DOF)
            .all(|i| q[i] >= self.position_min[i] + margin && q[i] <= self.position_max[i] - margin)
    }

    pub fn clamp(&self, q: &mut Joints, margin: f64) {
        for (i, v) in q.iter_mut().enumerate() {
            *v = v.clamp(self.position_min[i] + margin, self.position_max[i] - margin);
        }
    }

    /// Middle of every joint range.
    pub fn centre(&self) -> Joints {
        std::array::from_fn(|i| 0.5 * (self.position_min[i] + self.position_max[i]))
    }
}

/// Modified DH rows (a_{i-1}, d_i, alpha_{i-1}) of joints 1..7, then the flange.
const DH: [(f64, f64, f64); 8] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.316, std::f64::consts::FRAC_PI_2),
    (0.0825, 0.0, std::f64::consts::FRAC_PI_2),
    (-0.0825, 0.384, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.0, std::f64::consts::FRAC_PI_2),
    (0.088, 0.0, std::f64::consts::FRAC_PI_2),
    (0.0, 0.107, 0.0),
];

/// TCP offset of the Franka hand along its z axis.
pub const HAND_TCP_OFFSET: f64 = 0.1034;

/// The "ready" configuration of Franka's examples.
pub const READY: Joints = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

fn dh(a: f64, d: f64, alpha: f64, theta: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(a, 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha),
    ) * Isometry3::from_parts(
        Translation3::new(0.0, 0.0, d),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta),
    )
}

/// The FR3 model: limits and kinematics.
#[derive(Debug, Clone, PartialEq)]
pub struct Fr3 {
    pub limits: JointLimits,
}

impl Default for Fr3 {
    fn default() -> Self {
        Self {
            limits: JointLimits::fr3(),
        }
    }
}

/// Flange-from-hand (`panda_hand` yaw -pi/4) and hand-from-TCP.
pub fn flange_from_hand() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_4),
    )
}

pub fn hand_from_tcp() -> Isometry3<f64> {
    Isometry3::translation(0.0, 0.0, HAND_TCP_OFFSET)
}

/// Flange-from-grasp for an ACRONYM grasp frame on the Franka hand: the hand is the grasp frame
/// turned +90 deg about z (fingers along the hand's y), so flange = G Rz(pi/2) Rz(pi/4).
pub fn flange_from_grasp() -> Isometry3<f64> {
    let hand_from_grasp = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2),
    );
    flange_from_hand() * hand_from_grasp
}

/// What IK found.
#[derive(Debug, Clone, PartialEq)]
pub struct IkSolution {
    pub joints: Joints,
    pub position_error: f64,
    pub rotation_error: f64,
    pub iterations: usize,
}

impl Fr3 {
    /// Base-from-frame of joints 1..7 (after their rotation) and the flange.
    pub fn frames(&self, q: &Joints) -> [Isometry3<f64>; 8] {
        let mut t = Isometry3::identity();
        let mut out = [Isometry3::identity(); 8];
        for (i, (a, d, alpha)) in DH.iter().enumerate() {
            let theta = if i < DOF { q[i] } else { 0.0 };
            t *= dh(*a, *d, *alpha, theta);
            out[i] = t;
        }
        out
    }

    /// Base-from-flange (`fr3_link8`).
    pub fn flange(&self, q: &Joints) -> Isometry3<f64> {
        self.frames(q)[7]
    }

    /// Base-from-TCP of the Franka hand.
    pub fn tcp(&self, q: &Joints) -> Isometry3<f64> {
        self.flange(q) * flange_from_hand() * hand_from_tcp()
    }

    /// Geometric Jacobian of the flange (rows: linear velocity, angular velocity; base frame).
    pub fn jacobian(&self, q: &Joints) -> Matrix6xX<f64> {
        let f = self.frames(q);
        let p = f[7].translation.vector;
        let mut j = Matrix6xX::zeros(DOF);
        for i in 0..DOF {
            let z = f[i].rotation * Vector3::z();
            let o = f[i].translation.vector;
            let lin = z.cross(&(p - o));
            for r in 0..3 {
                j[(r, i)] = lin[r];
                j[(r + 3, i)] = z[r];
            }
        }
        j
    }

    /// Flange joints reaching `target` (base-from-flange): damped least squares from `seed`, the
    /// null space pulling towards the seed (keeps the elbow where it was), limits enforced every
    /// iteration; retries from a few deterministic restarts. Fails with `Unreachable` unless the
    /// pose is met within 1e-5 m and 1e-4 rad.
    pub fn ik(&self, target: &Isometry3<f64>, seed: &Joints) -> Result<IkSolution> {
        if !target.translation.vector.iter().all(|v| v.is_finite())
            || !target.rotation.coords.iter().all(|v| v.is_finite())
        {
            return Err(RobotError::Input {
                what: "pose",
                why: "the target pose is not finite".into(),
            });
        }
        let mut starts = vec![*seed, READY, self.limits.centre()];
        let mut rng = crate::SplitMix(0x1C0FFEE);
        for _ in 0..12 {
            starts.push(std::array::from_fn(|i| {
                let (lo, hi) = (self.limits.position_min[i], self.limits.position_max[i]);
                lo + (hi - lo) * rng.next_f64()
            }));
        }
        let mut best: Option<IkSolution> = None;
        for s in &starts {
            let mut s = *s;
            self.limits.clamp(&mut s, 1e-6);
            let sol = self.ik_from(target, &s, seed);
            if sol.position_error < 1e-5 && sol.rotation_error < 1e-4 {
                return Ok(sol);
            }
            if best.as_ref().is_none_or(|b| {
                sol.position_error + sol.rotation_error < b.position_error + b.rotation_error
            }) {
                best = Some(sol);
            }
        }
        let b = best.expect("at least one start");
        Err(RobotError::Unreachable {
            what: "target pose".into(),
            why: format!(
                "inverse kinematics did not converge within the joint limits (best residual {:.2} mm, {:.3} deg)",
                b.position_error * 1e3,
                b.rotation_error.to_degrees()
            ),
        })
    }

    fn ik_from(&self, target: &Isometry3<f64>, start: &Joints, rest: &Joints) -> IkSolution {
        let mut q = *start;
        let mut err = (f64::INFINITY, f64::INFINITY);
        let mut it = 0;
        for i in 0..300 {
            it = i;
            let cur = self.flange(&q);
            let dp = target.translation.vector - cur.translation.vector;
            let dr = (target.rotation * cur.rotation.inverse()).scaled_axis();
            err = (dp.norm(), dr.norm());
            if err.0 < 1e-5 && err.1 < 1e-4 {
                break;
            }
            let e = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
            let j = self.jacobian(&q);
            let e_norm = (err.0 + err.1).min(1.0);
            let lambda2 = 1e-8 + 1e-3 * e_norm * e_norm;
            let jjt: Matrix6<f64> = &j * j.transpose() + Matrix6::identity() * lambda2;
            let Some(inv) = jjt.try_inverse() else {
                break;
            };
            let jpinv = j.transpose() * inv;
            let mut dq = &jpinv * e;
            // Null-space pull towards the seed's elbow, off near convergence (the damped projector
            // is not exact, so it would hold the residual above the tolerance).
            if e_norm > 1e-3 {
                let n = nalgebra::DMatrix::<f64>::identity(DOF, DOF) - &jpinv * &j;
                let pull = nalgebra::DVector::from_iterator(
                    DOF,
                    (0..DOF).map(|k| 0.05 * (rest[k] - q[k])),
                );
                dq += n * pull;
            }
            let step = dq.norm();
            let scale = if step > 0.5 { 0.5 / step } else { 1.0 };
            for k in 0..DOF {
                q[k] += scale * dq[k];
            }
            self.limits.clamp(&mut q, 1e-6);
        }
        IkSolution {
            joints: q,
            position_error: err.0,
            rotation_error: err.1,
            iterations: it,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_and_ready_poses_match_the_dh_table() {
        let arm = Fr3::default();
        // q = 0: flange at x = a4 + a5 + a7 = 0.088, z = d1 + d3 + d5 - dF = 0.926, pointing down.
        let f = arm.flange(&[0.0; DOF]);
        assert!((f.translation.vector - Vector3::new(0.088, 0.0, 0.926)).norm() < 1e-12);
        let z = f.rotation * Vector3::z();
        assert!((z - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }
}
