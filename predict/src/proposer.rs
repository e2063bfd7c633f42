//! Grasp proposers: where the 6-DoF candidates GraspMolmo chooses from come from. The built-in
//! [`ContactGraspNetProposer`] runs the network on the scene cloud; [`FileProposer`] reads
//! candidates another proposer (M2T2, ...) wrote, converting their frame and convention
//! (`docs/design/graspmolmo-pipeline.md` §1.4). Both return camera-frame ACRONYM grasps (§1.1).

use std::path::{Path, PathBuf};

use graspmolmo_core::geometry::{from_taskgrasp, world_to_camera, Camera, TaskGraspFrame, World};
use graspmolmo_core::hand::HandCollisionModel;
use graspmolmo_core::{CameraFromGrasp, PointCloud, Transform, WorldFromCamera};
use graspmolmo_model::{CgnConfig, ContactGraspNet, FpsSampling};

use crate::matcher::{CloudIndex, MIN_Z};

/// Why proposing failed; messages name the input at fault.
#[derive(Debug, thiserror::Error)]
pub enum ProposeError {
    #[error("none of the {total} cloud points is usable (all non-finite or at z <= 0)")]
    NoValidPoints { total: usize },
    #[error("the cloud has {found} usable points; Contact-GraspNet samples {needed} and needs at least that many")]
    TooFewPoints { found: usize, needed: usize },
    #[error("the object mask has {mask} entries but the cloud has {cloud} points")]
    MaskSize { mask: usize, cloud: usize },
    #[error("no camera pose given and no table plane found in the cloud ({0}); pass the camera pose (world-from-camera, z up)")]
    NoWorldFrame(String),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(transparent)]
    Model(#[from] graspmolmo_model::ModelError),
}

/// One proposed grasp.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Proposal {
    /// Camera-frame pose, ACRONYM/Franka convention (JSON: 4x4 row-major).
    #[serde(serialize_with = "pose_matrix")]
    pub pose: CameraFromGrasp,
    pub confidence: f32,
    /// Predicted opening (metres); 0 when the source gives none.
    pub width: f32,
    /// Network slot (FPS point) or row of the file it came from.
    pub source_index: usize,
}

fn pose_matrix<S: serde::Serializer>(p: &CameraFromGrasp, s: S) -> Result<S::Ok, S::Error> {
    serde::Serialize::serialize(&p.m, s)
}

/// What a proposer sees: the camera-frame cloud and what is known about the scene.
#[derive(Debug, Clone, Copy)]
pub struct ProposerScene<'a> {
    pub cloud: &'a PointCloud,
    /// World-from-camera pose with the world's z up (the table horizontal). Contact-GraspNet
    /// needs it; without it the table plane is estimated from the cloud.
    pub world_from_camera: Option<&'a WorldFromCamera>,
    /// Per cloud point: true on the object to grasp (confidences elsewhere become 0).
    pub mask: Option<&'a [bool]>,
}

/// A source of candidate grasps.
pub trait GraspProposer {
    /// A short name for logs and reports.
    fn name(&self) -> &str;
    /// Candidates for the scene, best first.
    fn propose(&self, scene: &ProposerScene<'_>) -> Result<Vec<Proposal>, ProposeError>;
}

/// Settings of the built-in proposer; the defaults are those of `cgn_pytorch.inference`.
#[derive(Debug, Clone, PartialEq)]
pub struct ProposeOptions {
    /// Keep grasps with confidence above this.
    pub threshold: f32,
    /// Keep at most this many (the most confident); `None` keeps all.
    pub top_k: Option<usize>,
    /// Seed of the downsampling and of random FPS starts; `None`: FPS starts at index 0 and
    /// clouds above `max_points` are downsampled with seed 0.
    pub seed: Option<u64>,
    /// Clouds with more points are randomly downsampled to this many (the package's 20,000).
    pub max_points: usize,
    /// Drop grasps whose hand (fingers open to `collision_opening`) contains scene points.
    pub collision_filter: bool,
    pub collision_opening: f64,
    pub collision_clearance: f64,
}

impl Default for ProposeOptions {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            top_k: None,
            seed: None,
            max_points: 20_000,
            collision_filter: false,
            collision_opening: 0.08,
            collision_clearance: 0.0,
        }
    }
}

/// Contact-GraspNet (cgn-pytorch 0.4.3 weights) as a proposer.
#[derive(Debug)]
pub struct ContactGraspNetProposer {
    pub net: ContactGraspNet,
    pub options: ProposeOptions,
}

/// What one run of the network produced, before thresholds, for reports and benchmarks.
#[derive(Debug, Clone)]
pub struct ProposalRun {
    pub proposals: Vec<Proposal>,
    /// The world frame the network saw (given or estimated).
    pub world_from_camera: WorldFromCamera,
    /// Points fed to the network (after dropping invalid ones and downsampling).
    pub points_used: usize,
    /// Confident grasps removed by the collision filter.
    pub collisions_removed: usize,
}

impl ContactGraspNetProposer {
    /// Loads the checkpoint (see `graspmolmo_weights::proposer`) on `device`.
    pub fn load(
        checkpoint: &Path,
        device: &candle_core::Device,
        options: ProposeOptions,
    ) -> Result<Self, ProposeError> {
        Ok(Self {
            net: ContactGraspNet::from_pth(checkpoint, device)?,
            options,
        })
    }

    /// The whole run: valid points, downsampling, world frame, network, selection, camera frame,
    /// collision filter, top-k.
    pub fn run(&self, scene: &ProposerScene<'_>) -> Result<ProposalRun, ProposeError> {
        let started = std::time::Instant::now();
        let opts = &self.options;
        let cloud = scene.cloud;
        if let Some(m) = scene.mask {
            if m.len() != cloud.len() {
                return Err(ProposeError::MaskSize {
                    mask: m.len(),
                    cloud: cloud.len(),
                });
            }
        }
        let mut rows: Vec<usize> = (0..cloud.len())
            .filter(|&i| {
                let p = cloud.points[i];
                p.iter().all(|v| v.is_finite()) && p[2] > MIN_Z
            })
            .collect();
        if rows.is_empty() {
            return Err(ProposeError::NoValidPoints { total: cloud.len() });
        }
        let needed = CgnConfig::default().min_points();
        if rows.len() < needed {
            return Err(ProposeError::TooFewPoints {
                found: rows.len(),
                needed,
            });
        }
        let seed = opts.seed.unwrap_or(0);
        if rows.len() > opts.max_points {
            // The package: random.sample(range(N - 1), 20000), random order, last point never kept.
            use rand::SeedableRng;
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let picked = rand::seq::index::sample(&mut rng, rows.len() - 1, opts.max_points);
            rows = picked.into_iter().map(|i| rows[i]).collect();
        }
        let world_from_camera = match scene.world_from_camera {
            Some(t) => *t,
            None => estimate_table_frame(cloud, &rows, seed)?,
        };
        let world: Vec<[f64; 3]> = rows
            .iter()
            .map(|&i| world_from_camera.apply(cloud.points[i]))
            .collect();
        let n = world.len() as f64;
        let mean = [0, 1, 2].map(|a| world.iter().map(|p| p[a]).sum::<f64>() / n);
        let input: Vec<[f32; 3]> = world
            .iter()
            .map(|p| [0, 1, 2].map(|a| (p[a] - mean[a]) as f32))
            .collect();
        let sampling = match opts.seed {
            Some(s) => FpsSampling::seeded(s, input.len(), self.net.config()),
            None => FpsSampling::Starts([0, 0, 0]),
        };
        let out = self.net.forward(&input, &sampling)?;
        let slot_mask: Option<Vec<bool>> = scene
            .mask
            .map(|m| out.fps[0].iter().map(|&j| m[rows[j as usize]]).collect());
        let mut slots: Vec<usize> = (0..out.confidence.len())
            .filter(|&s| {
                let c = out.confidence[s] * slot_mask.as_ref().map_or(1.0, |m| m[s] as u8 as f32);
                c > opts.threshold
            })
            .collect();
        slots.sort_by(|&a, &b| {
            out.confidence[b]
                .total_cmp(&out.confidence[a])
                .then(a.cmp(&b))
        });
        let mut proposals: Vec<Proposal> = slots
            .iter()
            .map(|&s| {
                let g = out.grasps[s];
                let mut m = [[0.0f64; 4]; 4];
                for (i, row) in m.iter_mut().enumerate() {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v = g[i][j] as f64;
                    }
                }
                for (i, c) in mean.iter().enumerate() {
                    m[i][3] += c;
                }
                let world_g: Transform<World, graspmolmo_core::geometry::Grasp> =
                    Transform::from_matrix_unchecked(m);
                Proposal {
                    pose: world_to_camera(&world_from_camera, &world_g),
                    confidence: out.confidence[s],
                    width: out.width[s],
                    source_index: s,
                }
            })
            .collect();
        let before = proposals.len();
        if opts.collision_filter && !proposals.is_empty() {
            let hand = HandCollisionModel::franka(opts.collision_opening, opts.collision_clearance);
            let index = CloudIndex::build(cloud)
                .map_err(|_| ProposeError::NoValidPoints { total: cloud.len() })?;
            proposals.retain(|p| !collides(&hand, &index, &p.pose));
        }
        let collisions_removed = before - proposals.len();
        if let Some(k) = opts.top_k {
            proposals.truncate(k);
        }
        tracing::info!(
            "proposed {} grasps from {} points in {:.2} s ({} removed by the collision filter)",
            proposals.len(),
            input.len(),
            started.elapsed().as_secs_f64(),
            collisions_removed
        );
        Ok(ProposalRun {
            proposals,
            world_from_camera,
            points_used: input.len(),
            collisions_removed,
        })
    }
}

impl GraspProposer for ContactGraspNetProposer {
    fn name(&self) -> &str {
        "contact-graspnet (cgn-pytorch 0.4.3)"
    }

    fn propose(&self, scene: &ProposerScene<'_>) -> Result<Vec<Proposal>, ProposeError> {
        Ok(self.run(scene)?.proposals)
    }
}

/// True when any indexed scene point lies inside the hand at `pose`.
fn collides(hand: &HandCollisionModel, index: &CloudIndex, pose: &CameraFromGrasp) -> bool {
    let r = hand.bounding_radius();
    let t = pose.translation();
    let inv = pose.inverse();
    let mut hit = false;
    index.visit_cells(t.map(|v| v - r), t.map(|v| v + r), |p, _| {
        if !hit && hand.contains(inv.apply(*p)) {
            hit = true;
        }
    });
    hit
}

/// A z-up world frame from the dominant plane of the cloud (RANSAC, 1 cm inliers): z is the
/// plane normal facing the camera, x the camera's x projected on the plane, the origin the
/// camera's foot on the plane. Tabletop scenes only; prefer a calibrated camera pose.
pub fn estimate_table_frame(
    cloud: &PointCloud,
    rows: &[usize],
    seed: u64,
) -> Result<WorldFromCamera, ProposeError> {
    use rand::{Rng, SeedableRng};
    let pts: Vec<[f64; 3]> = rows.iter().map(|&i| cloud.points[i]).collect();
    if pts.len() < 3 {
        return Err(ProposeError::NoWorldFrame(format!("{} points", pts.len())));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x7AB1E);
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    // Score on a fixed subsample for speed.
    let step = (pts.len() / 5000).max(1);
    let probe: Vec<[f64; 3]> = pts.iter().step_by(step).copied().collect();
    let mut best: Option<(usize, [f64; 3], f64)> = None;
    for _ in 0..300 {
        let a = pts[rng.random_range(0..pts.len())];
        let b = pts[rng.random_range(0..pts.len())];
        let c = pts[rng.random_range(0..pts.len())];
        let n = cross(sub(b, a), sub(c, a));
        let len = dot(n, n).sqrt();
        if len < 1e-9 {
            continue;
        }
        let n = n.map(|v| v / len);
        let d = dot(n, a);
        let inliers = probe
            .iter()
            .filter(|p| (dot(n, **p) - d).abs() < 0.01)
            .count();
        if best.is_none_or(|(k, _, _)| inliers > k) {
            best = Some((inliers, n, d));
        }
    }
    let Some((inliers, mut n, mut d)) = best else {
        return Err(ProposeError::NoWorldFrame(
            "all sampled point triples are collinear".into(),
        ));
    };
    if inliers < probe.len() / 10 {
        return Err(ProposeError::NoWorldFrame(format!(
            "the best plane holds only {inliers} of {} points",
            probe.len()
        )));
    }
    // Face the camera (the camera origin is above the table): n . (0 - p) > 0 <=> d < 0.
    if d > 0.0 {
        n = n.map(|v| -v);
        d = -d;
    }
    let xc = [1.0, 0.0, 0.0];
    let mut x = sub(xc, n.map(|v| v * dot(xc, n)));
    let lx = dot(x, x).sqrt();
    if lx < 1e-6 {
        x = sub([0.0, 1.0, 0.0], n.map(|v| v * n[1]));
    }
    let lx = dot(x, x).sqrt();
    let x = x.map(|v| v / lx);
    let y = cross(n, x);
    // Camera origin's foot on the plane: -d n... the plane is n.p = d, so the foot of 0 is d n.
    let origin = n.map(|v| v * d);
    // p_world = R (p_cam - origin), rows of R = world axes in camera coordinates.
    let r = [x, y, n];
    let t = [0, 1, 2].map(|i| -dot(r[i], origin));
    Ok(Transform::<World, Camera>::from_parts(r, t))
}

/// The convention of grasps in a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GraspConvention {
    /// ACRONYM / Franka hand (§1.1): Contact-GraspNet, M2T2, PRISM.
    #[default]
    Acronym,
    /// TaskGrasp's native frame (x approach, origin 0.09 m along it).
    TaskGrasp,
}

/// Candidates read from a `.npy` ([K, 4, 4]) or JSON file another proposer wrote, optionally
/// with confidences ([K] `.npy`), in the camera or the world frame.
pub struct FileProposer {
    pub grasps: PathBuf,
    pub confidences: Option<PathBuf>,
    /// Set when the file holds world-frame grasps (M2T2's default `world_coord: True`).
    pub world_from_camera: Option<WorldFromCamera>,
    pub convention: GraspConvention,
}

impl FileProposer {
    /// Grasps as read from a file ("camera from <file frame>") relabelled per the declared frame
    /// (world-frame grasps need `world_from_camera`) and gripper convention.
    pub fn convert(
        raw: &[CameraFromGrasp],
        world_from_camera: Option<&WorldFromCamera>,
        convention: GraspConvention,
    ) -> Vec<CameraFromGrasp> {
        raw.iter()
            .map(|g| {
                let g = match convention {
                    GraspConvention::Acronym => *g,
                    GraspConvention::TaskGrasp => {
                        from_taskgrasp(&g.relabel::<Camera, TaskGraspFrame>())
                    }
                };
                match world_from_camera {
                    Some(wc) => {
                        world_to_camera(wc, &g.relabel::<World, graspmolmo_core::geometry::Grasp>())
                    }
                    None => g,
                }
            })
            .collect()
    }
}

impl GraspProposer for FileProposer {
    fn name(&self) -> &str {
        "file"
    }

    fn propose(&self, _scene: &ProposerScene<'_>) -> Result<Vec<Proposal>, ProposeError> {
        let file_err = |path: &Path, e: graspmolmo_core::DataError| ProposeError::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let raw = graspmolmo_core::geometry::read_grasps(&self.grasps)
            .map_err(|e| file_err(&self.grasps, e))?;
        let conf: Vec<f32> = match &self.confidences {
            Some(p) => {
                let a = graspmolmo_core::npy::NpyArray::read(p).map_err(|e| file_err(p, e))?;
                if a.data.len() != raw.len() {
                    return Err(ProposeError::File {
                        path: p.clone(),
                        reason: format!("{} confidences for {} grasps", a.data.len(), raw.len()),
                    });
                }
                a.data.iter().map(|&v| v as f32).collect()
            }
            None => vec![1.0; raw.len()],
        };
        let poses = Self::convert(&raw, self.world_from_camera.as_ref(), self.convention);
        let mut out: Vec<Proposal> = poses
            .into_iter()
            .zip(&conf)
            .enumerate()
            .map(|(i, (pose, &c))| Proposal {
                pose,
                confidence: c,
                width: 0.0,
                source_index: i,
            })
            .collect();
        if self.confidences.is_some() {
            out.sort_by(|a, b| {
                b.confidence
                    .total_cmp(&a.confidence)
                    .then(a.source_index.cmp(&b.source_index))
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_frame_is_z_up_towards_the_camera() {
        // A tilted table 1 m in front of the camera.
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let (u, v) = (i as f64 / 60.0 - 0.5, j as f64 / 60.0 - 0.5);
                pts.push([u, 0.2 + 0.5 * v, 1.0 + v]);
            }
        }
        let cloud = PointCloud {
            points: pts,
            pixels: vec![],
        };
        let rows: Vec<usize> = (0..cloud.len()).collect();
        let t = estimate_table_frame(&cloud, &rows, 1).unwrap();
        t.check_rigid().unwrap();
        // Every table point lands at world z = 0, the camera above it.
        for p in cloud.points.iter().step_by(97) {
            assert!(t.apply(*p)[2].abs() < 1e-9);
        }
        assert!(t.translation()[2] > 0.0, "camera above the table");
    }

    #[test]
    fn file_proposer_converts_world_frame_grasps_and_sorts_by_confidence() {
        let dir = tempfile::tempdir().unwrap();
        let grasps = dir.path().join("g.npy");
        let conf = dir.path().join("c.npy");
        let g0: Transform<World, graspmolmo_core::geometry::Grasp> = Transform::from_parts(
            [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            [0.1, 0.2, 0.3],
        );
        let g1: Transform<World, graspmolmo_core::geometry::Grasp> = Transform::from_parts(
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [0.0, 0.0, 0.5],
        );
        let data: Vec<f64> = [g0.m, g1.m]
            .iter()
            .flat_map(|m| m.iter().flatten().copied())
            .collect();
        std::fs::write(
            &grasps,
            graspmolmo_core::npy::encode_f64(&grasps, &[2, 4, 4], &data).unwrap(),
        )
        .unwrap();
        std::fs::write(
            &conf,
            graspmolmo_core::npy::encode_f64(&conf, &[2], &[0.2, 0.9]).unwrap(),
        )
        .unwrap();
        let wc: WorldFromCamera = Transform::from_parts(
            [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            [0.0, 0.0, 1.0],
        );
        let p = FileProposer {
            grasps,
            confidences: Some(conf),
            world_from_camera: Some(wc),
            convention: GraspConvention::Acronym,
        };
        let cloud = PointCloud::default();
        let out = p
            .propose(&ProposerScene {
                cloud: &cloud,
                world_from_camera: None,
                mask: None,
            })
            .unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!(
            (out[0].source_index, out[1].source_index),
            (1, 0),
            "most confident first"
        );
        assert_eq!(out[1].pose, world_to_camera(&wc, &g0));
        // The grasp 0.5 m above the world origin is 0.5 m in front of a camera 1 m up, looking down.
        assert!((out[0].pose.translation()[2] - 0.5).abs() < 1e-12);
    }
}
