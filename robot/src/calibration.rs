//! Hand-eye calibration: where the camera is relative to the robot, so a camera-frame grasp
//! becomes a base-frame target. Eye-to-hand: a fixed base-from-camera transform. Eye-in-hand:
//! flange-from-camera plus the joint configuration the frame was captured at.
//!
//! File (JSON, 4x4 row-major, metres): `{"type": "eye_to_hand", "base_from_camera": [[...], ...]}`
//! or `{"type": "eye_in_hand", "flange_from_camera": [[...], ...], "capture_joints": [q1, .., q7]}`.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::Deserialize;

use crate::fr3::{Fr3, Joints};
use crate::{Result, RobotError};

#[derive(Debug, Clone, PartialEq)]
pub enum HandEye {
    EyeToHand {
        base_from_camera: Isometry3<f64>,
    },
    EyeInHand {
        flange_from_camera: Isometry3<f64>,
        capture_joints: Joints,
    },
}

#[derive(Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
enum File {
    EyeToHand {
        base_from_camera: [[f64; 4]; 4],
    },
    EyeInHand {
        flange_from_camera: [[f64; 4]; 4],
        capture_joints: Joints,
    },
}

/// A row-major 4x4 as a rigid isometry, or an error saying why it is not one.
pub fn isometry(m: &[[f64; 4]; 4], what: &'static str) -> Result<Isometry3<f64>> {
    let bad = |why: String| RobotError::Input { what, why };
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad("has non-finite entries".into()));
    }
    if (m[3][0], m[3][1], m[3][2], m[3][3]) != (0.0, 0.0, 0.0, 1.0) {
        return Err(bad(format!("last row is {:?}, not [0, 0, 0, 1]", m[3])));
    }
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if orth > 1e-6 || (det - 1.0).abs() > 1e-6 {
        return Err(bad(format!(
            "rotation is not orthonormal with det 1 (|RtR - I| = {orth:.2e}, det = {det:.6})"
        )));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::new(m[0][3], m[1][3], m[2][3]),
        rot,
    ))
}

/// Row-major 4x4 of an isometry.
pub fn matrix(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = t.to_homogeneous();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

impl HandEye {
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| RobotError::Input {
            what: "calibration",
            why: format!("{}: {e}", path.display()),
        })?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Parses the file format above; `source` (a path, or a request field) prefixes errors.
    pub fn from_json(text: &str, source: &str) -> Result<Self> {
        let bad = |why: String| RobotError::Input {
            what: "calibration",
            why: format!("{source}: {why}"),
        };
        let f: File = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        let named = |e: RobotError| bad(e.to_string());
        Ok(match f {
            File::EyeToHand { base_from_camera } => HandEye::EyeToHand {
                base_from_camera: isometry(&base_from_camera, "base_from_camera").map_err(named)?,
            },
            File::EyeInHand {
                flange_from_camera,
                capture_joints,
            } => HandEye::EyeInHand {
                flange_from_camera: isometry(&flange_from_camera, "flange_from_camera")
                    .map_err(named)?,
                capture_joints,
            },
        })
    }

    /// Base-from-camera at capture time.
    pub fn base_from_camera(&self, arm: &Fr3) -> Isometry3<f64> {
        match self {
            HandEye::EyeToHand { base_from_camera } => *base_from_camera,
            HandEye::EyeInHand {
                flange_from_camera,
                capture_joints,
            } => arm.flange(capture_joints) * flange_from_camera,
        }
    }
}
