//! The built-in procedural asset set (issue 21): eight household objects whose meshes are made
//! of named parts, each part with a grasp description and the tasks it serves. They stand in for
//! ACRONYM + ShapeNet-Sem (licences, downloads) in the tests and the offline demo. Objects rest
//! on z = 0 in their canonical upright pose, in metres; ids contain no underscore, so the
//! ACRONYM file name `<Category>_<id>_<scale>.h5` splits on its first one.

use super::mesh::{rotation_about, PartMesh, Rotation};

/// One procedural object.
#[derive(Debug, Clone, PartialEq)]
pub struct ProceduralAsset {
    /// ShapeNet-Sem / ACRONYM category (one of the 91 classes of §5.1).
    pub category: &'static str,
    /// The object id (the `<shapenetId>` of the asset).
    pub id: String,
    pub mesh: PartMesh,
    /// Per part of `mesh.parts`: how a grasp there looks, in the annotations' words.
    pub grasp_descriptions: Vec<String>,
    /// Per part: tasks (imperative phrases) that call for grasping that part.
    pub tasks: Vec<Vec<&'static str>>,
}

impl ProceduralAsset {
    /// `<shapenetId>_<scale>`: the object id of the annotations (§3.2).
    pub fn object_id(&self) -> String {
        format!("{}_1", self.id)
    }

    /// The ACRONYM file stem `<Category>_<shapenetId>_<scale>`.
    pub fn stem(&self) -> String {
        format!("{}_{}", self.category, self.object_id())
    }
}

const SEG: usize = 32;

fn identity() -> Rotation {
    rotation_about(2, 0.0)
}

/// The parts of one asset: (part mesh, grasp description, tasks).
type Parts = Vec<(PartMesh, &'static str, Vec<&'static str>)>;

fn build(category: &'static str, parts: Parts) -> ProceduralAsset {
    let mut mesh = PartMesh::default();
    let mut grasp_descriptions = Vec::new();
    let mut tasks = Vec::new();
    for (m, description, t) in parts {
        mesh.append(&m);
        // A part of an existing name (two blades, two rings) keeps its first description.
        if grasp_descriptions.len() < mesh.parts.len() {
            grasp_descriptions.push(description.to_string());
            tasks.push(t);
        }
    }
    ProceduralAsset {
        category,
        id: format!("procedural-{}", category.to_lowercase()),
        mesh,
        grasp_descriptions,
        tasks,
    }
}

/// Every built-in asset, in a fixed order.
pub fn builtin_assets() -> Vec<ProceduralAsset> {
    let along_x = rotation_about(1, std::f64::consts::FRAC_PI_2);
    let flat = rotation_about(0, std::f64::consts::FRAC_PI_2);
    vec![
        build(
            "Mug",
            vec![
                (
                    PartMesh::cylinder("body", 0.037, 0.0, 0.095, SEG),
                    "The grasp is on the body of the mug, with the fingers closing around it from the sides.",
                    vec!["drink coffee from the mug", "move the mug to the shelf"],
                ),
                (
                    PartMesh::torus_arc(
                        "handle",
                        0.03,
                        0.0065,
                        -std::f64::consts::FRAC_PI_2,
                        std::f64::consts::FRAC_PI_2,
                        24,
                    )
                    .transformed(&identity(), [0.037, 0.0, 0.0475]),
                    "The grasp is on the handle of the mug, with the fingers pinching the handle from its sides.",
                    vec!["pour me some coffee", "hand me the mug"],
                ),
            ],
        ),
        build(
            "Teapot",
            vec![
                (
                    PartMesh::ellipsoid("body", [0.0, 0.0, 0.06], [0.075, 0.075, 0.06], 16),
                    "The grasp is on the round body of the teapot, from above.",
                    vec!["move the teapot off the stove"],
                ),
                (
                    PartMesh::torus_arc(
                        "handle",
                        0.04,
                        0.008,
                        -std::f64::consts::FRAC_PI_2,
                        std::f64::consts::FRAC_PI_2,
                        24,
                    )
                    .transformed(&identity(), [0.065, 0.0, 0.065]),
                    "The grasp is on the handle of the teapot, with the fingers closing around the handle from the side.",
                    vec!["pour me some tea", "serve the tea"],
                ),
                (
                    PartMesh::frustum("spout", 0.014, 0.007, 0.0, 0.07, 16)
                        .transformed(&rotation_about(1, -0.8), [-0.06, 0.0, 0.06]),
                    "The grasp is on the spout of the teapot, pinching it near its tip.",
                    vec!["clean the spout"],
                ),
                (
                    PartMesh::cylinder("lid", 0.035, 0.112, 0.124, SEG),
                    "The grasp is on the lid of the teapot, pinching its rim from above.",
                    vec!["open the teapot", "add tea leaves"],
                ),
            ],
        ),
        build(
            "Knife",
            vec![
                (
                    PartMesh::cuboid("handle", [-0.05, 0.0, 0.009], [0.05, 0.011, 0.009]),
                    "The grasp is on the handle of the knife, with the fingers on its flat sides.",
                    vec!["cut the bread", "slice the apple"],
                ),
                (
                    PartMesh::cuboid("blade", [0.06, 0.0, 0.004], [0.06, 0.013, 0.0012]),
                    "The grasp is on the blade of the knife, pinching its flat faces.",
                    vec!["hand me the knife handle first", "put the knife away safely"],
                ),
            ],
        ),
        build(
            "Spatula",
            vec![
                (
                    PartMesh::cylinder("handle", 0.01, -0.15, 0.0, 16)
                        .transformed(&along_x, [0.0, 0.0, 0.01]),
                    "The grasp is on the handle of the spatula, with the fingers around the handle.",
                    vec!["flip the pancake", "stir the vegetables"],
                ),
                (
                    PartMesh::cuboid("head", [0.05, 0.0, 0.003], [0.05, 0.035, 0.0015]),
                    "The grasp is on the flat head of the spatula, pinching it at its edge.",
                    vec!["wash the spatula head"],
                ),
            ],
        ),
        build(
            "Bottle",
            vec![
                (
                    PartMesh::cylinder("body", 0.035, 0.0, 0.16, SEG),
                    "The grasp is on the body of the bottle, with the fingers closing around it from the sides.",
                    vec!["pour water into the glass", "shake the bottle"],
                ),
                (
                    PartMesh::frustum("neck", 0.035, 0.014, 0.16, 0.2, SEG),
                    "The grasp is on the neck of the bottle, with the fingers closing around it.",
                    vec!["hand me the bottle"],
                ),
                (
                    PartMesh::cylinder("cap", 0.015, 0.2, 0.222, SEG),
                    "The grasp is on the cap of the bottle, pinching it from the sides.",
                    vec!["open the bottle", "twist off the cap"],
                ),
            ],
        ),
        build(
            "Pan",
            vec![
                (
                    PartMesh::cylinder("body", 0.12, 0.0, 0.04, 48),
                    "The grasp is on the rim of the pan, pinching its wall.",
                    vec!["move the pan to the sink"],
                ),
                (
                    PartMesh::cuboid("handle", [0.2, 0.0, 0.03], [0.085, 0.012, 0.006]),
                    "The grasp is on the handle of the pan, with the fingers on its top and bottom.",
                    vec!["fry an egg", "toss the vegetables in the pan"],
                ),
            ],
        ),
        build(
            "Scissors",
            vec![
                (
                    PartMesh::cuboid("blades", [0.05, 0.0, 0.003], [0.05, 0.007, 0.0015]),
                    "The grasp is on the closed blades of the scissors, pinching them flat.",
                    vec!["hand me the scissors safely"],
                ),
                (
                    PartMesh::torus_arc("handle", 0.016, 0.006, 0.0, std::f64::consts::TAU, 24)
                        .transformed(&flat, [-0.025, 0.018, 0.006]),
                    "The grasp is on a handle ring of the scissors, pinching the ring.",
                    vec!["cut the paper", "cut the ribbon"],
                ),
                (
                    PartMesh::torus_arc("handle", 0.016, 0.006, 0.0, std::f64::consts::TAU, 24)
                        .transformed(&flat, [-0.025, -0.018, 0.006]),
                    "",
                    vec![],
                ),
            ],
        ),
        build(
            "Hammer",
            vec![
                (
                    PartMesh::cylinder("handle", 0.012, -0.15, 0.12, 16)
                        .transformed(&along_x, [0.0, 0.0, 0.015]),
                    "The grasp is on the handle of the hammer, with the fingers closing around the handle.",
                    vec!["hammer the nail", "hang the picture"],
                ),
                (
                    PartMesh::cuboid("head", [0.135, 0.0, 0.015], [0.015, 0.05, 0.015]),
                    "The grasp is on the head of the hammer, pinching it from its sides.",
                    vec!["hand me the hammer handle first"],
                ),
            ],
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_rests_on_the_table_with_described_parts() {
        let assets = builtin_assets();
        assert_eq!(assets.len(), 8);
        for a in &assets {
            let (lo, hi) = a.mesh.bounds();
            assert!(
                lo[2].abs() < 2e-3,
                "{}: lowest point at z {}",
                a.category,
                lo[2]
            );
            assert!(
                hi[2] > lo[2] && hi[0] - lo[0] < 0.5,
                "{}: {lo:?} {hi:?}",
                a.category
            );
            assert_eq!(
                a.grasp_descriptions.len(),
                a.mesh.parts.len(),
                "{}",
                a.category
            );
            assert!(
                a.grasp_descriptions.iter().all(|d| !d.is_empty()),
                "{}",
                a.category
            );
            assert!(a.tasks.iter().all(|t| !t.is_empty()), "{}", a.category);
            assert!(!a.id.contains('_'));
            assert_eq!(a.stem().split_once('_').unwrap().0, a.category);
        }
        let mug = &assets[0];
        assert_eq!(mug.mesh.parts, ["body", "handle"]);
        assert_eq!(
            assets[6].mesh.parts,
            ["blades", "handle"],
            "the two rings are one part"
        );
    }
}
