//! Observations of a composed scene (§5.6) and their HDF5 file (§3.7): each view rendered
//! (RGB, z-depth, node ids), the depth back-projected at integer pixel indices as the reference
//! does, the ids re-indexed to the 1-based `seg` of the visible nodes, and every visible grasp
//! moved to the camera frame with its point and pixel.

use super::render::{DrawCamera, DrawLights, DrawMesh, Frame, Renderer, ShadowRegion};
use super::scene::{NodeKind, Scene, SceneAnnotation};
use crate::geometry::{Camera, Grasp, Transform};
use crate::{DataError, Result};

/// Scales pyrender's radiometric light intensities to our Lambert shader's exposure (images are
/// validated statistically, not against pyrender's pixels).
const EXPOSURE: f32 = 0.1;
/// pyrender's camera point light (§5.6).
const CAMERA_LIGHT: f32 = 2.0;
/// h5py's `compression="gzip"` level, as the reference writes.
const GZIP_LEVEL: u32 = 4;
const ZNEAR: f64 = 0.05;
const ZFAR: f64 = 100.0;

/// One obs of a view: an annotated grasp in the camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsRecord {
    pub grasp_pose: Transform<Camera, Grasp>,
    pub grasp_point: [f64; 3],
    pub grasp_point_px: [f64; 2],
    /// The `annot` YAML.
    pub annot: String,
}

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewObservation {
    pub frame: Frame,
    /// `H x W x 3` back-projected depth, OpenCV camera frame.
    pub xyz: Vec<f32>,
    /// 1-based into `object_names`, 0 = nothing.
    pub seg: Vec<u32>,
    pub object_names: Vec<String>,
    pub obs: Vec<ObsRecord>,
}

/// The node meshes of `scene` for the renderer; node `i` gets id `i + 1`.
pub fn draw_meshes(scene: &Scene) -> Vec<DrawMesh> {
    scene
        .nodes
        .iter()
        .enumerate()
        .map(|(i, n)| DrawMesh {
            positions: n.mesh.vertices.clone(),
            triangles: n.mesh.triangles.clone(),
            colors: n
                .mesh
                .triangle_part
                .iter()
                .map(|&p| n.part_colors.get(p).copied().unwrap_or([0.5; 3]))
                .collect(),
            id: i as u32 + 1,
        })
        .collect()
}

/// The table and the objects: the geometry whose shadows are drawn.
pub fn shadow_region(scene: &Scene) -> ShadowRegion {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for n in scene
        .nodes
        .iter()
        .filter(|n| matches!(n.kind, NodeKind::Support | NodeKind::Object(_)))
    {
        let (a, b) = n.mesh.bounds();
        for k in 0..3 {
            lo[k] = lo[k].min(a[k]);
            hi[k] = hi[k].max(b[k]);
        }
    }
    // Down to the floor, so that the table's shadow lands on it.
    let lo = [lo[0], lo[1], lo[2].min(0.0)];
    let centre = std::array::from_fn(|k| 0.5 * (lo[k] + hi[k]));
    ShadowRegion {
        centre,
        radius: 0.5 * crate::vec3::length(crate::vec3::sub(hi, lo)) + 0.05,
    }
}

/// A YAML string scalar, single-quoted.
fn yaml_str(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// The `annot` YAML of an annotation (`yaml.dump` of its six keys, sorted).
pub fn annot_yaml(a: &SceneAnnotation) -> String {
    format!(
        "annotation_id: {}\ngrasp_description: {}\ngrasp_id: {}\nobject_category: {}\n\
         object_description: {}\nobject_id: {}\n",
        yaml_str(&a.annot_id),
        yaml_str(&a.grasp_description),
        a.grasp_id,
        yaml_str(&a.category),
        yaml_str(&a.object_description),
        yaml_str(&a.object_id),
    )
}

/// Renders every view of `scene` (the scene is loaded into `renderer` first).
pub fn observe(renderer: &mut Renderer, scene: &Scene) -> Result<Vec<ViewObservation>> {
    renderer.load(&draw_meshes(scene), Some(shadow_region(scene)))?;
    let l = &scene.light;
    let lights = DrawLights {
        towards_light: l.direction,
        directional: l
            .color
            .map(|c| (c / 255.0) as f32 * l.intensity as f32 * EXPOSURE),
        camera_point: CAMERA_LIGHT * EXPOSURE,
    };
    let mut out = Vec::with_capacity(scene.views.len());
    for view in &scene.views {
        let k = &view.intrinsics;
        let camera = DrawCamera {
            world_from_camera: view.world_from_camera.m,
            fx: k.k[0][0],
            fy: k.k[1][1],
            cx: k.k[0][2],
            cy: k.k[1][2],
            znear: ZNEAR,
            zfar: ZFAR,
        };
        let frame = renderer.render(&camera, &lights)?;
        let (w, h) = (frame.width, frame.height);
        let mut xyz = Vec::with_capacity(w * h * 3);
        for v in 0..h {
            for u in 0..w {
                let d = frame.depth[v * w + u];
                if d > 0.0 {
                    xyz.extend(k.back_project(u as f64, v as f64, d).map(|c| c as f32));
                } else {
                    xyz.extend([0.0f32; 3]);
                }
            }
        }
        // Re-index the visible node ids, in node order, 1-based.
        let mut seen = vec![false; scene.nodes.len() + 1];
        for &id in &frame.ids {
            if let Some(s) = seen.get_mut(id as usize) {
                *s = true;
            }
        }
        let mut remap = vec![0u32; seen.len()];
        let mut object_names = Vec::new();
        for (id, _) in seen.iter().enumerate().skip(1).filter(|(_, s)| **s) {
            object_names.push(scene.nodes[id - 1].name.clone());
            remap[id] = object_names.len() as u32;
        }
        let seg = frame
            .ids
            .iter()
            .map(|&id| remap.get(id as usize).copied().unwrap_or(0))
            .collect();
        let camera_from_world = view.world_from_camera.inverse();
        let obs = view
            .annotations
            .iter()
            .map(|&i| {
                let a = &scene.annotations[i];
                let p = camera_from_world.apply(a.point);
                let px = k.project(p, 0.0).ok_or_else(|| {
                    DataError::Datagen(format!(
                        "scene {}: grasp point of {} behind the camera",
                        scene.scene_id, a.annot_id
                    ))
                })?;
                Ok(ObsRecord {
                    grasp_pose: camera_from_world.compose(&a.grasp),
                    grasp_point: p,
                    grasp_point_px: px,
                    annot: annot_yaml(a),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        out.push(ViewObservation {
            frame,
            xyz,
            seg,
            object_names,
            obs,
        });
    }
    Ok(out)
}

fn flat4(m: [[f64; 4]; 4]) -> Vec<f64> {
    m.iter().flatten().copied().collect()
}

/// The observation HDF5 of §3.7: every array gzip-compressed, `rgb` with the HDF5 image
/// attributes, `object_names` and `annot` as variable-length UTF-8 strings.
pub fn observation_hdf5(scene: &Scene, views: &[ViewObservation]) -> Result<Vec<u8>> {
    use hdf5_pure::AttrValue;
    let mut file = hdf5_pure::FileBuilder::new();
    for (i, (view, o)) in scene.views.iter().zip(views).enumerate() {
        let (w, h) = (o.frame.width as u64, o.frame.height as u64);
        let mut g = file.create_group(&format!("view_{i}"));
        let chunk3 = [h.min(64), w, 3];
        g.create_dataset("rgb")
            .with_u8_data(&o.frame.rgb)
            .with_shape(&[h, w, 3])
            .with_chunks(&chunk3)
            .with_deflate(GZIP_LEVEL)
            .set_attr("CLASS", AttrValue::AsciiString("IMAGE".into()))
            .set_attr("IMAGE_VERSION", AttrValue::AsciiString("1.2".into()))
            .set_attr(
                "IMAGE_SUBCLASS",
                AttrValue::AsciiString("IMAGE_TRUECOLOR".into()),
            )
            .set_attr(
                "INTERLACE_MODE",
                AttrValue::AsciiString("INTERLACE_PIXEL".into()),
            );
        g.create_dataset("xyz")
            .with_f32_data(&o.xyz)
            .with_shape(&[h, w, 3])
            .with_chunks(&chunk3)
            .with_deflate(GZIP_LEVEL);
        g.create_dataset("seg")
            .with_u32_data(&o.seg)
            .with_shape(&[h, w])
            .with_chunks(&[h.min(64), w])
            .with_deflate(GZIP_LEVEL);
        let names: Vec<&str> = o.object_names.iter().map(String::as_str).collect();
        g.create_dataset("object_names").with_vlen_strings(&names);
        g.create_dataset("view_pose")
            .with_f64_data(&flat4(view.world_from_camera.m))
            .with_shape(&[4, 4])
            .with_chunks(&[4, 4])
            .with_deflate(GZIP_LEVEL);
        let k: Vec<f64> = view.intrinsics.k.iter().flatten().copied().collect();
        g.create_dataset("cam_params")
            .with_f64_data(&k)
            .with_shape(&[3, 3])
            .with_chunks(&[3, 3])
            .with_deflate(GZIP_LEVEL);
        for (j, ob) in o.obs.iter().enumerate() {
            let mut og = g.create_group(&format!("obs_{j}"));
            og.create_dataset("grasp_pose")
                .with_f64_data(&flat4(ob.grasp_pose.m))
                .with_shape(&[4, 4])
                .with_chunks(&[4, 4])
                .with_deflate(GZIP_LEVEL);
            og.create_dataset("grasp_point")
                .with_f64_data(&ob.grasp_point)
                .with_shape(&[3])
                .with_chunks(&[3])
                .with_deflate(GZIP_LEVEL);
            og.create_dataset("grasp_point_px")
                .with_f64_data(&ob.grasp_point_px)
                .with_shape(&[2])
                .with_chunks(&[2])
                .with_deflate(GZIP_LEVEL);
            og.create_dataset("annot")
                .with_vlen_strings(&[ob.annot.as_str()])
                .with_shape(&[]);
            g.add_group(og.finish());
        }
        file.add_group(g.finish());
    }
    file.finish().map_err(|e| {
        DataError::Datagen(format!(
            "scene {}: cannot encode the observation HDF5: {e}",
            scene.scene_id
        ))
    })
}
