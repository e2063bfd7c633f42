//! Reading a processed asset library (§3.2) into scene assets: `grasps/<Category>_<objId>.h5`
//! (ACRONYM's file with `grasps/points` in the centroid frame; without them the annotated grasps'
//! points are found by the §5.1 ray), the
//! mesh its `object/file` names (Wavefront OBJ, one part per `g` group, scaled by
//! `object/scale`), and the annotations (§3.3, every `annotations/*.json`) that say which grasps
//! scenes use and how they are described. `Table` assets are supports, not objects, and are
//! skipped (scenes use their own table). `tasks.json` (§3.4) is read by [`read_tasks`].

use std::path::Path;

use super::acronym::grasp_point;
use super::antipodal::ObjectFromGrasp;
use super::mesh::PartMesh;
use super::pipeline::{TaskGrasp, Tasks};
use super::scene::{AssetAnnotation, SceneAsset};
use crate::vec3::add;
use crate::{DataError, Result};

fn bad(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::Dataset {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// A Wavefront OBJ's triangles, faces fanned, one part per `g` (or `o`) group; texture and
/// normal indices are ignored, negative (relative) indices resolved.
pub fn parse_obj(text: &str, path: &Path) -> Result<PartMesh> {
    let mut mesh = PartMesh::default();
    let mut part: Option<usize> = None;
    for (n, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it.take(3).filter_map(|x| x.parse().ok()).collect();
                if c.len() != 3 || c.iter().any(|x| !x.is_finite()) {
                    return Err(bad(path, format!("line {}: bad vertex {line:?}", n + 1)));
                }
                mesh.vertices.push([c[0], c[1], c[2]]);
            }
            Some("g") | Some("o") => {
                let name = it.collect::<Vec<_>>().join(" ");
                let name = if name.is_empty() {
                    "default".into()
                } else {
                    name
                };
                part = Some(match mesh.parts.iter().position(|p| *p == name) {
                    Some(i) => i,
                    None => {
                        mesh.parts.push(name);
                        mesh.parts.len() - 1
                    }
                });
            }
            Some("f") => {
                let nv = mesh.vertices.len() as i64;
                let idx = it
                    .map(|t| {
                        let i: i64 = t.split('/').next().unwrap_or("").parse().map_err(|_| {
                            bad(path, format!("line {}: bad face index {t:?}", n + 1))
                        })?;
                        let k = if i < 0 { nv + i } else { i - 1 };
                        if k < 0 || k >= nv {
                            return Err(bad(
                                path,
                                format!("line {}: face index {i} of {nv} vertices", n + 1),
                            ));
                        }
                        Ok(k as u32)
                    })
                    .collect::<Result<Vec<u32>>>()?;
                if idx.len() < 3 {
                    return Err(bad(
                        path,
                        format!("line {}: a face of {} vertices", n + 1, idx.len()),
                    ));
                }
                let p = *part.get_or_insert_with(|| {
                    mesh.parts.push("default".into());
                    mesh.parts.len() - 1
                });
                for k in 1..idx.len() - 1 {
                    mesh.triangles.push([idx[0], idx[k], idx[k + 1]]);
                    mesh.triangle_part.push(p);
                }
            }
            _ => {}
        }
    }
    if mesh.triangles.is_empty() {
        return Err(bad(path, "no faces"));
    }
    Ok(mesh)
}

/// One annotation file's fields that scenes use.
struct AnnotationFile {
    category: String,
    object_id: String,
    grasp_id: usize,
    grasp_description: String,
    object_description: String,
}

fn read_annotations(dir: &Path) -> Result<Vec<AnnotationFile>> {
    let mut files: Vec<_> = match std::fs::read_dir(dir) {
        Ok(r) => r
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "json"))
            .collect(),
        Err(e) => return Err(bad(dir, format!("cannot list the annotations: {e}"))),
    };
    files.sort();
    files
        .iter()
        .map(|p| {
            let text = std::fs::read_to_string(p).map_err(|e| bad(p, e))?;
            let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(p, e))?;
            let s = |ptr: &str| {
                v.pointer(ptr)
                    .and_then(|x| x.as_str())
                    .map(str::to_string)
                    .ok_or_else(|| bad(p, format!("no string at {ptr}")))
            };
            Ok(AnnotationFile {
                category: s("/obj/object_category")?,
                object_id: s("/obj/object_id")?,
                grasp_id: v
                    .get("grasp_id")
                    .and_then(|x| x.as_u64())
                    .ok_or_else(|| bad(p, "no integer grasp_id"))?
                    as usize,
                grasp_description: s("/grasp_description")?,
                object_description: s("/obj_description").unwrap_or_default(),
            })
        })
        .collect()
}

/// The annotated objects of the library under `root`, in file-name order.
pub fn read_library(root: &Path) -> Result<Vec<SceneAsset>> {
    let grasp_dir = root.join("grasps");
    let mut h5s: Vec<_> = std::fs::read_dir(&grasp_dir)
        .map_err(|e| bad(&grasp_dir, format!("cannot list the grasp files: {e}")))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "h5"))
        .collect();
    h5s.sort();
    let annotations = read_annotations(&root.join("annotations"))?;
    let mut out = Vec::new();
    for h5 in &h5s {
        let stem = h5
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some((category, object_id)) = stem.split_once('_') else {
            return Err(bad(h5, "the name is not <Category>_<objId>.h5"));
        };
        if category == "Table" {
            continue;
        }
        let ours: Vec<&AnnotationFile> = annotations
            .iter()
            .filter(|a| a.category == category && a.object_id == object_id)
            .collect();
        if ours.is_empty() {
            continue;
        }
        let file = hdf5_pure::File::open(h5).map_err(|e| bad(h5, e))?;
        let read = |name: &str| {
            file.dataset(name)
                .map_err(|e| bad(h5, format!("{name}: {e}")))
        };
        let transforms = read("grasps/transforms")?
            .read_f64()
            .map_err(|e| bad(h5, format!("grasps/transforms: {e}")))?;
        // `grasps/points` is what preprocessing adds; a plain ACRONYM file has none, and the
        // points of its annotated grasps are then found here (§5.1 step 2).
        let points = match file.dataset("grasps/points") {
            Ok(d) => Some(
                d.read_f64()
                    .map_err(|e| bad(h5, format!("grasps/points: {e}")))?,
            ),
            Err(_) => None,
        };
        let mesh_file = read("object/file")?
            .read_string()
            .map_err(|e| bad(h5, format!("object/file: {e}")))?
            .into_iter()
            .next()
            .ok_or_else(|| bad(h5, "object/file is empty"))?;
        let scale = read("object/scale")?
            .read_f64()
            .map_err(|e| bad(h5, format!("object/scale: {e}")))?
            .first()
            .copied()
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| bad(h5, "object/scale is not a positive number"))?;
        let n = transforms.len() / 16;
        let points_ok = points.as_ref().is_none_or(|p| p.len() == 3 * n);
        if transforms.len() != 16 * n || !points_ok {
            return Err(bad(
                h5,
                format!(
                    "grasps/transforms has {} values and grasps/points {}, not N x 16 and N x 3",
                    transforms.len(),
                    points.as_ref().map_or(0, Vec::len)
                ),
            ));
        }
        let mesh_path = root.join(&mesh_file);
        let text = std::fs::read_to_string(&mesh_path).map_err(|e| bad(&mesh_path, e))?;
        let mut mesh = parse_obj(&text, &mesh_path)?;
        for v in &mut mesh.vertices {
            *v = v.map(|c| c * scale);
        }
        let centroid = mesh.centroid();
        let collider = match points {
            Some(_) => None,
            None => Some(mesh.collider()?),
        };
        let mut anns = Vec::new();
        for a in ours {
            if a.grasp_id >= n {
                return Err(bad(
                    h5,
                    format!("annotation of grasp {} of {n}", a.grasp_id),
                ));
            }
            let m: [[f64; 4]; 4] = std::array::from_fn(|i| {
                std::array::from_fn(|j| transforms[16 * a.grasp_id + 4 * i + j])
            });
            let pose = ObjectFromGrasp::from_matrix(m)
                .map_err(|e| bad(h5, format!("grasp {}: {e}", a.grasp_id)))?;
            let point = match (&points, &collider) {
                (Some(points), _) => {
                    let p = [0, 1, 2].map(|k| points[3 * a.grasp_id + k]);
                    if p.iter().any(|c| !c.is_finite()) {
                        tracing::warn!(file = %h5.display(), grasp = a.grasp_id, "annotated grasp without a grasp point (unsuccessful); skipped");
                        continue;
                    }
                    add(p, centroid)
                }
                (None, Some(c)) => grasp_point(c, &pose).0,
                (None, None) => continue,
            };
            anns.push(AssetAnnotation {
                grasp_id: a.grasp_id,
                pose,
                point,
                grasp_description: a.grasp_description.clone(),
                object_description: a.object_description.clone(),
            });
        }
        anns.sort_by_key(|a| a.grasp_id);
        if !anns.is_empty() {
            out.push(SceneAsset {
                category: category.to_string(),
                object_id: object_id.to_string(),
                mesh,
                annotations: anns,
            });
        }
    }
    if out.is_empty() {
        return Err(bad(
            root,
            "no annotated object in the library (grasps/*.h5 + annotations/*.json)",
        ));
    }
    Ok(out)
}

/// `tasks.json` (§3.4): per category, each grasp's `info.natural_language` and `tasks[*].text`,
/// grasps in key order.
pub fn read_tasks(path: &Path) -> Result<Tasks> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(path, e))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(path, e))?;
    let root = v
        .as_object()
        .ok_or_else(|| bad(path, "not a JSON object"))?;
    let mut out = Tasks::new();
    for (category, grasps) in root {
        let grasps = grasps
            .as_object()
            .ok_or_else(|| bad(path, format!("{category}: not an object of grasps")))?;
        let mut list = Vec::new();
        for (key, g) in grasps {
            let description = g
                .pointer("/info/natural_language")
                .and_then(|d| d.as_str())
                .ok_or_else(|| bad(path, format!("{category}/{key}: no info.natural_language")))?;
            let tasks = g
                .get("tasks")
                .and_then(|t| t.as_array())
                .map(|t| {
                    t.iter()
                        .filter_map(|x| x.get("text").and_then(|s| s.as_str()).map(str::to_string))
                        .collect()
                })
                .unwrap_or_default();
            list.push(TaskGrasp {
                key: key.clone(),
                description: description.to_string(),
                tasks,
            });
        }
        out.insert(category.clone(), list);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obj_faces_are_fanned_into_parts_and_bad_indices_are_named() {
        let obj = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\ng top\nf 1/1/1 2/2/2 3/3/3 4/4/4\ng side\nf -4 -3 -2\n";
        let m = parse_obj(obj, Path::new("x.obj")).unwrap();
        assert_eq!(m.parts, vec!["top", "side"]);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
        assert_eq!(m.triangle_part, vec![0, 0, 1]);
        let e = parse_obj("v 0 0 0\nf 1 2 3\n", Path::new("y.obj")).unwrap_err();
        assert!(
            e.to_string().contains("y.obj") && e.to_string().contains("face index 2"),
            "{e}"
        );
    }
}
