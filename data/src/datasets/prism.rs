//! PRISM in its Hugging Face layout (§3.7-§3.10, §4.1): `train.csv` / `test.csv` (one row per
//! sample) and `PRISM-train/*.tar`, `PRISM-test/*.tar` holding `<scene_id>.hdf5` scenes. Scenes
//! are read straight from the tars through a [`TarIndex`]; a scene is parsed in memory and only
//! the view a sample needs is decoded.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::datasets::tar_index::TarIndex;
use crate::datasets::{SampleError, PROMPT_PREFIX};
use crate::points::{graspmolmo_target, point_xml, Point};
use crate::{CameraFromGrasp, DataError, Intrinsics, PointCloud, Result, RgbImage};

/// The CSV columns, in their order (§3.8).
pub const CSV_COLUMNS: [&str; 7] = [
    "scene_path",
    "scene_id",
    "view_id",
    "obs_id",
    "task",
    "original_grasp_desc",
    "matching_grasp_desc",
];

/// The evaluation cloud keeps points with 0 < z < this (metres, §4.1).
pub const FAR_CLIP: f64 = 1.1;

/// The tar folders of the repository.
pub const TAR_DIRS: [&str; 2] = ["PRISM-train", "PRISM-test"];

/// Which CSV.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "train" => Some(Split::Train),
            "test" => Some(Split::Test),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

/// One CSV row: a sample (task, and the obs whose grasp accomplishes it).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PrismRow {
    /// 0-based row index (the sample id of the packaged data).
    pub row: usize,
    pub scene_path: String,
    pub scene_id: String,
    pub view_id: String,
    pub obs_id: String,
    pub task: String,
    pub original_grasp_desc: String,
    pub matching_grasp_desc: String,
}

impl PrismRow {
    /// The user prompt of the sample.
    pub fn prompt(&self) -> String {
        format!("{PROMPT_PREFIX}{}", self.task)
    }
}

/// The grasp annotation of an obs (its `annot` YAML).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct Annotation {
    pub annotation_id: String,
    pub grasp_description: String,
    pub object_description: String,
    pub object_category: String,
    pub object_id: String,
    pub grasp_id: Option<i64>,
}

/// One visible annotated grasp of a view.
#[derive(Debug, Clone, PartialEq)]
pub struct PrismObs {
    pub obs_id: String,
    /// Camera frame, ACRONYM convention.
    pub grasp: CameraFromGrasp,
    pub grasp_point: [f64; 3],
    /// Projection of `grasp_point` (unrounded, not clipped).
    pub grasp_point_px: [f64; 2],
    pub annotation: Annotation,
}

/// One rendered view of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct PrismView {
    pub view_id: String,
    pub rgb: RgbImage,
    /// Back-projected depth, row-major (H x W), OpenCV camera frame; (0, 0, 0) where no depth.
    pub xyz: Vec<[f32; 3]>,
    pub intrinsics: Intrinsics,
    /// T_world_cv.
    pub world_from_camera: [[f64; 4]; 4],
    pub object_names: Vec<String>,
    /// `obs_0 .. obs_{n-1}`, in numeric order.
    pub obs: Vec<PrismObs>,
}

impl PrismView {
    /// The evaluation cloud: `xyz` row-major, keeping 0 < z < `far_clip` (with pixels).
    pub fn cloud(&self, far_clip: f64) -> PointCloud {
        let w = self.rgb.width;
        let mut cloud = PointCloud::default();
        for (i, p) in self.xyz.iter().enumerate() {
            let z = p[2] as f64;
            if z > 0.0 && z < far_clip {
                cloud.points.push([p[0] as f64, p[1] as f64, z]);
                cloud.pixels.push([(i % w) as u32, (i / w) as u32]);
            }
        }
        cloud
    }

    /// The candidates of the view: every obs's grasp, in obs order.
    pub fn candidates(&self) -> Vec<CameraFromGrasp> {
        self.obs.iter().map(|o| o.grasp).collect()
    }

    /// The position of `obs_id` among the candidates.
    pub fn obs_index(&self, obs_id: &str) -> Option<usize> {
        self.obs.iter().position(|o| o.obs_id == obs_id)
    }
}

/// The PRISM repository root: its CSVs and the index of its tar shards.
#[derive(Debug)]
pub struct Prism {
    pub root: PathBuf,
    pub index: TarIndex,
}

/// The numeric part of `prefix_<n>` names.
fn numbered(name: &str, prefix: &str) -> Option<usize> {
    name.strip_prefix(prefix)?.parse().ok()
}

impl Prism {
    /// Opens a repository root and indexes its tars (cached, see [`TarIndex`]).
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                reason: "is not a folder (the allenai/PRISM repository root holds train.csv, \
                         test.csv, PRISM-train/ and PRISM-test/)"
                    .into(),
            });
        }
        Ok(Self {
            root: root.to_path_buf(),
            index: TarIndex::open(root, &TAR_DIRS)?,
        })
    }

    /// The CSV of a split.
    pub fn csv_path(&self, split: Split) -> PathBuf {
        self.root.join(format!("{}.csv", split.name()))
    }

    /// The rows of a split's CSV, in file order. Errors name the file, and the column or line.
    pub fn rows(&self, split: Split) -> Result<Vec<PrismRow>> {
        read_rows(&self.csv_path(split))
    }

    /// The scene of a CSV row's `scene_path`, parsed from its tar.
    pub fn scene(&self, scene_path: &str) -> std::result::Result<PrismScene, SampleError> {
        let member = self
            .index
            .get(scene_path)
            .ok_or_else(|| SampleError::MissingScene {
                scene_path: scene_path.to_string(),
            })?;
        let label = format!("{}:{scene_path}", member.tar.display());
        let bytes = self
            .index
            .read(member)
            .map_err(|e| SampleError::CorruptHdf5 {
                path: label.clone(),
                reason: e.to_string(),
            })?;
        PrismScene::from_bytes(bytes, label)
    }
}

/// Reads a PRISM CSV (§3.8): a header naming at least [`CSV_COLUMNS`], then one row per sample.
pub fn read_rows(path: &Path) -> Result<Vec<PrismRow>> {
    let bad = |reason: String| DataError::Dataset {
        path: path.to_path_buf(),
        reason,
    };
    if !path.is_file() {
        return Err(bad(
            "does not exist (a PRISM folder holds train.csv and test.csv, as in allenai/PRISM)"
                .into(),
        ));
    }
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_path(path)
        .map_err(|e| bad(e.to_string()))?;
    let header = reader.headers().map_err(|e| bad(e.to_string()))?.clone();
    let mut col = HashMap::new();
    for name in CSV_COLUMNS {
        let i = header
            .iter()
            .position(|h| h.trim_start_matches('\u{feff}') == name);
        match i {
            Some(i) => {
                col.insert(name, i);
            }
            None => {
                return Err(bad(format!(
                    "has no column {name:?} (columns: {}; expected {})",
                    header.iter().collect::<Vec<_>>().join(", "),
                    CSV_COLUMNS.join(", ")
                )))
            }
        }
    }
    let mut rows = Vec::new();
    for (row, record) in reader.records().enumerate() {
        let record = record.map_err(|e| bad(format!("row {row}: {e}")))?;
        let get = |name: &str| record.get(col[name]).unwrap_or("").to_string();
        rows.push(PrismRow {
            row,
            scene_path: get("scene_path"),
            scene_id: get("scene_id"),
            view_id: get("view_id"),
            obs_id: get("obs_id"),
            task: get("task"),
            original_grasp_desc: get("original_grasp_desc"),
            matching_grasp_desc: get("matching_grasp_desc"),
        });
    }
    Ok(rows)
}

/// A scene (§3.7), parsed in memory.
pub struct PrismScene {
    /// `tar:member`, for messages.
    pub label: String,
    file: hdf5_pure::File,
}

impl std::fmt::Debug for PrismScene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PrismScene({})", self.label)
    }
}

/// Runs a reader of the HDF5 library, turning a panic on malformed input into an error.
fn guarded<T>(
    label: &str,
    f: impl FnOnce() -> std::result::Result<T, SampleError>,
) -> std::result::Result<T, SampleError> {
    super::third_party(f).unwrap_or_else(|panic| {
        Err(SampleError::CorruptHdf5 {
            path: label.to_string(),
            reason: format!("the HDF5 reader failed on malformed data ({panic})"),
        })
    })
}

impl PrismScene {
    /// Parses the bytes of a `<scene_id>.hdf5`; `label` names it in errors.
    pub fn from_bytes(bytes: Vec<u8>, label: String) -> std::result::Result<Self, SampleError> {
        let l = label.clone();
        guarded(&label, move || {
            let file =
                hdf5_pure::File::from_bytes(bytes).map_err(|e| SampleError::CorruptHdf5 {
                    path: l.clone(),
                    reason: e.to_string(),
                })?;
            Ok(Self { label: l, file })
        })
    }

    /// The scene's view groups (`view_<i>`), in numeric order.
    pub fn view_ids(&self) -> std::result::Result<Vec<String>, SampleError> {
        guarded(&self.label, || {
            let mut names = self.file.root().groups().map_err(|e| self.corrupt(e))?;
            names.retain(|n| numbered(n, "view_").is_some());
            names.sort_by_key(|n| numbered(n, "view_"));
            Ok(names)
        })
    }

    fn corrupt(&self, e: impl std::fmt::Display) -> SampleError {
        SampleError::CorruptHdf5 {
            path: self.label.clone(),
            reason: e.to_string(),
        }
    }

    fn dataset(&self, path: &str) -> std::result::Result<hdf5_pure::Dataset, SampleError> {
        self.file.dataset(path).map_err(|e| {
            let text = e.to_string();
            if text.contains("not found") || text.contains("NotFound") || text.contains("no ") {
                SampleError::Missing {
                    path: self.label.clone(),
                    what: path.to_string(),
                }
            } else {
                self.corrupt(format!("{path}: {text}"))
            }
        })
    }

    /// Checks a dataset's shape, naming it.
    fn shaped(
        &self,
        path: &str,
        want: &[Option<u64>],
    ) -> std::result::Result<(hdf5_pure::Dataset, Vec<u64>), SampleError> {
        let d = self.dataset(path)?;
        let shape = d
            .shape()
            .map_err(|e| self.corrupt(format!("{path}: {e}")))?;
        let ok = shape.len() == want.len()
            && shape
                .iter()
                .zip(want)
                .all(|(s, w)| w.is_none_or(|w| w == *s));
        if !ok {
            return Err(SampleError::BadView {
                path: self.label.clone(),
                reason: format!("{path} has shape {shape:?}, expected {want:?}"),
            });
        }
        Ok((d, shape))
    }

    fn f64s(&self, path: &str, want: &[Option<u64>]) -> std::result::Result<Vec<f64>, SampleError> {
        let (d, shape) = self.shaped(path, want)?;
        let v = d
            .read_f64()
            .map_err(|e| self.corrupt(format!("{path}: {e}")))?;
        self.whole(path, &shape, v)
    }

    /// `values` if there are as many as `shape` holds, else an error naming the dataset.
    fn whole<T>(
        &self,
        path: &str,
        shape: &[u64],
        values: Vec<T>,
    ) -> std::result::Result<Vec<T>, SampleError> {
        let n = shape.iter().try_fold(1u64, |n, &d| n.checked_mul(d));
        if n != Some(values.len() as u64) {
            return Err(self.corrupt(format!(
                "{path}: {} values for shape {shape:?}",
                values.len()
            )));
        }
        Ok(values)
    }

    /// One view with its obs; errors name the dataset at fault.
    pub fn view(&self, view_id: &str) -> std::result::Result<PrismView, SampleError> {
        guarded(&self.label, || self.read_view(view_id))
    }

    fn read_view(&self, view_id: &str) -> std::result::Result<PrismView, SampleError> {
        // Listing the root tells a corrupt file (it fails) from a missing view.
        if !self.view_ids()?.iter().any(|v| v == view_id) {
            return Err(SampleError::Missing {
                path: self.label.clone(),
                what: view_id.to_string(),
            });
        }
        let group = self
            .file
            .group(view_id)
            .map_err(|e| self.corrupt(format!("{view_id}: {e}")))?;
        let p = |name: &str| format!("{view_id}/{name}");
        let (rgb_d, shape) = self.shaped(&p("rgb"), &[None, None, Some(3)])?;
        let (h, w) = (shape[0] as usize, shape[1] as usize);
        let rgb = rgb_d
            .read_u8()
            .map_err(|e| self.corrupt(format!("{}: {e}", p("rgb"))))?;
        let rgb = RgbImage::from_raw(w, h, rgb).map_err(|e| SampleError::BadView {
            path: self.label.clone(),
            reason: format!("{}: {e}", p("rgb")),
        })?;
        let (xyz_d, xyz_shape) =
            self.shaped(&p("xyz"), &[Some(h as u64), Some(w as u64), Some(3)])?;
        let flat = xyz_d
            .read_f32()
            .map_err(|e| self.corrupt(format!("{}: {e}", p("xyz"))))?;
        let flat = self.whole(&p("xyz"), &xyz_shape, flat)?;
        let xyz: Vec<[f32; 3]> = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let k = self.f64s(&p("cam_params"), &[Some(3), Some(3)])?;
        let intrinsics =
            Intrinsics::from_k([[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]])
                .map_err(|e| SampleError::BadView {
                    path: self.label.clone(),
                    reason: format!("{}: {e}", p("cam_params")),
                })?;
        let vp = self.f64s(&p("view_pose"), &[Some(4), Some(4)])?;
        let world_from_camera = mat4(&vp);
        let object_names = self.object_names(view_id)?;
        let obs_names = self.obs_names(view_id, &group)?;
        let mut obs = Vec::with_capacity(obs_names.len());
        for name in obs_names {
            let q = |d: &str| format!("{view_id}/{name}/{d}");
            let pose = self.f64s(&q("grasp_pose"), &[Some(4), Some(4)])?;
            let gp = self.f64s(&q("grasp_point"), &[Some(3)])?;
            let px = self.f64s(&q("grasp_point_px"), &[Some(2)])?;
            let annotation = self.annotation(&q("annot"))?;
            obs.push(PrismObs {
                obs_id: name,
                grasp: CameraFromGrasp::from_matrix_unchecked(mat4(&pose)),
                grasp_point: [gp[0], gp[1], gp[2]],
                grasp_point_px: [px[0], px[1]],
                annotation,
            });
        }
        Ok(PrismView {
            view_id: view_id.to_string(),
            rgb,
            xyz,
            intrinsics,
            world_from_camera,
            object_names,
            obs,
        })
    }
}

impl PrismScene {
    /// A view's `object_names` (empty when the dataset is absent).
    fn object_names(&self, view_id: &str) -> std::result::Result<Vec<String>, SampleError> {
        let path = format!("{view_id}/object_names");
        match self.file.dataset(&path) {
            Ok(d) => d
                .read_string()
                .map_err(|e| self.corrupt(format!("{path}: {e}"))),
            Err(_) => Ok(vec![]),
        }
    }

    /// A view's obs groups, checked to be `obs_0 .. obs_{n-1}`.
    fn obs_names(
        &self,
        view_id: &str,
        group: &hdf5_pure::Group,
    ) -> std::result::Result<Vec<String>, SampleError> {
        let mut obs_names = group.groups().map_err(|e| self.corrupt(e))?;
        obs_names.retain(|n| numbered(n, "obs_").is_some());
        obs_names.sort_by_key(|n| numbered(n, "obs_"));
        for (i, n) in obs_names.iter().enumerate() {
            if numbered(n, "obs_") != Some(i) {
                return Err(SampleError::BadView {
                    path: self.label.clone(),
                    reason: format!(
                        "{view_id}: obs groups are {obs_names:?}, not obs_0 .. obs_{}",
                        obs_names.len().saturating_sub(1)
                    ),
                });
            }
        }
        Ok(obs_names)
    }

    /// The parsed `annot` at `path`.
    fn annotation(&self, path: &str) -> std::result::Result<Annotation, SampleError> {
        let annot = self
            .dataset(path)?
            .read_string()
            .map_err(|e| self.corrupt(format!("{path}: {e}")))?;
        parse_annotation(annot.first().map_or("", String::as_str)).map_err(|reason| {
            SampleError::BadView {
                path: self.label.clone(),
                reason: format!("{path}: {reason}"),
            }
        })
    }

    /// A view's labels without its images: `object_names` and each obs's id and annotation
    /// (what task matching reads).
    pub fn view_labels(&self, view_id: &str) -> std::result::Result<ViewLabels, SampleError> {
        guarded(&self.label, || {
            let group = self
                .file
                .group(view_id)
                .map_err(|e| self.corrupt(format!("{view_id}: {e}")))?;
            let object_names = self.object_names(view_id)?;
            let obs = self
                .obs_names(view_id, &group)?
                .into_iter()
                .map(|name| {
                    let a = self.annotation(&format!("{view_id}/{name}/annot"))?;
                    Ok((name, a))
                })
                .collect::<std::result::Result<Vec<_>, SampleError>>()?;
            Ok(ViewLabels { object_names, obs })
        })
    }
}

/// The labels of a view ([`PrismScene::view_labels`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewLabels {
    pub object_names: Vec<String>,
    /// `(obs_id, annotation)` in obs order.
    pub obs: Vec<(String, Annotation)>,
}

fn mat4(v: &[f64]) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]))
}

/// The `annot` YAML of an obs (`yaml.dump` of six keys; folded lines and `\uXXXX` escapes).
pub fn parse_annotation(text: &str) -> std::result::Result<Annotation, String> {
    let docs = yaml_rust2::YamlLoader::load_from_str(text).map_err(|e| format!("not YAML: {e}"))?;
    let doc = docs.first().ok_or("empty annotation")?;
    if doc.as_hash().is_none() {
        return Err("the annotation is not a mapping".into());
    }
    let text_of = |k: &str| -> String {
        match &doc[k] {
            yaml_rust2::Yaml::String(s) => s.clone(),
            yaml_rust2::Yaml::Integer(i) => i.to_string(),
            yaml_rust2::Yaml::Real(r) => r.clone(),
            _ => String::new(),
        }
    };
    if text_of("grasp_description").is_empty() {
        return Err("the annotation has no grasp_description".into());
    }
    Ok(Annotation {
        annotation_id: text_of("annotation_id"),
        grasp_description: text_of("grasp_description"),
        object_description: text_of("object_description"),
        object_category: text_of("object_category"),
        object_id: text_of("object_id"),
        grasp_id: doc["grasp_id"].as_i64(),
    })
}

/// The point of a pixel in an image of `width` x `height`, in Molmo's 0-100 coordinates
/// (`(u / W) * 100`, in that order, as `package_pointing_data.py` computes it).
pub fn percent_point(px: [f64; 2], width: usize, height: usize) -> Point {
    Point {
        x: px[0] / width as f64 * 100.0,
        y: px[1] / height as f64 * 100.0,
    }
}

/// What a PRISM training example asks and answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PrismTarget {
    /// §3.10's chain of thought (the variant GraspMolmo trained on): the task, the row's grasp
    /// description, a blank line, the point.
    #[default]
    Cot,
    /// The task's point alone.
    Point,
    /// "point to the object" (no task): "The mug is here." and the point, the category in
    /// lower case. For views of one object (`datagen --objects 1-1`), where the answer's
    /// category comes from the image: a curriculum's first stage, which keeps the image's
    /// variation alive in a model trained from random weights (see docs/training.md, the learning check).
    Object,
    /// "point to the mug" (the row's object named, no task): the answer of [`PrismTarget::Object`].
    /// For views of several objects, where the point must find the named one among them: the
    /// curriculum's step between one-object naming and the tasks.
    Named,
}

/// The prompt of a [`PrismTarget::Object`] example.
pub const OBJECT_PROMPT: &str = "point to the object";

impl PrismTarget {
    /// `cot`, `point`, `object` or `named`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "cot" => Some(PrismTarget::Cot),
            "point" => Some(PrismTarget::Point),
            "object" => Some(PrismTarget::Object),
            "named" => Some(PrismTarget::Named),
            _ => None,
        }
    }

    /// The prompt of `row` (whose obs is `obs`) under this target.
    pub fn prompt(self, row: &PrismRow, obs: &PrismObs) -> String {
        match self {
            PrismTarget::Cot | PrismTarget::Point => row.prompt(),
            PrismTarget::Object => OBJECT_PROMPT.to_string(),
            PrismTarget::Named => format!(
                "point to the {}",
                obs.annotation.object_category.to_lowercase()
            ),
        }
    }
}

/// A PRISM training example's target (§3.10, or the point alone, or the object's; see
/// [`PrismTarget`]). The point is the row's obs `grasp_point_px` over the view's image size.
pub fn training_target(
    row: &PrismRow,
    obs: &PrismObs,
    width: usize,
    height: usize,
    target: PrismTarget,
) -> String {
    let point = percent_point(obs.grasp_point_px, width, height);
    match target {
        PrismTarget::Cot => graspmolmo_target(&row.task, &row.matching_grasp_desc, point),
        PrismTarget::Point => point_xml(point),
        PrismTarget::Object | PrismTarget::Named => format!(
            "The {} is here. {}",
            obs.annotation.object_category.to_lowercase(),
            point_xml(point)
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datasets_with_fewer_values_than_their_shape_are_errors_naming_them() {
        // Found by the `prism_hdf5` target (docs/fuzzing.md): a 4x4 `view_pose` whose data
        // reads back empty, which our code indexed (a panic behind the HDF5 guard).
        let bytes = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../fuzz/regressions/prism_hdf5/crash-1c83263d92d4a6"),
        )
        .unwrap();
        let scene = PrismScene::from_bytes(bytes, "scene.hdf5".into()).unwrap();
        let ids = scene.view_ids().unwrap();
        let errors: Vec<String> = ids
            .iter()
            .filter_map(|id| scene.view(id).err())
            .map(|e| e.to_string())
            .collect();
        assert!(
            errors.iter().any(|e| e.contains("values for shape")),
            "{errors:?}"
        );
        assert!(
            errors
                .iter()
                .all(|e| !e.contains("failed on malformed data")),
            "a panic was caught instead of a check: {errors:?}"
        );
    }

    #[test]
    fn each_target_asks_and_answers_its_own_form() {
        let row = PrismRow {
            row: 0,
            scene_path: "s.hdf5".into(),
            scene_id: "s".into(),
            view_id: "view_0".into(),
            obs_id: "obs_0".into(),
            task: "pour me some tea".into(),
            original_grasp_desc: "o".into(),
            matching_grasp_desc: "on the handle".into(),
        };
        let obs = PrismObs {
            obs_id: "obs_0".into(),
            grasp: CameraFromGrasp::identity(),
            grasp_point: [0.0; 3],
            grasp_point_px: [80.0, 30.0],
            annotation: Annotation {
                object_category: "Teapot".into(),
                ..Annotation::default()
            },
        };
        let point = "<point x=\"50.0\" y=\"25.0\" alt=\"Where to grasp the object\">Where to grasp the object</point>";
        let t = |target| training_target(&row, &obs, 160, 120, target);
        assert_eq!(t(PrismTarget::Point), point);
        assert!(t(PrismTarget::Cot).contains("\"on the handle\".\n\n"));
        assert!(t(PrismTarget::Cot).ends_with(point));
        assert_eq!(
            t(PrismTarget::Object),
            format!("The teapot is here. {point}")
        );
        assert_eq!(t(PrismTarget::Named), t(PrismTarget::Object));
        assert_eq!(PrismTarget::Object.prompt(&row, &obs), OBJECT_PROMPT);
        assert_eq!(PrismTarget::Named.prompt(&row, &obs), "point to the teapot");
        assert_eq!(PrismTarget::Point.prompt(&row, &obs), row.prompt());
        for (s, t) in [
            ("cot", PrismTarget::Cot),
            ("point", PrismTarget::Point),
            ("object", PrismTarget::Object),
            ("named", PrismTarget::Named),
        ] {
            assert_eq!(PrismTarget::parse(s), Some(t));
        }
        assert_eq!(PrismTarget::parse("CoT"), None);
    }
}
