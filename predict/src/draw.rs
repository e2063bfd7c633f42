//! Drawing a match onto a copy of the RGB image (never the input): every candidate's grasp point
//! as a filled circle of radius 5 px (red), the chosen grasp as its projected finger "U" 2 px wide
//! (blue), and the predicted point (green ring). Proposals are drawn as thin yellow "U"s. The
//! primitives are `graspmolmo_core::raster`'s; the charts are in `graspmolmo_core::chart`.

use graspmolmo_core::raster::{disc, line};
use graspmolmo_core::{CameraFromGrasp, GripperGeometry, Intrinsics, RgbImage};

use crate::matcher::{CandidateMatch, MIN_Z};
use crate::predictor::{Outcome, Prediction};

/// The overlay of a prediction, as `predict --out` writes it and the ROS node publishes it:
/// `proposals` (when the candidates were proposed here) under the match of
/// [`draw_match`]: the ranked candidates, the chosen grasp and the predicted point.
pub fn draw_prediction(
    rgb: &RgbImage,
    k: &Intrinsics,
    prediction: &Prediction,
    proposals: Option<&[CameraFromGrasp]>,
    gripper: &GripperGeometry,
) -> RgbImage {
    let (ranking, chosen) = match &prediction.outcome {
        Outcome::Chosen { ranking, pose, .. } => (
            ranking.as_slice(),
            Some(CameraFromGrasp::from_matrix_unchecked(*pose)),
        ),
        Outcome::NoPoint { .. } => (&[][..], None),
    };
    let base = match proposals {
        Some(p) => draw_grasps(rgb, k, p, gripper),
        None => rgb.clone(),
    };
    draw_match(
        &base,
        k,
        ranking,
        chosen.as_ref(),
        prediction.point.as_ref().and_then(|q| q.pixel),
        gripper,
    )
}

const RED: [u8; 3] = [230, 40, 40];
const BLUE: [u8; 3] = [40, 90, 255];
const GREEN: [u8; 3] = [40, 220, 60];
const YELLOW: [u8; 3] = [250, 210, 30];

/// The overlay of a match: a new image, `rgb` untouched.
pub fn draw_match(
    rgb: &RgbImage,
    k: &Intrinsics,
    candidates: &[CandidateMatch],
    chosen: Option<&CameraFromGrasp>,
    predicted: Option<[f64; 2]>,
    gripper: &GripperGeometry,
) -> RgbImage {
    let mut img = rgb.clone();
    for c in candidates {
        if let Some(p) = c.pixel {
            disc(&mut img, p[0], p[1], 5.0, 0.0, RED);
        }
    }
    if let Some(g) = chosen {
        gripper_u(&mut img, k, g, gripper, 2.0, BLUE);
    }
    if let Some(p) = predicted {
        disc(&mut img, p[0], p[1], 7.0, 4.0, GREEN);
    }
    img
}

/// A grasp's projected finger "U".
fn gripper_u(
    img: &mut RgbImage,
    k: &Intrinsics,
    g: &CameraFromGrasp,
    gripper: &GripperGeometry,
    width: f64,
    c: [u8; 3],
) {
    let pts: Vec<Option<[f64; 2]>> = gripper
        .draw_points()
        .iter()
        .map(|p| {
            k.project(g.apply(*p), MIN_Z)
                .map(|q| [q[0].round(), q[1].round()])
        })
        .collect();
    for w in pts.windows(2) {
        if let (Some(a), Some(b)) = (w[0], w[1]) {
            line(img, a, b, width, c);
        }
    }
}

/// Proposed grasps as thin yellow "U"s on a copy of `rgb` (the first, most confident, thicker).
pub fn draw_grasps(
    rgb: &RgbImage,
    k: &Intrinsics,
    grasps: &[CameraFromGrasp],
    gripper: &GripperGeometry,
) -> RgbImage {
    let mut img = rgb.clone();
    for (i, g) in grasps.iter().enumerate().rev() {
        gripper_u(
            &mut img,
            k,
            g,
            gripper,
            if i == 0 { 2.0 } else { 1.0 },
            YELLOW,
        );
    }
    img
}
