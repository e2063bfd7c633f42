//! The procedural sample scene kept in the repository (`assets/sample-scene/`): a table with a mug,
//! a knife and a bottle, ray-cast from one RGB-D camera, plus a few hundred candidate grasps on
//! the objects in the ACRONYM/Franka convention (camera frame). Deterministic: the same bytes on
//! every run, so the committed files can be checked against this generator.

use crate::geometry::{Camera, CameraFromGrasp, Intrinsics, Transform, World, WorldFromCamera};
use crate::vec3::{add, cross, dot, scale, sub, unit, V3};
use crate::{DepthImage, RgbImage};

pub const WIDTH: usize = 640;
pub const HEIGHT: usize = 480;

/// One generated scene.
#[derive(Debug, Clone)]
pub struct SampleScene {
    pub rgb: RgbImage,
    /// Z-depth in millimetres (0 = no return).
    pub depth_mm: Vec<u16>,
    pub intrinsics: Intrinsics,
    pub world_from_camera: WorldFromCamera,
    pub grasps: Vec<CameraFromGrasp>,
    /// Which object each grasp is on ("mug", "mug-handle", "knife", "bottle").
    pub grasp_objects: Vec<&'static str>,
}

impl SampleScene {
    pub fn depth(&self) -> DepthImage {
        DepthImage {
            width: WIDTH,
            height: HEIGHT,
            data: self.depth_mm.iter().map(|&d| d as f32 * 0.001).collect(),
        }
    }
}

/// Scene primitives in the world frame (z up, table top at z = 0).
enum Shape {
    /// Vertical capped cylinder: centre (x, y), z range, radius.
    Cylinder {
        c: [f64; 2],
        z0: f64,
        z1: f64,
        r: f64,
    },
    /// Axis-aligned box.
    Box { lo: V3, hi: V3 },
}

struct Object {
    shape: Shape,
    colour: [f64; 3],
}

fn objects() -> Vec<Object> {
    vec![
        // Mug: body, handle on +x.
        Object {
            shape: Shape::Cylinder {
                c: [-0.12, 0.05],
                z0: 0.0,
                z1: 0.095,
                r: 0.038,
            },
            colour: [0.85, 0.85, 0.8],
        },
        Object {
            shape: Shape::Box {
                lo: [-0.084, 0.045, 0.02],
                hi: [-0.058, 0.055, 0.08],
            },
            colour: [0.8, 0.8, 0.75],
        },
        // Knife: blade and handle lying on the table.
        Object {
            shape: Shape::Box {
                lo: [0.0, -0.09, 0.0],
                hi: [0.11, -0.075, 0.004],
            },
            colour: [0.75, 0.78, 0.82],
        },
        Object {
            shape: Shape::Box {
                lo: [0.11, -0.093, 0.0],
                hi: [0.21, -0.072, 0.018],
            },
            colour: [0.2, 0.12, 0.08],
        },
        // Bottle: body, neck, cap.
        Object {
            shape: Shape::Cylinder {
                c: [0.14, 0.11],
                z0: 0.0,
                z1: 0.17,
                r: 0.035,
            },
            colour: [0.15, 0.5, 0.25],
        },
        Object {
            shape: Shape::Cylinder {
                c: [0.14, 0.11],
                z0: 0.17,
                z1: 0.225,
                r: 0.014,
            },
            colour: [0.15, 0.5, 0.25],
        },
        Object {
            shape: Shape::Cylinder {
                c: [0.14, 0.11],
                z0: 0.225,
                z1: 0.24,
                r: 0.016,
            },
            colour: [0.8, 0.1, 0.1],
        },
    ]
}

/// Nearest hit (distance along the ray, normal) of a ray with a shape.
fn intersect(shape: &Shape, o: V3, d: V3) -> Option<(f64, V3)> {
    match *shape {
        Shape::Box { lo, hi } => {
            let (mut t0, mut t1, mut n) = (f64::NEG_INFINITY, f64::INFINITY, [0.0; 3]);
            for a in 0..3 {
                if d[a].abs() < 1e-12 {
                    if o[a] < lo[a] || o[a] > hi[a] {
                        return None;
                    }
                    continue;
                }
                let (mut ta, mut tb) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
                let mut sign = -1.0;
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                    sign = 1.0;
                }
                if ta > t0 {
                    t0 = ta;
                    n = [0.0; 3];
                    n[a] = sign;
                }
                t1 = t1.min(tb);
            }
            (t0 <= t1 && t0 > 0.0).then_some((t0, n))
        }
        Shape::Cylinder { c, z0, z1, r } => {
            let mut best: Option<(f64, V3)> = None;
            let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
            let a = d[0] * d[0] + d[1] * d[1];
            let b = 2.0 * (ox * d[0] + oy * d[1]);
            let cc = ox * ox + oy * oy - r * r;
            let disc = b * b - 4.0 * a * cc;
            if a > 1e-12 && disc >= 0.0 {
                let t = (-b - disc.sqrt()) / (2.0 * a);
                let z = o[2] + t * d[2];
                if t > 0.0 && z >= z0 && z <= z1 {
                    best = Some((t, unit([ox + t * d[0], oy + t * d[1], 0.0])));
                }
            }
            if d[2].abs() > 1e-12 {
                for (zc, nz) in [(z1, 1.0), (z0, -1.0)] {
                    let t = (zc - o[2]) / d[2];
                    let (x, y) = (ox + t * d[0], oy + t * d[1]);
                    if t > 0.0 && x * x + y * y <= r * r && best.is_none_or(|(bt, _)| t < bt) {
                        best = Some((t, [0.0, 0.0, nz]));
                    }
                }
            }
            best
        }
    }
}

/// The camera: OpenCV axes, looking at the objects from the front and above.
pub fn camera() -> (Intrinsics, WorldFromCamera) {
    let k = Intrinsics {
        k: [[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]],
    };
    let eye = [0.0, -0.55, 0.45];
    let target = [0.0, 0.02, 0.06];
    let z = unit(sub(target, eye));
    let x = unit(cross(z, [0.0, 0.0, 1.0]));
    let y = cross(z, x);
    let pose = Transform::<World, Camera>::from_parts(
        [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]],
        eye,
    );
    (k, pose)
}

/// Deterministic xorshift in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A world-frame grasp from its approach (z) and closing (x) axes and the point the finger
/// volume centre (0.089 along z) should sit at.
fn grasp_at(centre: V3, approach: V3, closing: V3) -> Transform<World, crate::geometry::Grasp> {
    let z = unit(approach);
    let x = unit(sub(closing, scale(z, dot(closing, z))));
    let y = cross(z, x);
    let t = sub(centre, scale(z, 0.089));
    Transform::from_parts(
        [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]],
        t,
    )
}

fn candidate_grasps(
    rng: &mut Rng,
) -> Vec<(Transform<World, crate::geometry::Grasp>, &'static str)> {
    let mut out = Vec::new();
    let tau = std::f64::consts::TAU;
    // Mug body: side grasps across the body from the front half, and rim grasps from above.
    for _ in 0..80 {
        let a = 1.5 * std::f64::consts::PI + 0.8 * std::f64::consts::PI * (rng.next() - 0.5); // the camera side (-y)
        let h = 0.02 + 0.06 * rng.next();
        let dir = [a.cos(), a.sin(), 0.0];
        let centre = [-0.12, 0.05, h];
        out.push((
            grasp_at(centre, scale(dir, -1.0), cross(dir, [0.0, 0.0, 1.0])),
            "mug",
        ));
    }
    for _ in 0..30 {
        let a = tau * rng.next();
        let rim = [
            -0.12 + 0.038 * a.cos(),
            0.05 + 0.038 * a.sin(),
            0.095 - 0.02,
        ];
        out.push((
            grasp_at(rim, [0.0, 0.0, -1.0], [a.cos(), a.sin(), 0.0]),
            "mug",
        ));
    }
    // Mug handle: pinch its sides, approaching from outside or from above.
    for _ in 0..40 {
        let h = 0.03 + 0.04 * rng.next();
        let centre = [-0.071, 0.05, h];
        if rng.next() < 0.5 {
            out.push((
                grasp_at(centre, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
                "mug-handle",
            ));
        } else {
            out.push((
                grasp_at(
                    [-0.071, 0.05, 0.08 - 0.01 * rng.next()],
                    [0.0, 0.0, -1.0],
                    [0.0, 1.0, 0.0],
                ),
                "mug-handle",
            ));
        }
    }
    // Knife: top-down across the handle and the blade.
    for _ in 0..60 {
        let u = rng.next();
        let (x, zt, obj) = if u < 0.6 {
            (0.115 + 0.09 * rng.next(), 0.018, "knife")
        } else {
            (0.01 + 0.09 * rng.next(), 0.004, "knife")
        };
        let tilt = 0.3 * (rng.next() - 0.5);
        out.push((
            grasp_at([x, -0.0825, zt - 0.01], [tilt, 0.0, -1.0], [0.0, 1.0, 0.0]),
            obj,
        ));
    }
    // Bottle: side grasps on body and neck, and the cap from above.
    for _ in 0..80 {
        let a = 1.5 * std::f64::consts::PI + 0.8 * std::f64::consts::PI * (rng.next() - 0.5);
        let neck = rng.next() < 0.3;
        let h = if neck {
            0.175 + 0.045 * rng.next()
        } else {
            0.03 + 0.12 * rng.next()
        };
        let dir = [a.cos(), a.sin(), 0.0];
        out.push((
            grasp_at(
                [0.14, 0.11, h],
                scale(dir, -1.0),
                cross(dir, [0.0, 0.0, 1.0]),
            ),
            "bottle",
        ));
    }
    for _ in 0..10 {
        let a = tau * rng.next();
        out.push((
            grasp_at(
                [0.14, 0.11, 0.23],
                [0.0, 0.0, -1.0],
                [a.cos(), a.sin(), 0.0],
            ),
            "bottle",
        ));
    }
    out
}

/// Renders the scene and its candidates.
pub fn generate() -> SampleScene {
    let (k, pose) = camera();
    let objs = objects();
    let r = pose.rotation();
    let eye = pose.translation();
    let light = unit([0.3, -0.5, 1.0]);
    let mut rgb = vec![0u8; WIDTH * HEIGHT * 3];
    let mut depth = vec![0u16; WIDTH * HEIGHT];
    let cam_z = pose.axis(2);
    for v in 0..HEIGHT {
        for u in 0..WIDTH {
            let dc = [
                (u as f64 - k.k[0][2]) / k.k[0][0],
                (v as f64 - k.k[1][2]) / k.k[1][1],
                1.0,
            ];
            let d = unit([0, 1, 2].map(|i| r[i][0] * dc[0] + r[i][1] * dc[1] + r[i][2] * dc[2]));
            let mut hit: Option<(f64, V3, [f64; 3])> = None;
            for o in &objs {
                if let Some((t, n)) = intersect(&o.shape, eye, d) {
                    if hit.is_none_or(|(bt, _, _)| t < bt) {
                        hit = Some((t, n, o.colour));
                    }
                }
            }
            // The table: z = 0 within |x| < 0.5, -0.3 < y < 0.4, wood-coloured with a faint grid.
            if d[2] < 0.0 {
                let t = -eye[2] / d[2];
                let p = add(eye, scale(d, t));
                if p[0].abs() < 0.5
                    && p[1] > -0.3
                    && p[1] < 0.4
                    && hit.is_none_or(|(bt, _, _)| t < bt)
                {
                    let grid = ((p[0] * 20.0).floor() as i64 + (p[1] * 20.0).floor() as i64)
                        .rem_euclid(2) as f64;
                    hit = Some((
                        t,
                        [0.0, 0.0, 1.0],
                        [0.55 + 0.04 * grid, 0.4 + 0.03 * grid, 0.25],
                    ));
                }
            }
            let i = v * WIDTH + u;
            let colour = match hit {
                Some((t, n, c)) => {
                    let z = t * dot(d, cam_z);
                    depth[i] = (z * 1000.0).round().clamp(0.0, 65535.0) as u16;
                    let shade = 0.35 + 0.65 * dot(n, light).max(0.0);
                    c.map(|ch| ch * shade)
                }
                None => [0.92, 0.93, 0.95],
            };
            for c in 0..3 {
                rgb[3 * i + c] = (colour[c] * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    let mut rng = Rng(0x5eed_1234_abcd_0001);
    let camera_from_world = pose.inverse();
    let (grasps, grasp_objects): (Vec<_>, Vec<_>) = candidate_grasps(&mut rng)
        .into_iter()
        .map(|(g, o)| (camera_from_world.compose(&g), o))
        .unzip();
    SampleScene {
        rgb: RgbImage {
            width: WIDTH,
            height: HEIGHT,
            data: rgb,
        },
        depth_mm: depth,
        intrinsics: k,
        world_from_camera: pose,
        grasps,
        grasp_objects,
    }
}

/// The scene's files: `rgb.png`, `depth.png` (16-bit millimetres), `intrinsics.json`,
/// `grasps.npy` ([K, 4, 4] camera frame), `camera_pose.json` (world-from-camera).
pub fn files(scene: &SampleScene) -> crate::Result<Vec<(&'static str, Vec<u8>)>> {
    let mut depth_png = std::io::Cursor::new(Vec::new());
    let bytes: Vec<u8> = scene
        .depth_mm
        .iter()
        .flat_map(|d| d.to_ne_bytes())
        .collect();
    ::image::write_buffer_with_format(
        &mut depth_png,
        &bytes,
        WIDTH as u32,
        HEIGHT as u32,
        ::image::ExtendedColorType::L16,
        ::image::ImageFormat::Png,
    )
    .map_err(|e| crate::DataError::Image {
        path: "depth.png".into(),
        reason: e.to_string(),
    })?;
    let k = scene.intrinsics.k;
    let intr = serde_json::json!({"fx": k[0][0], "fy": k[1][1], "cx": k[0][2], "cy": k[1][2]});
    let flat: Vec<f64> = scene
        .grasps
        .iter()
        .flat_map(|g| g.m.iter().flatten().copied().collect::<Vec<_>>())
        .collect();
    let grasps = crate::npy::encode_f64("grasps.npy".as_ref(), &[scene.grasps.len(), 4, 4], &flat)?;
    Ok(vec![
        ("rgb.png", scene.rgb.encode_png()?),
        ("depth.png", depth_png.into_inner()),
        (
            "intrinsics.json",
            format!(
                "{}\n",
                serde_json::to_string_pretty(&intr).unwrap_or_default()
            )
            .into_bytes(),
        ),
        ("grasps.npy", grasps),
        (
            "camera_pose.json",
            format!(
                "{}\n",
                serde_json::to_string_pretty(&scene.world_from_camera.m).unwrap_or_default()
            )
            .into_bytes(),
        ),
    ])
}

/// The committed sample scene's files (`assets/sample-scene`, written by [`files`]), built into
/// the library so that `demo` and the service run on a fresh install without the repository.
#[derive(Debug, Clone, Copy)]
pub struct SampleSceneFiles {
    pub rgb_png: &'static [u8],
    /// 16-bit PNG, millimetres.
    pub depth_png: &'static [u8],
    pub intrinsics_json: &'static [u8],
    /// The candidate grasps, [K, 4, 4] f64, camera frame.
    pub grasps_npy: &'static [u8],
    /// World-from-camera, 4x4 rows.
    pub camera_pose_json: &'static [u8],
}

/// The built-in sample scene.
pub const SAMPLE_SCENE: SampleSceneFiles = SampleSceneFiles {
    rgb_png: include_bytes!("../../assets/sample-scene/rgb.png"),
    depth_png: include_bytes!("../../assets/sample-scene/depth.png"),
    intrinsics_json: include_bytes!("../../assets/sample-scene/intrinsics.json"),
    grasps_npy: include_bytes!("../../assets/sample-scene/grasps.npy"),
    camera_pose_json: include_bytes!("../../assets/sample-scene/camera_pose.json"),
};

/// The built-in sample scene decoded.
#[derive(Debug, Clone)]
pub struct SampleFrame {
    pub rgb: RgbImage,
    pub depth: DepthImage,
    pub intrinsics: Intrinsics,
    pub grasps: Vec<CameraFromGrasp>,
    pub world_from_camera: WorldFromCamera,
}

impl SampleSceneFiles {
    /// The files decoded (errors name the file; the built-in ones always decode).
    pub fn decode(&self) -> crate::Result<SampleFrame> {
        use crate::DataError;
        let bad = |name: &str, e: &dyn std::fmt::Display| DataError::Read {
            path: std::path::PathBuf::from(format!("sample-scene/{name}")),
            reason: e.to_string(),
        };
        let rgb = RgbImage::decode(self.rgb_png)?;
        let depth = DepthImage::decode_png(self.depth_png, 0.001)?;
        let text =
            std::str::from_utf8(self.intrinsics_json).map_err(|e| bad("intrinsics.json", &e))?;
        let intrinsics = Intrinsics::from_json(text)?;
        let name = std::path::Path::new("sample-scene/grasps.npy");
        let grasps = crate::geometry::grasps_from_npy(
            &crate::npy::NpyArray::from_bytes(self.grasps_npy, name)?,
            name,
        )?;
        let m: [[f64; 4]; 4] = serde_json::from_slice(self.camera_pose_json)
            .map_err(|e| bad("camera_pose.json", &e))?;
        // As written by `files` (rounded by JSON, so not re-checked for rigidity).
        let world_from_camera = WorldFromCamera::from_matrix_unchecked(m);
        Ok(SampleFrame {
            rgb,
            depth,
            intrinsics,
            grasps,
            world_from_camera,
        })
    }
}
