//! Collision geometry of the Franka hand in the ACRONYM grasp frame (§1.1), as boxes (parry3d
//! cuboids): the hand body below the finger bases and the two fingers at a given opening. The
//! space between the fingers (where the object goes) is not part of the hand. Dimensions follow
//! the hand's published extent (x +-0.10, y +-0.0315, z -0.0195..0.1139 in the grasp frame) and
//! the finger volume of §1.2; they are an approximation for clearance checks, not the mesh.

use parry3d::math::{Isometry, Point, Vector};
use parry3d::query::PointQuery;
use parry3d::shape::Cuboid;

use crate::geometry::{Grasp, Transform};

/// Where the finger bases start along the approach axis (the palm plane of §1.2).
pub const PALM_DEPTH: f64 = 0.066;
/// Fingertip depth along the approach axis.
pub const FINGER_TIP_DEPTH: f64 = 0.1122;

/// The hand as boxes in its own (grasp) frame, for a finger opening.
#[derive(Debug, Clone)]
pub struct HandCollisionModel {
    /// (box, pose of the box centre in the grasp frame).
    boxes: Vec<(Cuboid, Isometry<f32>)>,
    /// Loose bound of all boxes (radius about the grasp-frame origin).
    radius: f64,
}

impl HandCollisionModel {
    /// The Franka hand with the fingers `opening` metres apart (inner faces at +-opening / 2),
    /// every box grown by `clearance` metres on each side.
    pub fn franka(opening: f64, clearance: f64) -> Self {
        let half_open = opening.max(0.0) / 2.0;
        let finger_thickness = 0.02;
        let c = clearance.max(0.0);
        // (centre, half extents) in the grasp frame.
        let parts: [([f64; 3], [f64; 3]); 3] = [
            // Body: full width and thickness, from the flange face to just short of the palm plane.
            ([0.0, 0.0, 0.02], [0.10, 0.0315, 0.0395]),
            // Fingers, outside the opening.
            (
                [
                    half_open + finger_thickness / 2.0,
                    0.0,
                    (0.06 + FINGER_TIP_DEPTH) / 2.0,
                ],
                [
                    finger_thickness / 2.0,
                    0.01,
                    (FINGER_TIP_DEPTH - 0.06) / 2.0,
                ],
            ),
            (
                [
                    -(half_open + finger_thickness / 2.0),
                    0.0,
                    (0.06 + FINGER_TIP_DEPTH) / 2.0,
                ],
                [
                    finger_thickness / 2.0,
                    0.01,
                    (FINGER_TIP_DEPTH - 0.06) / 2.0,
                ],
            ),
        ];
        let mut radius: f64 = 0.0;
        let boxes = parts
            .iter()
            .map(|(centre, half)| {
                let h = half.map(|v| v + c);
                let corner = (0..3)
                    .map(|i| (centre[i].abs() + h[i]).powi(2))
                    .sum::<f64>();
                radius = radius.max(corner.sqrt());
                (
                    Cuboid::new(Vector::new(h[0] as f32, h[1] as f32, h[2] as f32)),
                    Isometry::translation(centre[0] as f32, centre[1] as f32, centre[2] as f32),
                )
            })
            .collect();
        Self { boxes, radius }
    }

    /// A sphere around the grasp origin containing every box.
    pub fn bounding_radius(&self) -> f64 {
        self.radius
    }

    /// True when `p_grasp` (a point in the grasp frame) is inside one of the boxes.
    pub fn contains(&self, p_grasp: [f64; 3]) -> bool {
        self.part_at(p_grasp).is_some()
    }

    /// The part containing `p_grasp`: "body", "finger +x" or "finger -x".
    pub fn part_at(&self, p_grasp: [f64; 3]) -> Option<&'static str> {
        const NAMES: [&str; 3] = ["body", "finger +x", "finger -x"];
        let p = Point::new(p_grasp[0] as f32, p_grasp[1] as f32, p_grasp[2] as f32);
        self.boxes
            .iter()
            .position(|(b, iso)| b.contains_point(iso, &p))
            .map(|i| NAMES[i])
    }

    /// True when a box of the hand placed at `grasp` touches the surface of `mesh` (given in
    /// frame `F`): exact, through parry3d's intersection test (a hand wholly inside a closed
    /// mesh does not touch its surface; [`Self::count_inside`] on interior points covers that).
    pub fn touches_mesh<F>(
        &self,
        grasp: &Transform<F, Grasp>,
        mesh: &parry3d::shape::TriMesh,
    ) -> bool {
        let r = grasp.rotation();
        let t = grasp.translation();
        let m = parry3d::na::Matrix3::new(
            r[0][0] as f32,
            r[0][1] as f32,
            r[0][2] as f32,
            r[1][0] as f32,
            r[1][1] as f32,
            r[1][2] as f32,
            r[2][0] as f32,
            r[2][1] as f32,
            r[2][2] as f32,
        );
        let rotation = parry3d::na::UnitQuaternion::from_matrix(&m);
        let pose = Isometry::from_parts(
            parry3d::na::Translation3::new(t[0] as f32, t[1] as f32, t[2] as f32),
            rotation,
        );
        self.boxes.iter().any(|(b, iso)| {
            parry3d::query::intersection_test(&(pose * iso), b, &Isometry::identity(), mesh)
                .unwrap_or(true)
        })
    }

    /// Number of `points` (in frame `F`) inside the hand placed at `grasp`.
    pub fn count_inside<'a, F>(
        &self,
        grasp: &Transform<F, Grasp>,
        points: impl IntoIterator<Item = &'a [f64; 3]>,
    ) -> usize {
        let inv = grasp.inverse();
        points
            .into_iter()
            .filter(|p| self.contains(inv.apply(**p)))
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingers_and_body_collide_but_the_gap_does_not() {
        let hand = HandCollisionModel::franka(0.08, 0.0);
        assert!(hand.contains([0.0, 0.0, 0.02]), "body");
        assert!(hand.contains([0.045, 0.0, 0.09]), "right finger");
        assert!(hand.contains([-0.045, 0.0, 0.09]), "left finger");
        assert!(!hand.contains([0.0, 0.0, 0.09]), "between the fingers");
        assert!(!hand.contains([0.0, 0.0, 0.2]), "beyond the tips");
        assert!(!hand.contains([0.0, 0.1, 0.02]), "beside the body");
        let closed = HandCollisionModel::franka(0.02, 0.0);
        assert!(
            closed.contains([0.015, 0.0, 0.09]),
            "a narrower opening moves the fingers in"
        );
        let world: Transform<crate::geometry::World, Grasp> = Transform::from_parts(
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [1.0, 2.0, 3.0],
        );
        let pts = [[1.0, 2.0, 3.02], [1.0, 2.0, 3.09], [1.045, 2.0, 3.09]];
        assert_eq!(hand.count_inside(&world, &pts), 2);
        assert!(hand.bounding_radius() > 0.12);
    }
}
