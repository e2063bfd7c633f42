//! Our own grasp sampler for the procedural assets, in place of ACRONYM's simulated grasps: an
//! antipodal sampler checked against the Franka hand (§1.2). A surface point and its outward
//! normal give the closing axis; a ray into the object finds the opposite contact; the pair is
//! kept when it fits the 0.08 m stroke and both normals lie within the friction cone of the
//! closing axis. A random approach direction perpendicular to it and a random depth put both
//! contacts between the fingers (palm plane 0.066 to fingertips 0.1122), and the hand's boxes
//! must not touch the object's surface (parry3d's exact test) nor sit inside it. Grasps are in
//! the object (mesh-file) frame.

use super::mesh::{add, cross, dot, length, scale, sub, unit, MeshCollider, PartMesh, V3};
use crate::geometry::{Grasp, Transform};
use crate::hand::{HandCollisionModel, FINGER_TIP_DEPTH, PALM_DEPTH};
use crate::rng::SplitMix64;
use crate::Result;

/// The frame of an asset's mesh file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Object;
impl crate::geometry::Frame for Object {
    const NAME: &'static str = "object";
}

/// A grasp in the object frame.
pub type ObjectFromGrasp = Transform<Object, Grasp>;

/// Sampler settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AntipodalConfig {
    /// Candidate contact pairs to draw.
    pub candidates: usize,
    /// Grasps kept at most.
    pub max_grasps: usize,
    /// Friction coefficient: both normals within `atan(mu)` of the closing axis.
    pub friction: f64,
    /// The hand's opening (ACRONYM: 0.08 m).
    pub stroke: f64,
    /// Contact width below which a pair is rejected (thin sheets, numerical noise).
    pub min_width: f64,
    /// Clearance of the hand's boxes, metres.
    pub clearance: f64,
}

impl Default for AntipodalConfig {
    fn default() -> Self {
        Self {
            // Enough that the flat objects get grasps their upright pose allows.
            candidates: 20_000,
            max_grasps: 1000,
            friction: 0.5,
            stroke: 0.08,
            min_width: 0.002,
            clearance: 0.001,
        }
    }
}

/// A kept grasp with its contacts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AntipodalGrasp {
    pub pose: ObjectFromGrasp,
    /// The two contacts (object frame) and the distance between them.
    pub contacts: [V3; 2],
    pub width: f64,
    /// The part of the first contact.
    pub part: usize,
}

/// Grasp-frame points inside the hand's body and fingers: none may lie inside the object.
const HAND_PROBES: [V3; 5] = [
    [0.0, 0.0, 0.02],
    [0.05, 0.0, 0.07],
    [0.05, 0.0, 0.105],
    [-0.05, 0.0, 0.07],
    [-0.05, 0.0, 0.105],
];

/// Depth of the contact midpoint along the approach, kept clear of the palm and the tips.
const DEPTH_RANGE: (f64, f64) = (PALM_DEPTH + 0.008, FINGER_TIP_DEPTH - 0.002);

/// The grasp frame whose closing axis is `x`, approach `z`, with the contact midpoint `mid` at
/// `depth` along the approach.
pub fn grasp_frame(x: V3, z: V3, mid: V3, depth: f64) -> ObjectFromGrasp {
    let y = cross(z, x);
    let t = sub(mid, scale(z, depth));
    Transform::from_parts(
        [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]],
        t,
    )
}

/// Whether grasp-frame point `p` lies in the space between the open fingers.
pub fn between_fingers(p: V3, stroke: f64) -> bool {
    p[0].abs() <= stroke / 2.0
        && p[1].abs() <= 0.01
        && (PALM_DEPTH..=FINGER_TIP_DEPTH).contains(&p[2])
}

/// The hand model the sampler and its checks use.
pub fn hand(cfg: &AntipodalConfig) -> HandCollisionModel {
    HandCollisionModel::franka(cfg.stroke, cfg.clearance)
}

/// Samples antipodal, collision-free grasps of `mesh`, deterministically for `seed`.
pub fn sample_grasps(
    mesh: &PartMesh,
    cfg: &AntipodalConfig,
    seed: u64,
) -> Result<Vec<AntipodalGrasp>> {
    let collider = mesh.collider()?;
    let mut rng = SplitMix64(seed);
    let hand = hand(cfg);
    let cone = cfg.friction.atan().cos();
    let mut out = Vec::new();
    for s in mesh.sample_surface(cfg.candidates, &mut rng) {
        if out.len() >= cfg.max_grasps {
            break;
        }
        let Some((q, width)) = opposite_contact(&collider, s.point, s.normal, cfg, cone) else {
            continue;
        };
        let x = unit(sub(q, s.point));
        // A random approach perpendicular to the closing axis.
        let helper = if x[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let (e1, e2) = (unit(cross(x, helper)), cross(x, unit(cross(x, helper))));
        let angle = std::f64::consts::TAU * rng.next_f64();
        let z = unit(add(scale(e1, angle.cos()), scale(e2, angle.sin())));
        let depth = DEPTH_RANGE.0 + (DEPTH_RANGE.1 - DEPTH_RANGE.0) * rng.next_f64();
        let mid = scale(add(s.point, q), 0.5);
        let pose = grasp_frame(x, z, mid, depth);
        // The surface exactly, and probes for a hand wholly inside a closed part.
        if hand.touches_mesh(&pose, collider.trimesh())
            || HAND_PROBES
                .iter()
                .any(|p| collider.contains(pose.apply(*p)))
        {
            continue;
        }
        out.push(AntipodalGrasp {
            pose,
            contacts: [s.point, q],
            width,
            part: s.part,
        });
    }
    Ok(out)
}

/// The contact opposite `p` (outward normal `n`): the exit of the ray into the object, when the
/// pair fits the stroke and both normals are in the friction cone (`cone` = its cosine).
fn opposite_contact(
    collider: &MeshCollider,
    p: V3,
    n: V3,
    cfg: &AntipodalConfig,
    cone: f64,
) -> Option<(V3, f64)> {
    let inward = scale(n, -1.0);
    let start = add(p, scale(inward, 1e-5));
    let hit = collider.cast(start, inward, cfg.stroke)?;
    let width = hit.distance + 1e-5;
    if width < cfg.min_width || width > cfg.stroke - 2.0 * cfg.clearance {
        return None;
    }
    // The exit surface's outward normal points along the ray; parry reports the face normal
    // turned towards the ray's origin, so compare either orientation.
    let exit_normal = hit.normal;
    let along = dot(exit_normal, inward).abs() / length(exit_normal).max(1e-12);
    (along >= cone).then_some((hit.point, width))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::datagen::assets::builtin_assets;

    #[test]
    fn a_box_gets_grasps_across_its_thin_side_only() {
        let slab = PartMesh::cuboid("slab", [0.0, 0.0, 0.05], [0.1, 0.02, 0.05]);
        let cfg = AntipodalConfig {
            candidates: 600,
            ..AntipodalConfig::default()
        };
        let grasps = sample_grasps(&slab, &cfg, 7).unwrap();
        assert!(!grasps.is_empty());
        for g in &grasps {
            // 0.04 across y fits, 0.1 across z and 0.2 across x do not.
            assert!((g.width - 0.04).abs() < 1e-4, "width {}", g.width);
            assert!(g.pose.axis(0)[1].abs() > 0.999, "closing along y");
            g.pose.check_rigid().unwrap();
        }
    }

    #[test]
    fn every_asset_has_grasps_that_hold_their_contacts_and_clear_the_hand() {
        let cfg = AntipodalConfig {
            candidates: 1500,
            max_grasps: 40,
            ..AntipodalConfig::default()
        };
        for a in builtin_assets() {
            let grasps = sample_grasps(&a.mesh, &cfg, 1).unwrap();
            assert!(grasps.len() >= 5, "{}: {} grasps", a.category, grasps.len());
            let mut parts: Vec<&str> = grasps
                .iter()
                .map(|g| a.mesh.parts[g.part].as_str())
                .collect();
            parts.sort_unstable();
            parts.dedup();
            eprintln!("{}: {} grasps on {parts:?}", a.category, grasps.len());
            let col = a.mesh.collider().unwrap();
            // Re-checked independently: a denser surface sampling, other seed.
            let mut rng = SplitMix64(99);
            let dense: Vec<V3> = a
                .mesh
                .sample_surface(20_000, &mut rng)
                .iter()
                .map(|s| s.point)
                .collect();
            let strict = HandCollisionModel::franka(cfg.stroke, 0.0);
            for g in &grasps {
                let inv = g.pose.inverse();
                for c in g.contacts {
                    assert!(
                        col.distance(c) < 1e-4,
                        "{}: contact off the mesh",
                        a.category
                    );
                    assert!(between_fingers(inv.apply(c), cfg.stroke), "{}", a.category);
                }
                assert_eq!(
                    strict.count_inside(&g.pose, &dense),
                    0,
                    "{}: hand collides",
                    a.category
                );
            }
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_grasps() {
        let a = &builtin_assets()[0];
        let cfg = AntipodalConfig {
            candidates: 300,
            ..AntipodalConfig::default()
        };
        let one = sample_grasps(&a.mesh, &cfg, 5).unwrap();
        assert_eq!(one, sample_grasps(&a.mesh, &cfg, 5).unwrap());
        assert_ne!(one, sample_grasps(&a.mesh, &cfg, 6).unwrap());
    }
}
