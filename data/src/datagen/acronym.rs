//! The processed asset library on disk (§3.2), from the procedural assets: the meshes
//! (`meshes/<Category>/<id>.obj`), one ACRONYM grasp file per object (`grasps/<stem>.h5`, §3.1)
//! with the two keys preprocessing adds (`grasps/points` in the centroid frame, §1.3 and §5.1
//! step 2; `grasps/sampled_idxs`), and one synthetic annotation per sampled grasp (§3.3,
//! `annotations/synthetic__<Category>__<objId>__<graspId>__openai.json`), and the tasks of its
//! parts (`tasks.json`, §3.4). Every file is written atomically; the same seed gives the same
//! bytes.

use std::path::{Path, PathBuf};

use super::antipodal::{sample_grasps, AntipodalConfig, AntipodalGrasp, ObjectFromGrasp};
use super::assets::ProceduralAsset;
use super::mesh::{add, length, scale, sub, MeshCollider, V3};
use crate::hand::PALM_DEPTH;
use crate::{DataError, Result};

/// The thin gripper marker of §1.2 (`create_gripper_marker`): four cylinders (ends, grasp
/// frame) of radius [`MARKER_RADIUS`].
pub const MARKER_SEGMENTS: [(V3, V3); 4] = [
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.066]),
    ([-0.041, 0.0, 0.066], [0.041, 0.0, 0.066]),
    ([0.041, 0.0, 0.066], [0.041, 0.0, 0.11217]),
    ([-0.041, 0.0, 0.066], [-0.041, 0.0, 0.11217]),
];
pub const MARKER_RADIUS: f64 = 0.002;

/// The grasp point ray: from the palm point along the approach, hits closer than this count.
pub const GRASP_POINT_REACH: f64 = 0.112 - PALM_DEPTH;
/// Grasps per object chosen for annotation (`--n-grasps` of §5.1).
pub const SAMPLED_PER_OBJECT: usize = 8;

/// A grasp's point (§5.1 step 2), in the frame of `collider`'s mesh: the first surface hit of
/// the ray from `t + 0.066 z` along `+z` when closer than [`GRASP_POINT_REACH`], else the
/// surface point closest to `t + 0.066 z`. The flag says whether the ray hit.
pub fn grasp_point(collider: &MeshCollider, pose: &ObjectFromGrasp) -> (V3, bool) {
    let z = pose.axis(2);
    let start = add(pose.translation(), scale(z, PALM_DEPTH));
    match collider.cast(start, z, GRASP_POINT_REACH) {
        Some(hit) if hit.distance < GRASP_POINT_REACH => (hit.point, true),
        _ => (collider.closest(start), false),
    }
}

/// One object of the library.
#[derive(Debug, Clone, PartialEq)]
pub struct LibraryObject {
    pub category: String,
    pub object_id: String,
    pub grasps: Vec<AntipodalGrasp>,
    /// Per grasp: its point in the centroid frame, and whether the ray found it.
    pub points: Vec<(V3, bool)>,
    /// Indices of the grasps chosen for annotation.
    pub sampled: Vec<usize>,
    pub h5: PathBuf,
}

/// Round robin over the parts, in grasp order: up to `n` grasps that cover the parts.
pub fn sample_for_annotation(grasps: &[AntipodalGrasp], n: usize) -> Vec<usize> {
    let mut by_part: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, g) in grasps.iter().enumerate() {
        match by_part.iter_mut().find(|(p, _)| *p == g.part) {
            Some((_, v)) => v.push(i),
            None => by_part.push((g.part, vec![i])),
        }
    }
    by_part.sort_by_key(|(p, _)| *p);
    let mut out = Vec::new();
    let mut round = 0;
    while out.len() < n && by_part.iter().any(|(_, v)| v.len() > round) {
        for (_, v) in &by_part {
            if out.len() < n && v.len() > round {
                out.push(v[round]);
            }
        }
        round += 1;
    }
    out.sort_unstable();
    out
}

pub(crate) fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::Dataset {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        })?;
    }
    crate::fsutil::write_atomic(path, bytes).map_err(|e| DataError::Dataset {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The ACRONYM file of an object (§3.1 plus the keys of §3.2).
pub fn acronym_h5(asset: &ProceduralAsset, obj: &LibraryObject, stroke: f64) -> Result<Vec<u8>> {
    let n = obj.grasps.len() as u64;
    let transforms: Vec<f64> = obj
        .grasps
        .iter()
        .flat_map(|g| g.pose.m.iter().flatten().copied().collect::<Vec<_>>())
        .collect();
    let points: Vec<f64> = obj.points.iter().flat_map(|(p, _)| *p).collect();
    let sampled: Vec<i64> = obj.sampled.iter().map(|&i| i as i64).collect();
    let mut file = hdf5_pure::FileBuilder::new();
    let mut grasps = file.create_group("grasps");
    grasps
        .create_dataset("transforms")
        .with_f64_data(&transforms)
        .with_shape(&[n, 4, 4]);
    grasps
        .create_dataset("points")
        .with_f64_data(&points)
        .with_shape(&[n, 3]);
    grasps
        .create_dataset("sampled_idxs")
        .with_i64_data(&sampled)
        .with_shape(&[sampled.len() as u64]);
    let mut qualities = grasps.create_group("qualities");
    let mut flex = qualities.create_group("flex");
    // Every kept grasp passed the antipodal and hand checks: our "stable" flag.
    flex.create_dataset("object_in_gripper")
        .with_i64_data(&vec![1i64; obj.grasps.len()])
        .with_shape(&[n]);
    qualities.add_group(flex.finish());
    grasps.add_group(qualities.finish());
    file.add_group(grasps.finish());
    let mut gripper = file.create_group("gripper");
    // Scalars, as ACRONYM's files hold them (its tools read `f["object/file"][()].decode()`).
    gripper
        .create_dataset("type")
        .with_vlen_strings(&["panda"])
        .with_shape(&[]);
    gripper
        .create_dataset("configuration")
        .with_f64_data(&[stroke / 2.0]);
    file.add_group(gripper.finish());
    let mut object = file.create_group("object");
    let mesh_file = format!("meshes/{}/{}.obj", asset.category, asset.id);
    object
        .create_dataset("file")
        .with_vlen_strings(&[mesh_file.as_str()])
        .with_shape(&[]);
    object
        .create_dataset("scale")
        .with_f64_data(&[1.0])
        .with_shape(&[]);
    file.add_group(object.finish());
    file.finish().map_err(|e| DataError::Dataset {
        path: obj.h5.clone(),
        reason: format!("cannot encode the ACRONYM file: {e}"),
    })
}

/// The annotations' object description of `asset`.
pub fn object_description(asset: &ProceduralAsset) -> String {
    format!("The grasp is on the {}.", asset.category.to_lowercase())
}

/// The synthetic annotation of grasp `grasp_id` of `asset` (§3.3).
pub fn annotation_json(asset: &ProceduralAsset, grasp: &AntipodalGrasp, grasp_id: usize) -> String {
    serde_json::json!({
        "obj": {"object_category": asset.category, "object_id": asset.object_id()},
        "grasp_id": grasp_id,
        "obj_description": object_description(asset),
        "grasp_description": asset.grasp_descriptions[grasp.part],
        "grasp_label": "good",
        "is_mesh_malformed": false,
        "user_id": "openai",
        "time_taken": 0.0,
        "study_id": "graspmolmo-rs-procedural",
    })
    .to_string()
}

/// The grasps to annotate: [`sample_for_annotation`] over the grasps whose gripper marker stays
/// clear of the plane the object rests on in its upright pose (scenes place objects upright, so
/// the others can never pass their collision test), topped up from the rest when too few.
fn annotation_choice(asset: &ProceduralAsset, grasps: &[AntipodalGrasp]) -> Vec<usize> {
    let floor = asset.mesh.bounds().0[2];
    let (clear, rest): (Vec<usize>, Vec<usize>) = (0..grasps.len()).partition(|&i| {
        MARKER_SEGMENTS
            .iter()
            .flat_map(|(a, b)| [a, b])
            .all(|p| grasps[i].pose.apply(*p)[2] > floor + MARKER_RADIUS)
    });
    let pick = |idx: &[usize], n: usize| -> Vec<usize> {
        let subset: Vec<AntipodalGrasp> = idx.iter().map(|&i| grasps[i]).collect();
        sample_for_annotation(&subset, n)
            .into_iter()
            .map(|k| idx[k])
            .collect()
    };
    let mut out = pick(&clear, SAMPLED_PER_OBJECT);
    if out.len() < SAMPLED_PER_OBJECT {
        out.extend(pick(&rest, SAMPLED_PER_OBJECT - out.len()));
        out.sort_unstable();
    }
    out
}

/// The library entry of `asset` (item `index` of a library seeded `seed`), in memory; its
/// grasp file would be written under `root`.
pub fn library_object(
    root: &Path,
    asset: &ProceduralAsset,
    cfg: &AntipodalConfig,
    seed: u64,
    index: usize,
) -> Result<LibraryObject> {
    let object_seed = crate::rng::SplitMix64::derive(seed, index as u64);
    let grasps = sample_grasps(&asset.mesh, cfg, object_seed)?;
    if grasps.is_empty() {
        return Err(DataError::Datagen(format!(
            "{}: no grasp passed the antipodal and hand checks",
            asset.stem()
        )));
    }
    let collider = asset.mesh.collider()?;
    let centroid = asset.mesh.centroid();
    let points = grasps
        .iter()
        .map(|g| {
            let (p, hit) = grasp_point(&collider, &g.pose);
            (sub(p, centroid), hit)
        })
        .collect();
    let sampled = annotation_choice(asset, &grasps);
    Ok(LibraryObject {
        category: asset.category.to_string(),
        object_id: asset.object_id(),
        grasps,
        points,
        sampled,
        h5: root.join("grasps").join(format!("{}.h5", asset.stem())),
    })
}

/// Writes the library of `assets` under `root`, sampling each object's grasps with seed
/// `f(seed, object index)`.
pub fn write_library(
    root: &Path,
    assets: &[ProceduralAsset],
    cfg: &AntipodalConfig,
    seed: u64,
) -> Result<Vec<LibraryObject>> {
    let mut out = Vec::with_capacity(assets.len());
    for (i, asset) in assets.iter().enumerate() {
        let obj = library_object(root, asset, cfg, seed, i)?;
        write(
            &root
                .join("meshes")
                .join(asset.category)
                .join(format!("{}.obj", asset.id)),
            asset.mesh.to_obj(&asset.id).as_bytes(),
        )?;
        write(&obj.h5, &acronym_h5(asset, &obj, cfg.stroke)?)?;
        for &g in &obj.sampled {
            let name = format!(
                "synthetic__{}__{}__{g}__openai.json",
                asset.category,
                asset.object_id()
            );
            write(
                &root.join("annotations").join(name),
                annotation_json(asset, &obj.grasps[g], g).as_bytes(),
            )?;
        }
        out.push(obj);
    }
    let tasks = super::tasks::builtin_tasks(assets);
    write(
        &root.join("tasks.json"),
        super::tasks::tasks_json(&tasks).as_bytes(),
    )?;
    Ok(out)
}

/// Whether `p` (object frame) is within `tol` of the surface.
pub fn on_surface(collider: &MeshCollider, p: V3, tol: f64) -> bool {
    length(sub(collider.closest(p), p)) <= tol
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::datagen::antipodal::between_fingers;
    use crate::datagen::assets::builtin_assets;

    #[test]
    fn the_library_is_in_acronyms_layout_and_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let assets = builtin_assets();
        let cfg = AntipodalConfig {
            candidates: 800,
            max_grasps: 30,
            ..AntipodalConfig::default()
        };
        let lib = write_library(dir.path(), &assets, &cfg, 1).unwrap();
        assert_eq!(lib.len(), assets.len());
        let mut hits = 0;
        let mut total = 0;
        for (asset, obj) in assets.iter().zip(&lib) {
            let f = hdf5_pure::File::open(&obj.h5).unwrap();
            let n = obj.grasps.len() as u64;
            let t = f.dataset("grasps/transforms").unwrap();
            assert_eq!(t.shape().unwrap(), vec![n, 4, 4]);
            let m = t.read_f64().unwrap();
            assert_eq!(
                m[..16],
                obj.grasps[0]
                    .pose
                    .m
                    .iter()
                    .flatten()
                    .copied()
                    .collect::<Vec<_>>()[..]
            );
            let ok = f
                .dataset("grasps/qualities/flex/object_in_gripper")
                .unwrap();
            assert_eq!(ok.read_i64().unwrap(), vec![1; n as usize]);
            assert_eq!(
                f.dataset("grasps/points").unwrap().shape().unwrap(),
                vec![n, 3]
            );
            let sampled = f
                .dataset("grasps/sampled_idxs")
                .unwrap()
                .read_i64()
                .unwrap();
            assert!(!sampled.is_empty() && sampled.iter().all(|&i| (i as u64) < n));
            assert_eq!(
                f.dataset("gripper/type").unwrap().read_string().unwrap(),
                vec!["panda"]
            );
            assert_eq!(
                f.dataset("gripper/configuration")
                    .unwrap()
                    .read_f64()
                    .unwrap(),
                vec![0.04]
            );
            let file = f.dataset("object/file").unwrap().read_string().unwrap();
            assert_eq!(
                file,
                vec![format!("meshes/{}/{}.obj", asset.category, asset.id)]
            );
            assert!(dir.path().join(&file[0]).is_file());
            // Grasp points: on the mesh (centroid frame), and inside the finger box or fallback.
            let col = asset.mesh.collider().unwrap();
            let c = asset.mesh.centroid();
            for (g, (p, hit)) in obj.grasps.iter().zip(&obj.points) {
                let p_obj = add(*p, c);
                assert!(
                    on_surface(&col, p_obj, 1e-4),
                    "{}: point off the mesh",
                    asset.category
                );
                if *hit {
                    assert!(between_fingers(g.pose.inverse().apply(p_obj), cfg.stroke));
                    hits += 1;
                }
                total += 1;
            }
            for &g in &obj.sampled {
                let name = format!(
                    "synthetic__{}__{}__{g}__openai.json",
                    asset.category,
                    asset.object_id()
                );
                let a: serde_json::Value = serde_json::from_str(
                    &std::fs::read_to_string(dir.path().join("annotations").join(name)).unwrap(),
                )
                .unwrap();
                assert_eq!(a["grasp_id"], g);
                assert_eq!(
                    a["grasp_description"],
                    asset.grasp_descriptions[obj.grasps[g].part]
                );
            }
        }
        assert!(
            hits * 2 > total,
            "the ray finds most grasp points ({hits} of {total})"
        );
        // Same seed, same bytes.
        let again = tempfile::tempdir().unwrap();
        write_library(again.path(), &assets, &cfg, 1).unwrap();
        for obj in &lib {
            let rel = obj.h5.strip_prefix(dir.path()).unwrap();
            assert_eq!(
                std::fs::read(&obj.h5).unwrap(),
                std::fs::read(again.path().join(rel)).unwrap()
            );
        }
    }
}
