//! Scene geometry shared by every crate (`docs/design/graspmolmo-pipeline.md` §1): rigid transforms
//! whose type names both frames, camera intrinsics (OpenCV frame), 6-DoF grasps in the
//! ACRONYM/Franka hand convention, the gripper's matching volume, and convention converters.

use std::fmt;
use std::marker::PhantomData;
use std::path::Path;

use crate::{DataError, Result};

/// A coordinate frame, named in error messages.
pub trait Frame {
    const NAME: &'static str;
}

macro_rules! frames {
    ($($(#[$doc:meta])* $name:ident = $text:literal;)*) => {$(
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub struct $name;
        impl Frame for $name {
            const NAME: &'static str = $text;
        }
    )*};
}

frames! {
    /// OpenCV camera frame: x right, y down, z forward.
    Camera = "camera";
    /// ACRONYM/Franka hand frame: origin at the hand base, +z approach, +x closing.
    Grasp = "grasp";
    /// A world frame (z up by convention).
    World = "world";
    /// The robot base frame.
    Base = "base";
    /// TaskGrasp's native grasp frame (x approach, origin 0.09 m along it).
    TaskGraspFrame = "taskgrasp-grasp";
    /// Franka's `panda_hand_tcp`: the grasp frame moved 0.1034 m along the approach, midway
    /// between the finger pads.
    Tcp = "tcp";
    /// Franka's `panda_hand` frame: the grasp frame turned +90 deg about z (fingers slide along y).
    FrankaHand = "panda_hand";
}

/// A rigid transform mapping coordinates in frame `From` to frame `To` (`p_to = T * p_from`),
/// stored as a row-major 4x4 matrix acting on column vectors.
pub struct Transform<To, From> {
    pub m: [[f64; 4]; 4],
    _frames: PhantomData<(To, From)>,
}

pub type CameraFromGrasp = Transform<Camera, Grasp>;
pub type WorldFromCamera = Transform<World, Camera>;
pub type WorldFromGrasp = Transform<World, Grasp>;

impl<To, From> Clone for Transform<To, From> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<To, From> Copy for Transform<To, From> {}
impl<To, From> PartialEq for Transform<To, From> {
    fn eq(&self, other: &Self) -> bool {
        self.m == other.m
    }
}
impl<To: Frame, From: Frame> fmt::Debug for Transform<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}_from_{}{:?}", To::NAME, From::NAME, self.m)
    }
}

/// Why a matrix is not a rigid transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigidError {
    #[error("has a non-finite entry")]
    NonFinite,
    #[error("last row is {0:?}, not [0, 0, 0, 1]")]
    LastRow([f64; 4]),
    #[error("rotation is not orthonormal (max |R^T R - I| = {0:.2e})")]
    NotOrthonormal(f64),
    #[error("rotation has determinant {0:.4}, not +1 (a reflection)")]
    Reflection(f64),
}

/// Tolerance on `R^T R - I` and `det R - 1` when checking rigidity.
pub const RIGID_TOLERANCE: f64 = 1e-4;

impl<To, From> Transform<To, From> {
    pub fn identity() -> Self {
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        Self::from_matrix_unchecked(m)
    }

    /// Wraps a matrix without checking it (use [`Transform::from_matrix`] for user data).
    pub fn from_matrix_unchecked(m: [[f64; 4]; 4]) -> Self {
        Self {
            m,
            _frames: PhantomData,
        }
    }

    /// Wraps a matrix after checking that it is a rigid transform.
    pub fn from_matrix(m: [[f64; 4]; 4]) -> std::result::Result<Self, RigidError> {
        let t = Self::from_matrix_unchecked(m);
        t.check_rigid()?;
        Ok(t)
    }

    /// Parses a row-major 4x4 JSON matrix (`[[r00, r01, r02, tx], ..., [0, 0, 0, 1]]`) and checks
    /// that it is rigid; the error says which of the two failed.
    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        let m: [[f64; 4]; 4] = serde_json::from_str(text)
            .map_err(|e| format!("expected a 4x4 row-major matrix: {e}"))?;
        Self::from_matrix(m).map_err(|e| format!("not a rigid transform: {e}"))
    }

    /// From a rotation (columns = the `From` axes in `To`) and a translation.
    pub fn from_parts(r: [[f64; 3]; 3], t: [f64; 3]) -> Self {
        let mut m = [[0.0; 4]; 4];
        for i in 0..3 {
            m[i][..3].copy_from_slice(&r[i]);
            m[i][3] = t[i];
        }
        m[3][3] = 1.0;
        Self::from_matrix_unchecked(m)
    }

    pub fn rotation(&self) -> [[f64; 3]; 3] {
        let mut r = [[0.0; 3]; 3];
        for (ri, mi) in r.iter_mut().zip(&self.m) {
            ri.copy_from_slice(&mi[..3]);
        }
        r
    }

    pub fn translation(&self) -> [f64; 3] {
        [self.m[0][3], self.m[1][3], self.m[2][3]]
    }

    /// Column `j` of the rotation: the `From` frame's axis j expressed in `To`.
    pub fn axis(&self, j: usize) -> [f64; 3] {
        [self.m[0][j], self.m[1][j], self.m[2][j]]
    }

    pub fn check_rigid(&self) -> std::result::Result<(), RigidError> {
        if self.m.iter().flatten().any(|v| !v.is_finite()) {
            return Err(RigidError::NonFinite);
        }
        if self.m[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(RigidError::LastRow(self.m[3]));
        }
        let r = self.rotation();
        let mut worst = 0f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
            }
        }
        if worst > RIGID_TOLERANCE {
            return Err(RigidError::NotOrthonormal(worst));
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if (det - 1.0).abs() > RIGID_TOLERANCE {
            return Err(RigidError::Reflection(det));
        }
        Ok(())
    }

    /// Maps a point of `From` into `To`.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.m;
        [0, 1, 2].map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
    }

    /// The inverse transform (`From` from `To`), exact for rigid transforms.
    pub fn inverse(&self) -> Transform<From, To> {
        let r = self.rotation();
        let t = self.translation();
        let rt = [0, 1, 2].map(|i| [r[0][i], r[1][i], r[2][i]]);
        let ti = [0, 1, 2].map(|i| -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]));
        Transform::from_parts(rt, ti)
    }

    /// `self * rhs`: composes `To <- From` with `From <- Other`.
    pub fn compose<Other>(&self, rhs: &Transform<From, Other>) -> Transform<To, Other> {
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..4).map(|k| self.m[i][k] * rhs.m[k][j]).sum();
            }
        }
        Transform::from_matrix_unchecked(m)
    }

    /// Reinterprets the frames (for converters between conventions).
    pub fn relabel<A, B>(&self) -> Transform<A, B> {
        Transform::from_matrix_unchecked(self.m)
    }
}

/// Pinhole intrinsics of an image (OpenCV frame; the general 3x3 `K`, skew allowed).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub k: [[f64; 3]; 3],
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum IntrinsicsJson {
    Matrix {
        #[serde(rename = "K")]
        k: [[f64; 3]; 3],
    },
    Focal {
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        #[serde(default)]
        skew: f64,
    },
}

impl Intrinsics {
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self> {
        Self::from_k([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    }

    /// Checks a K matrix: finite, upper triangular with K[2][2] = 1 and non-zero focal lengths.
    pub fn from_k(k: [[f64; 3]; 3]) -> Result<Self> {
        let bad = |why: String| Err(DataError::Intrinsics(why));
        if k.iter().flatten().any(|v| !v.is_finite()) {
            return bad("K has a non-finite entry".into());
        }
        if k[0][0] == 0.0 || k[1][1] == 0.0 {
            return bad(format!(
                "focal lengths must be non-zero (fx = {}, fy = {})",
                k[0][0], k[1][1]
            ));
        }
        if k[1][0] != 0.0 || k[2][0] != 0.0 || k[2][1] != 0.0 || k[2][2] != 1.0 {
            return bad(format!(
                "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k:?}"
            ));
        }
        Ok(Self { k })
    }

    /// Reads `{"fx":..,"fy":..,"cx":..,"cy":..}` or `{"K": [[..],[..],[..]]}`.
    pub fn from_json(text: &str) -> Result<Self> {
        let parsed: IntrinsicsJson = serde_json::from_str(text).map_err(|e| {
            DataError::Intrinsics(format!(
                "expected {{\"fx\",\"fy\",\"cx\",\"cy\"}} or {{\"K\": 3x3}}: {e}"
            ))
        })?;
        match parsed {
            IntrinsicsJson::Matrix { k } => Self::from_k(k),
            IntrinsicsJson::Focal {
                fx,
                fy,
                cx,
                cy,
                skew,
            } => Self::from_k([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
        }
    }

    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DataError::Read {
            path: path.into(),
            reason: e.to_string(),
        })?;
        Self::from_json(&text).map_err(|e| DataError::Read {
            path: path.into(),
            reason: e.to_string(),
        })
    }

    /// `(u, v) = ((Kp)_0 / (Kp)_2, (Kp)_1 / (Kp)_2)`; `None` when `p.z` is not > `min_z`.
    pub fn project(&self, p: [f64; 3], min_z: f64) -> Option<[f64; 2]> {
        let k = &self.k;
        let x = k[0][0] * p[0] + k[0][1] * p[1] + k[0][2] * p[2];
        let y = k[1][1] * p[1] + k[1][2] * p[2];
        let z = p[2];
        if z.is_nan() || z <= min_z || !x.is_finite() || !y.is_finite() {
            return None;
        }
        Some([x / z, y / z])
    }

    /// `p = d * K^-1 (u, v, 1)`: `(u, v, 1) * d` in f32, then the triangular solve in f64 as
    /// LAPACK does it for this K (the reference's `np.linalg.solve`).
    pub fn back_project(&self, u: f64, v: f64, depth: f32) -> [f64; 3] {
        self.solve([
            (u as f32 * depth) as f64,
            (v as f32 * depth) as f64,
            depth as f64,
        ])
    }

    /// [`back_project`](Self::back_project) of an f64 depth, with the products in f64 (the
    /// reference's float64 depth maps).
    pub fn back_project_f64(&self, u: f64, v: f64, depth: f64) -> [f64; 3] {
        self.solve([u * depth, v * depth, depth])
    }

    /// `K^-1 b` by the triangular solve.
    fn solve(&self, b: [f64; 3]) -> [f64; 3] {
        let k = &self.k;
        let z = b[2] / k[2][2];
        let y = (b[1] - z * k[1][2]) / k[1][1];
        let x = (b[0] - z * k[0][2] - y * k[0][1]) / k[0][0];
        [x, y, z]
    }
}

/// The parallel gripper's dimensions in the grasp frame (§1.2; Franka hand by default).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperGeometry {
    /// Half the finger span along x (open fingers at ±this).
    pub half_span: f64,
    /// Half the finger thickness along y.
    pub half_thickness: f64,
    /// Distance along z of the palm plane (finger bases).
    pub palm_depth: f64,
    /// Distance along z of the fingertips.
    pub finger_tip_depth: f64,
}

impl Default for GripperGeometry {
    /// The Franka hand: box x ±0.041, y ±0.005, z 0.066..0.112.
    fn default() -> Self {
        Self {
            half_span: 0.041,
            half_thickness: 0.005,
            palm_depth: 0.066,
            finger_tip_depth: 0.112,
        }
    }
}

impl GripperGeometry {
    /// Reads a JSON file with the four fields (metres).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let err = |reason: String| DataError::Read {
            path: path.into(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let g: Self = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        g.check().map_err(err)?;
        Ok(g)
    }

    pub fn check(&self) -> std::result::Result<(), String> {
        let ok = [
            self.half_span,
            self.half_thickness,
            self.palm_depth,
            self.finger_tip_depth,
        ]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0)
            && self.finger_tip_depth > self.palm_depth;
        if ok {
            Ok(())
        } else {
            Err(format!("invalid gripper geometry {self:?}: non-negative sizes, finger_tip_depth > palm_depth"))
        }
    }

    /// The matching box in the grasp frame: (min, max) corners.
    pub fn volume(&self) -> ([f64; 3], [f64; 3]) {
        (
            [-self.half_span, -self.half_thickness, self.palm_depth],
            [self.half_span, self.half_thickness, self.finger_tip_depth],
        )
    }

    /// Centre of the matching box on the approach axis.
    pub fn volume_center_depth(&self) -> f64 {
        (self.palm_depth + self.finger_tip_depth) / 2.0
    }

    /// Radius of the sphere around the box centre that contains the box.
    pub fn volume_radius(&self) -> f64 {
        let hz = (self.finger_tip_depth - self.palm_depth) / 2.0;
        (self.half_span * self.half_span + self.half_thickness * self.half_thickness + hz * hz)
            .sqrt()
    }

    /// The "U" drawn for a grasp: fingertip, finger base, other finger base, other fingertip.
    pub fn draw_points(&self) -> [[f64; 3]; 4] {
        let (s, p, t) = (self.half_span, self.palm_depth, self.finger_tip_depth);
        [[s, 0.0, t], [s, 0.0, p], [-s, 0.0, p], [-s, 0.0, t]]
    }
}

/// Distance from the ACRONYM hand origin to Franka's TCP along the approach (metres).
pub const TCP_DEPTH: f64 = 0.1034;

/// `G_tcp = G * Tz(0.1034)`.
pub fn tcp_from_acronym<F>(g: &Transform<F, Grasp>) -> Transform<F, Tcp> {
    let tz: Transform<Grasp, Tcp> = Transform::from_parts(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [0.0, 0.0, TCP_DEPTH],
    );
    g.compose(&tz)
}

/// `G_hand = G * Rz(+pi/2)` (cgn-pytorch's `grasp_to_gripper`; the flange `panda_link8` is a
/// further `Rz(+pi/4)`).
pub fn franka_hand_from_acronym<F>(g: &Transform<F, Grasp>) -> Transform<F, FrankaHand> {
    let rz: Transform<Grasp, FrankaHand> = Transform::from_parts(
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        [0.0, 0.0, 0.0],
    );
    g.compose(&rz)
}

/// TaskGrasp native frame to ACRONYM: `G_acronym = G_tg * C` (§1.4).
pub fn from_taskgrasp<F>(g_tg: &Transform<F, TaskGraspFrame>) -> Transform<F, Grasp> {
    let c: Transform<TaskGraspFrame, Grasp> = Transform::from_matrix_unchecked([
        [0.0, 0.0, 1.0, -0.09],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]);
    g_tg.compose(&c)
}

/// World-frame grasps (M2T2's default output) into the camera frame: `T_world_cam^-1 * G_world`.
pub fn world_to_camera(world_from_camera: &WorldFromCamera, g: &WorldFromGrasp) -> CameraFromGrasp {
    world_from_camera.inverse().compose(g)
}

/// OpenGL camera pose (y up, z backwards) to the OpenCV convention: `T * diag(1, -1, -1, 1)`.
pub fn opengl_to_opencv(world_from_gl_camera: &[[f64; 4]; 4]) -> WorldFromCamera {
    let mut m = *world_from_gl_camera;
    for row in m.iter_mut() {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    Transform::from_matrix_unchecked(m)
}

/// Reads K x 4 x 4 camera-frame grasps from `.npy` (or a JSON list of 4x4 row-major matrices),
/// checking each is a rigid transform; errors name the file and the index.
pub fn read_grasps(path: impl AsRef<Path>) -> Result<Vec<CameraFromGrasp>> {
    let path = path.as_ref();
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    let mats: Vec<[[f64; 4]; 4]> = if is_json {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::Read {
            path: path.into(),
            reason: e.to_string(),
        })?;
        serde_json::from_str(&text).map_err(|e| DataError::Read {
            path: path.into(),
            reason: format!("expected a list of 4x4 matrices: {e}"),
        })?
    } else {
        return grasps_from_npy(&crate::npy::NpyArray::read(path)?, path);
    };
    rigid_grasps(mats, path)
}

/// K x 4 x 4 grasps from a parsed `.npy` array, checked as by [`read_grasps`].
pub fn grasps_from_npy(a: &crate::npy::NpyArray, path: &Path) -> Result<Vec<CameraFromGrasp>> {
    a.expect_shape(path, "grasps", &[None, Some(4), Some(4)])?;
    let mats = a
        .data
        .chunks_exact(16)
        .map(|m| [0, 1, 2, 3].map(|i| [m[4 * i], m[4 * i + 1], m[4 * i + 2], m[4 * i + 3]]))
        .collect();
    rigid_grasps(mats, path)
}

fn rigid_grasps(mats: Vec<[[f64; 4]; 4]>, path: &Path) -> Result<Vec<CameraFromGrasp>> {
    mats.into_iter()
        .enumerate()
        .map(|(i, m)| {
            CameraFromGrasp::from_matrix(m).map_err(|e| DataError::Npy {
                path: path.into(),
                reason: format!("grasp {i} is not a rigid transform: {e}"),
            })
        })
        .collect()
}
