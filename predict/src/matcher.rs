//! The grasp matcher (`docs/design/graspmolmo-pipeline.md` §2.4-2.8): each candidate's grasp point is
//! the cloud point inside its finger volume nearest the palm point (else the nearest cloud point),
//! projected to pixels; the candidate nearest the predicted pixel wins, first index on ties.
//! Same answers as the reference's K x N broadcast; the grasp points come from
//! [`graspmolmo_core::grasp_points`] (a voxel grid with a k-d tree fallback: O(N) build, exact and
//! bounded for every input) and matching adds O(K) memory.

use graspmolmo_core::geometry::RigidError;
use graspmolmo_core::{CameraFromGrasp, GripperGeometry, Intrinsics, PointCloud};

pub use graspmolmo_core::grasp_points::{CloudError, CloudIndex, GraspPoint, PointSource, MIN_Z};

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

impl From<CloudError> for MatchError {
    fn from(e: CloudError) -> Self {
        match e {
            CloudError::EmptyCloud => MatchError::EmptyCloud,
            CloudError::NoValidPoints { total } => MatchError::NoValidPoints { total },
        }
    }
}

/// Matching settings; the defaults reproduce the reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MatchOptions {
    pub gripper: GripperGeometry,
    /// Drop candidates whose point came from the fallback farther than this (metres) from the
    /// palm point. `None` (the reference) keeps every fallback.
    pub max_fallback_distance: Option<f64>,
}

/// One candidate's grasp point and how it compares with the predicted pixel.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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

/// Something implausible about a match's inputs (the match itself is still exact).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MatchWarning {
    /// No candidate's finger volume holds a cloud point, and every candidate's nearest cloud
    /// point is farther than [`IMPLAUSIBLE_DISTANCE`]: the cloud and the candidates are probably
    /// in different units or frames.
    CloudFarFromCandidates {
        /// The smallest palm-to-nearest-point distance over the candidates (metres).
        nearest_distance: f64,
        message: String,
    },
}

impl std::fmt::Display for MatchWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MatchWarning::CloudFarFromCandidates { message, .. } => f.write_str(message),
        }
    }
}

/// The chosen candidate and every candidate ranked by pixel distance (unmatchable ones last),
/// with warnings about implausible inputs.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MatchResult {
    pub chosen: usize,
    pub ranking: Vec<CandidateMatch>,
    pub warnings: Vec<MatchWarning>,
}

/// The warnings a ranking gives (see [`MatchWarning`]).
pub fn plausibility_warnings(ranking: &[CandidateMatch]) -> Vec<MatchWarning> {
    let mut nearest = f64::INFINITY;
    for c in ranking {
        match c.source {
            PointSource::Fallback { distance } if distance > IMPLAUSIBLE_DISTANCE => {
                nearest = nearest.min(distance)
            }
            _ => return vec![],
        }
    }
    if ranking.is_empty() {
        return vec![];
    }
    vec![MatchWarning::CloudFarFromCandidates {
        nearest_distance: nearest,
        message: format!(
            "no candidate's finger volume holds a cloud point, and the nearest cloud point is \
             {nearest:.3} m from the closest candidate: the cloud and the candidates are probably \
             in different units (a millimetre depth read without --depth-scale 0.001?) or frames \
             (world-frame grasps with a camera-frame cloud?); the choice is not meaningful"
        ),
    }]
}

/// Candidates whose nearest cloud point is farther than this (metres), with no candidate
/// touching the cloud, make the inputs implausible (other units or frames).
pub const IMPLAUSIBLE_DISTANCE: f64 = 0.5;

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
            warnings: plausibility_warnings(&ranking),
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
