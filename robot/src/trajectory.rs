//! Jerk-limited joint trajectories sampled at 1 kHz: each segment is a point-to-point move on the
//! 7th-order polynomial time law `s = 35t^4 - 84t^5 + 70t^6 - 20t^7` (zero velocity, acceleration
//! and jerk at both ends), its duration the shortest that keeps every joint within its velocity,
//! acceleration and jerk limits (scaled by a safety factor).

use crate::fr3::{JointLimits, Joints, DOF};

/// The control period of the FR3 real-time loop.
pub const DT: f64 = 1e-3;

/// Peak |s'|, |s''|, |s'''| of the time law on [0, 1].
const PEAKS: [f64; 3] = [2.1875, 7.513_188_404_399_293, 52.5];

/// Points along a move at which the position-based velocity limits are evaluated.
const CURVE_SAMPLES: usize = 64;

/// ds/dt of the time law.
fn law_rate(t: f64) -> f64 {
    140.0 * (t * (1.0 - t)).powi(3)
}

/// d2s/dt2 of the time law.
fn law_acceleration(t: f64) -> f64 {
    420.0 * (t * (1.0 - t)).powi(2) * (1.0 - 2.0 * t)
}

/// d3s/dt3 of the time law.
fn law_jerk(t: f64) -> f64 {
    840.0 * t * (1.0 - t) * (5.0 * t * t - 5.0 * t + 1.0)
}

pub(crate) fn law(t: f64) -> f64 {
    let t2 = t * t;
    let t4 = t2 * t2;
    t4 * (35.0 - 84.0 * t + 70.0 * t2 - 20.0 * t2 * t)
}

/// Joint positions every [`DT`] seconds, first and last sample included.
#[derive(Debug, Clone, PartialEq)]
pub struct JointTrajectory {
    pub positions: Vec<Joints>,
}

impl JointTrajectory {
    pub fn duration(&self) -> f64 {
        self.positions.len().saturating_sub(1) as f64 * DT
    }

    /// Finite-difference velocity, acceleration and jerk maxima per joint (what a 1 kHz
    /// controller sees).
    pub fn peak_derivatives(&self) -> [Joints; 3] {
        let p = &self.positions;
        let mut out = [[0.0; DOF]; 3];
        for k in 0..p.len() {
            for j in 0..DOF {
                if k + 1 < p.len() {
                    let v = (p[k + 1][j] - p[k][j]) / DT;
                    out[0][j] = f64::max(out[0][j], v.abs());
                }
                if k + 2 < p.len() {
                    let a = (p[k + 2][j] - 2.0 * p[k + 1][j] + p[k][j]) / (DT * DT);
                    out[1][j] = f64::max(out[1][j], a.abs());
                }
                if k + 3 < p.len() {
                    let jk = (p[k + 3][j] - 3.0 * p[k + 2][j] + 3.0 * p[k + 1][j] - p[k][j])
                        / (DT * DT * DT);
                    out[2][j] = f64::max(out[2][j], jk.abs());
                }
            }
        }
        out
    }

    /// Appends another trajectory that starts where this one ends.
    pub fn extend(&mut self, next: &JointTrajectory) {
        let skip = usize::from(!self.positions.is_empty());
        self.positions.extend(next.positions.iter().skip(skip));
    }
}

/// The fastest septic move from `q0` to `q1` within `safety` times the limits.
pub fn point_to_point(
    q0: &Joints,
    q1: &Joints,
    limits: &JointLimits,
    safety: f64,
) -> JointTrajectory {
    let mut t: f64 = 0.0;
    for j in 0..DOF {
        let d = (q1[j] - q0[j]).abs();
        if d == 0.0 {
            continue;
        }
        // Position-based velocity limits: s'(u) d / T within the limit at q(u) along the move.
        let up = q1[j] > q0[j];
        for k in 0..=CURVE_SAMPLES {
            let u = k as f64 / CURVE_SAMPLES as f64;
            let q = q0[j] + law(u) * (q1[j] - q0[j]);
            // Floored so a goal at the very end of a range cannot ask for an endless move
            // (the plan's limit check refuses what the floor lets through).
            let v = safety * limits.velocity_at(j, q, up).max(0.05 * limits.velocity[j]);
            t = t.max(d * law_rate(u) / v);
        }
        t = t
            .max(d * PEAKS[0] / (safety * limits.velocity[j]))
            .max((d * PEAKS[1] / (safety * limits.acceleration[j])).sqrt())
            .max((d * PEAKS[2] / (safety * limits.jerk[j])).cbrt());
    }
    let n = ((t / DT).ceil() as usize).max(1);
    let positions = (0..=n)
        .map(|k| {
            let s = law(k as f64 / n as f64);
            std::array::from_fn(|j| q0[j] + s * (q1[j] - q0[j]))
        })
        .collect();
    JointTrajectory { positions }
}

/// A natural cubic spline through joint waypoints at uniform knots `s = i / (n - 1)`.
struct Spline<'a> {
    points: &'a [Joints],
    /// Second derivatives d2q/ds2 at the knots (zero at both ends).
    m: Vec<Joints>,
}

impl<'a> Spline<'a> {
    fn new(points: &'a [Joints]) -> Self {
        let n = points.len();
        let mut m = vec![[0.0; DOF]; n];
        if n > 2 {
            // M[i-1] + 4 M[i] + M[i+1] = 6 (y[i+1] - 2 y[i] + y[i-1]) / h^2, M[0] = M[n-1] = 0
            // (Thomas algorithm; the system is diagonally dominant).
            let h = 1.0 / (n - 1) as f64;
            let mut c = vec![0.0; n];
            let mut d = vec![[0.0; DOF]; n];
            for i in 1..n - 1 {
                let denom = 4.0 - if i > 1 { c[i - 1] } else { 0.0 };
                c[i] = 1.0 / denom;
                for j in 0..DOF {
                    let rhs =
                        6.0 * (points[i + 1][j] - 2.0 * points[i][j] + points[i - 1][j]) / (h * h);
                    let prev = if i > 1 { d[i - 1][j] } else { 0.0 };
                    d[i][j] = (rhs - prev) / denom;
                }
            }
            for i in (1..n - 1).rev() {
                for j in 0..DOF {
                    m[i][j] = d[i][j] - c[i] * m[i + 1][j];
                }
            }
        }
        Self { points, m }
    }

    /// q, dq/ds, d2q/ds2 and d3q/ds3 at `s` in [0, 1].
    fn eval(&self, s: f64) -> [Joints; 4] {
        let segments = self.points.len() - 1;
        let h = 1.0 / segments as f64;
        let i = ((s / h).floor() as usize).min(segments - 1);
        let t = (s / h - i as f64).clamp(0.0, 1.0);
        let (y0, y1, m0, m1) = (
            &self.points[i],
            &self.points[i + 1],
            &self.m[i],
            &self.m[i + 1],
        );
        let u = 1.0 - t;
        let mut out = [[0.0; DOF]; 4];
        for j in 0..DOF {
            out[0][j] = u * y0[j]
                + t * y1[j]
                + h * h / 6.0 * ((u.powi(3) - u) * m0[j] + (t.powi(3) - t) * m1[j]);
            out[1][j] = (y1[j] - y0[j]) / h
                + h / 6.0 * (-(3.0 * u * u - 1.0) * m0[j] + (3.0 * t * t - 1.0) * m1[j]);
            out[2][j] = u * m0[j] + t * m1[j];
            out[3][j] = (m1[j] - m0[j]) / h;
        }
        out
    }
}

/// One move through `waypoints` (two or more; the first is the start): the septic time law
/// along a natural cubic spline of them, timed as fast as the limits (times `safety`) allow.
/// Unlike chained point-to-point moves it does not stop at every waypoint, so its jerk stays
/// near what its acceleration needs (a robot extrapolating lost cycles then lands close to it).
pub fn through_waypoints(
    waypoints: &[Joints],
    limits: &JointLimits,
    safety: f64,
) -> JointTrajectory {
    match waypoints {
        [] => return JointTrajectory { positions: vec![] },
        [q] => {
            return JointTrajectory {
                positions: vec![*q],
            }
        }
        [a, b] => return point_to_point(a, b, limits, safety),
        _ => {}
    }
    let spline = Spline::new(waypoints);
    // With s = law(t / T) every time derivative of q scales as T^-k: evaluate them for T = 1
    // and solve each limit for T.
    let grid = 64 * waypoints.len();
    let mut t: f64 = 0.0;
    for k in 0..=grid {
        let u = k as f64 / grid as f64;
        let [q, d1, d2, d3] = spline.eval(law(u));
        let (s1, s2, s3) = (law_rate(u), law_acceleration(u), law_jerk(u));
        for j in 0..DOF {
            let v = d1[j] * s1;
            let a = d2[j] * s1 * s1 + d1[j] * s2;
            let jk = d3[j] * s1.powi(3) + 3.0 * d2[j] * s1 * s2 + d1[j] * s3;
            let vmax = safety
                * limits
                    .velocity_at(j, q[j], v > 0.0)
                    .max(0.05 * limits.velocity[j]);
            t = t
                .max(v.abs() / vmax)
                .max((a.abs() / (safety * limits.acceleration[j])).sqrt())
                .max((jk.abs() / (safety * limits.jerk[j])).cbrt());
        }
    }
    // The grid can miss a peak between its points by a little; 2% covers it.
    let n = ((1.02 * t / DT).ceil() as usize).max(1);
    let mut positions: Vec<Joints> = (0..=n)
        .map(|k| spline.eval(law(k as f64 / n as f64))[0])
        .collect();
    // Exactly the waypoints at both ends (the spline's evaluation rounds).
    positions[0] = waypoints[0];
    positions[n] = waypoints[waypoints.len() - 1];
    JointTrajectory { positions }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_time_law_peaks_are_right() {
        // First, second and third derivatives of the law, in closed form.
        let n = 200_000;
        let mut peaks = [0.0f64; 3];
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let u = 1.0 - t;
            let d = [
                140.0 * t.powi(3) * u.powi(3),
                420.0 * t * t * u * u * (1.0 - 2.0 * t),
                840.0 * t * u * (5.0 * t * t - 5.0 * t + 1.0),
            ];
            for i in 0..3 {
                peaks[i] = peaks[i].max(d[i].abs());
            }
        }
        for i in 0..3 {
            assert!(
                (peaks[i] - PEAKS[i]).abs() / PEAKS[i] < 1e-6,
                "peak {i}: {} vs {}",
                peaks[i],
                PEAKS[i]
            );
        }
        // The closed-form first derivative is the law's.
        let h = 1e-6;
        assert!(((law(0.3 + h) - law(0.3 - h)) / (2.0 * h) - 140.0 * 0.027 * 0.343).abs() < 1e-6);
    }

    #[test]
    fn a_move_through_waypoints_keeps_moving_within_the_limits_and_ends_on_them() {
        let limits = JointLimits::fr3();
        // A gently curving joint path, like IK samples along a short Cartesian line.
        let waypoints: Vec<Joints> = (0..=8)
            .map(|k| {
                let s = k as f64 / 8.0;
                std::array::from_fn(|j| {
                    0.1 * j as f64 + 0.3 * s + 0.05 * (3.0 * s + j as f64).sin()
                })
            })
            .collect();
        let safety = 0.5;
        let t = through_waypoints(&waypoints, &limits, safety);
        assert_eq!(t.positions.first(), waypoints.first());
        assert_eq!(t.positions.last(), waypoints.last());
        let [v, a, j] = t.peak_derivatives();
        for i in 0..DOF {
            assert!(
                v[i] <= safety * limits.velocity[i] * 1.001,
                "joint {i} velocity {}",
                v[i]
            );
            assert!(
                a[i] <= safety * limits.acceleration[i] * 1.001,
                "joint {i} acceleration {}",
                a[i]
            );
            assert!(
                j[i] <= safety * limits.jerk[i] * 1.001,
                "joint {i} jerk {}",
                j[i]
            );
        }
        // It passes through every waypoint (the spline interpolates them) ...
        for w in &waypoints {
            let closest = t
                .positions
                .iter()
                .map(|q| (0..DOF).map(|j| (q[j] - w[j]).abs()).fold(0.0, f64::max))
                .fold(f64::INFINITY, f64::min);
            assert!(closest < 1e-3, "waypoint {w:?} missed by {closest}");
        }
        // ... without stopping at any: joint 0 advances every cycle between the ends.
        let p = &t.positions;
        assert!(p
            .windows(2)
            .skip(5)
            .take(p.len() - 11)
            .all(|w| w[1][0] > w[0][0]));
        // Chained point-to-point moves stop at every waypoint; their jerk is far higher.
        let mut chained = JointTrajectory { positions: vec![] };
        for w in waypoints.windows(2) {
            chained.extend(&point_to_point(&w[0], &w[1], &limits, safety));
        }
        let jc = chained.peak_derivatives()[2];
        let (ours, theirs) = (
            j.iter().fold(0.0, |m: f64, x| m.max(*x)),
            jc.iter().fold(0.0, |m: f64, x| m.max(*x)),
        );
        assert!(ours < 0.2 * theirs, "jerk {ours} vs chained {theirs}");
    }
}
