//! The grasp matcher (`design/graspmolmo-pipeline.md` §2.4-2.8): each candidate's grasp point is
//! the cloud point inside its finger volume nearest the palm point (else the nearest cloud point),
//! projected to pixels; the candidate nearest the predicted pixel wins, first index on ties.
//! Same answers as the reference's K x N broadcast, with a k-d tree: O(N log N + K log N) time and
//! O(N + K) memory. The box test runs in f64.

use graspmolmo_data::geometry::RigidError;
use graspmolmo_data::{CameraFromGrasp, GripperGeometry, Intrinsics, PointCloud};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Points closer to the camera plane than this never take part (their projection is unstable).
pub const MIN_Z: f64 = 1e-6;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    #[error("the point cloud is empty")]
    EmptyCloud,
    #[error("none of the {total} cloud points is usable (all non-finite or at z <= 0)")]
    NoValidPoints { total: usize },
    #[error("no candidate grasps were given")]
    NoCandidates,
    #[error("candidate grasp {index} is not a rigid transform: {reason}")]
    NonRigidGrasp { index: usize, reason: RigidError },
    #[error("the predicted pixel ({u}, {v}) is not finite")]
    BadPixel { u: f64, v: f64 },
    #[error("no candidate has a grasp point in front of the camera{}", if *.dropped_far > 0 { format!(" ({} dropped by max_fallback_distance)", .dropped_far) } else { String::new() })]
    NoMatchableCandidate { dropped_far: usize },
}

/// Matching settings; the defaults reproduce the reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MatchOptions {
    pub gripper: GripperGeometry,
    /// Drop candidates whose point came from the fallback farther than this (metres) from the
    /// palm point. `None` (the reference) keeps every fallback.
    pub max_fallback_distance: Option<f64>,
}

/// Where a candidate's grasp point came from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PointSource {
    /// The nearest of `count` cloud points inside the finger volume.
    InVolume { count: usize },
    /// The volume was empty: the nearest cloud point, `distance` metres from the palm point.
    Fallback { distance: f64 },
}

/// One candidate's grasp point and how it compares with the predicted pixel.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CandidateMatch {
    pub index: usize,
    /// Camera-frame grasp point (a cloud point).
    pub grasp_point: [f64; 3],
    /// Row of the input cloud it is.
    pub cloud_index: usize,
    pub source: PointSource,
    /// Projection of the grasp point; `None` when it is not in front of the camera.
    pub pixel: Option<[f64; 2]>,
    /// Distance to the predicted pixel; `None` when the candidate cannot win.
    pub pixel_distance: Option<f64>,
    /// True when `max_fallback_distance` excluded it.
    pub dropped_far: bool,
}

/// The chosen candidate and every candidate ranked by pixel distance (unmatchable ones last).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MatchResult {
    pub chosen: usize,
    pub ranking: Vec<CandidateMatch>,
}

/// The usable cloud points in a k-d tree, with their rows in the input cloud. The tree holds f32
/// copies and only proposes candidates (radii inflated by [`TREE_SLACK`]); every decision is
/// made on the f64 points.
pub struct CloudIndex {
    points: Vec<[f64; 3]>,
    rows: Vec<usize>,
    tree: ImmutableKdTree<f32, 3>,
}

/// Metres added to every tree radius to cover f32 rounding of the stored coordinates.
const TREE_SLACK: f64 = 1e-4;

fn to_f32(p: &[f64; 3]) -> [f32; 3] {
    p.map(|v| v as f32)
}

impl std::fmt::Debug for CloudIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CloudIndex({} points)", self.points.len())
    }
}

/// A candidate's grasp point before projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPoint {
    pub point: [f64; 3],
    pub cloud_index: usize,
    pub source: PointSource,
}

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

impl CloudIndex {
    /// Indexes the finite points with z > [`MIN_Z`].
    pub fn build(cloud: &PointCloud) -> Result<Self, MatchError> {
        if cloud.is_empty() {
            return Err(MatchError::EmptyCloud);
        }
        let mut points = Vec::with_capacity(cloud.len());
        let mut rows = Vec::with_capacity(cloud.len());
        for (i, p) in cloud.points.iter().enumerate() {
            if p.iter().all(|v| v.is_finite()) && p[2] > MIN_Z {
                points.push(*p);
                rows.push(i);
            }
        }
        if points.is_empty() {
            return Err(MatchError::NoValidPoints { total: cloud.len() });
        }
        let coords: Vec<[f32; 3]> = points.iter().map(to_f32).collect();
        let tree = ImmutableKdTree::new_from_slice(&coords)
            .map_err(|_| MatchError::NoValidPoints { total: cloud.len() })?;
        Ok(Self { points, rows, tree })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The grasp point of one (rigid) candidate.
    pub fn grasp_point(&self, grasp: &CameraFromGrasp, gripper: &GripperGeometry) -> GraspPoint {
        let r = grasp.rotation();
        let t = grasp.translation();
        let z = grasp.axis(2);
        let along = |d: f64| [t[0] + d * z[0], t[1] + d * z[1], t[2] + d * z[2]];
        let reference = along(gripper.palm_depth);
        let centre = along(gripper.volume_center_depth());
        let radius = (gripper.volume_radius() + TREE_SLACK) as f32;
        let (lo, hi) = gripper.volume();
        let mut best: Option<(f64, usize)> = None;
        let mut count = 0;
        for hit in self
            .tree
            .query(&to_f32(&centre))
            .within::<SquaredEuclidean<f32>>(radius * radius)
            .unsorted()
            .execute()
        {
            let k = hit.item as usize;
            let p = &self.points[k];
            let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
            let q = [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2]);
            if (0..3).all(|j| q[j] >= lo[j] && q[j] <= hi[j]) {
                count += 1;
                let key = (dist2(p, &reference), k);
                if best.is_none_or(|b| key.0 < b.0 || (key.0 == b.0 && key.1 < b.1)) {
                    best = Some(key);
                }
            }
        }
        if let Some((_, k)) = best {
            return GraspPoint {
                point: self.points[k],
                cloud_index: self.rows[k],
                source: PointSource::InVolume { count },
            };
        }
        let k = self.nearest(&reference);
        let point = self.points[k];
        GraspPoint {
            point,
            cloud_index: self.rows[k],
            source: PointSource::Fallback {
                distance: dist2(&point, &reference).sqrt(),
            },
        }
    }

    /// The nearest point to `q` in f64, lowest index among exact ties: the f32 tree's nearest
    /// bounds the search, then every point within that distance (plus slack) is compared exactly.
    fn nearest(&self, q: &[f64; 3]) -> usize {
        let qf = to_f32(q);
        let nn = self
            .tree
            .query(&qf)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        let bound = dist2(&self.points[nn.item as usize], q).sqrt() + 2.0 * TREE_SLACK;
        let r = bound as f32;
        let mut best = (dist2(&self.points[nn.item as usize], q), nn.item as usize);
        for h in self
            .tree
            .query(&qf)
            .within::<SquaredEuclidean<f32>>(r * r)
            .unsorted()
            .execute()
        {
            let k = h.item as usize;
            let d = dist2(&self.points[k], q);
            if d < best.0 || (d == best.0 && k < best.1) {
                best = (d, k);
            }
        }
        best.1
    }
}

/// Checks that every candidate is a rigid transform; the error names the first bad index.
pub fn check_candidates(grasps: &[CameraFromGrasp]) -> Result<(), MatchError> {
    if grasps.is_empty() {
        return Err(MatchError::NoCandidates);
    }
    for (index, g) in grasps.iter().enumerate() {
        g.check_rigid()
            .map_err(|reason| MatchError::NonRigidGrasp { index, reason })?;
    }
    Ok(())
}

/// Ranks `grasps` against the predicted pixel `(u, v)` on an already built index.
pub fn match_indexed(
    index: &CloudIndex,
    k: &Intrinsics,
    grasps: &[CameraFromGrasp],
    pixel: [f64; 2],
    opts: &MatchOptions,
) -> Result<MatchResult, MatchError> {
    check_candidates(grasps)?;
    if !pixel.iter().all(|v| v.is_finite()) {
        return Err(MatchError::BadPixel {
            u: pixel[0],
            v: pixel[1],
        });
    }
    let mut ranking: Vec<CandidateMatch> = grasps
        .iter()
        .enumerate()
        .map(|(i, g)| {
            let gp = index.grasp_point(g, &opts.gripper);
            let dropped_far = match (gp.source, opts.max_fallback_distance) {
                (PointSource::Fallback { distance }, Some(max)) => distance > max,
                _ => false,
            };
            let px = k.project(gp.point, MIN_Z);
            let pixel_distance = if dropped_far {
                None
            } else {
                px.map(|p| ((p[0] - pixel[0]).powi(2) + (p[1] - pixel[1]).powi(2)).sqrt())
                    .filter(|d| d.is_finite())
            };
            CandidateMatch {
                index: i,
                grasp_point: gp.point,
                cloud_index: gp.cloud_index,
                source: gp.source,
                pixel: px,
                pixel_distance,
                dropped_far,
            }
        })
        .collect();
    ranking.sort_by(|a, b| match (a.pixel_distance, b.pixel_distance) {
        (Some(x), Some(y)) => x.total_cmp(&y).then(a.index.cmp(&b.index)),
        (Some(_), None) => std::cmp::Ordering::Less,
        (None, Some(_)) => std::cmp::Ordering::Greater,
        (None, None) => a.index.cmp(&b.index),
    });
    match ranking.first() {
        Some(best) if best.pixel_distance.is_some() => Ok(MatchResult {
            chosen: best.index,
            ranking,
        }),
        _ => Err(MatchError::NoMatchableCandidate {
            dropped_far: ranking.iter().filter(|c| c.dropped_far).count(),
        }),
    }
}

/// Builds the index over `cloud` and matches (one-shot convenience).
pub fn match_grasp(
    cloud: &PointCloud,
    k: &Intrinsics,
    grasps: &[CameraFromGrasp],
    pixel: [f64; 2],
    opts: &MatchOptions,
) -> Result<MatchResult, MatchError> {
    if grasps.is_empty() {
        return Err(MatchError::NoCandidates);
    }
    let index = CloudIndex::build(cloud)?;
    match_indexed(&index, k, grasps, pixel, opts)
}
