//! TaskGrasp-Image (§3.11-§3.13, §4.2): the TaskGrasp layout (`scans/<objId>/`, the stage-1 and
//! stage-2 label files, `splits_final/`) plus, per registered view, the object's grasps in the
//! view's corrected camera frame. Evaluation triples follow the GraspGPT harness (split mode,
//! fold, positives minus the train split); training examples follow `package_tg_train.py` (the
//! last positive per (object, task) by default, as the reference's dict overwrite keeps).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::datasets::{SampleError, PROMPT_PREFIX};
use crate::grasp_points::{CloudIndex, PointSource, MIN_Z};
use crate::npy::NpyArray;
use crate::points::{point_xml, Point};
use crate::{
    CameraFromGrasp, DataError, DepthImage, GripperGeometry, Intrinsics, PointCloud, Result,
    RgbImage,
};

/// The raw depth camera's offset from the colour camera (metres): the loader shifts every
/// back-projected depth point by this before re-projecting (§3.12).
pub const DEPTH_SHIFT: [f64; 3] = [0.021, -0.002, 0.0];

/// One stage-2 label line `<objId>-<graspId>-<task>:<label>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Label {
    pub object_id: String,
    pub grasp_id: usize,
    pub task: String,
    pub label: i32,
}

/// An object of the dataset and its captured views.
#[derive(Debug, Clone, PartialEq)]
pub struct TgObject {
    pub object_id: String,
    /// objId without its numeric prefix, `_` -> space.
    pub name: String,
    /// Single-digit view ids, sorted, with whether the view was registered.
    pub views: Vec<(String, bool)>,
}

/// Which tasks a split holds out (mode `t`: held-out tasks).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TaskSplit {
    pub mode: String,
    pub fold: u32,
    pub train_tasks: Vec<String>,
    pub test_tasks: Vec<String>,
    pub val_tasks: Vec<String>,
    /// `<objId>-<graspId>-<task>` keys of the train split file.
    pub train_keys: HashSet<(String, usize, String)>,
    /// (objId, task) pairs of the train split file (the training whitelist).
    pub train_pairs: HashSet<(String, String)>,
}

impl TaskSplit {
    /// `train`, `test` or `val` for a task of this split.
    pub fn split_of(&self, task: &str) -> Option<&'static str> {
        let has = |v: &[String]| v.iter().any(|t| t == task);
        if has(&self.train_tasks) {
            Some("train")
        } else if has(&self.test_tasks) {
            Some("test")
        } else if has(&self.val_tasks) {
            Some("val")
        } else {
            None
        }
    }
}

/// One evaluation triple (object, view, task) with its positives (§4.2).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalTriple {
    pub object_id: String,
    pub view_id: String,
    pub task: String,
    pub task_split: String,
    /// `Grasp the <object name> to <verb>`.
    pub task_text: String,
    /// Sorted grasp ids.
    pub positives: Vec<usize>,
    pub n_candidates: usize,
}

impl EvalTriple {
    pub fn prompt(&self) -> String {
        format!("{PROMPT_PREFIX}{}", self.task_text)
    }
}

/// Why an (object, task) pair yields no evaluation triple.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DroppedPair {
    pub object_id: String,
    pub task: String,
    /// `train_task`, `stage1_rejected` or `no_positives`.
    pub reason: &'static str,
}

/// One view's data: the colour image, the corrected depth, K and the registered grasps.
#[derive(Debug, Clone, PartialEq)]
pub struct TgView {
    pub object_id: String,
    pub view_id: String,
    pub rgb: RgbImage,
    /// The depth in the colour camera's frame (§3.12), metres (f32, as the reference stores it).
    pub depth: DepthImage,
    pub intrinsics: Intrinsics,
    /// All G grasps of the object, ACRONYM convention, corrected camera frame; index = grasp id.
    pub grasps: Vec<CameraFromGrasp>,
}

impl TgView {
    /// The evaluation cloud: `depth_to_pc` of the whole image's corrected depth.
    pub fn cloud(&self) -> PointCloud {
        self.depth.to_cloud(&self.intrinsics)
    }
}

/// A training example (§3.13).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TgTrainExample {
    /// `<objId>_<k>_<task>_<graspId>`.
    pub id: String,
    /// The colour image.
    pub image: PathBuf,
    pub object_id: String,
    pub view_id: String,
    pub task: String,
    pub grasp_id: usize,
    pub positives_in_file_order: Vec<usize>,
    pub prompt: String,
    pub target: String,
    pub grasp_point: [f64; 3],
    pub grasp_point_px: [f64; 2],
    pub point_percent: [f64; 2],
    /// True when the grasp point is the nearest-point fallback (no segmented point in the box).
    pub fallback: bool,
}

/// A task and its positive grasp ids in file order.
type TaskPositives = (String, Vec<usize>);

/// Which positives of an (object, task) become training examples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Positives {
    /// The reference's `labels[obj][task] = grasp` overwrite: the last positive in file order.
    #[default]
    Last,
    /// One example per positive.
    All,
}

/// A TaskGrasp-Image folder (the root of `taskgrasp_image.tar.gz`).
#[derive(Debug, Clone)]
pub struct TaskGraspImage {
    pub root: PathBuf,
    /// In order of first appearance in `task2_results.txt` (then any other scanned object).
    pub objects: Vec<TgObject>,
    /// Stage-1 labels by (objId, task): `True`, `Weak True`, `False`, `Weak False`.
    pub task1: HashMap<(String, String), String>,
    /// Stage-2 lines in file order.
    pub task2: Vec<Label>,
}

/// objId without its numeric prefix, `_` -> space (`7_paint_roller` -> `paint roller`).
pub fn object_name(object_id: &str) -> String {
    let rest = object_id
        .split_once('_')
        .filter(|(n, _)| n.chars().all(|c| c.is_ascii_digit()))
        .map_or(object_id, |(_, r)| r);
    rest.replace('_', " ")
}

/// Parses `<objId>-<graspId>-<task>:<label>`.
fn parse_label(line: &str) -> Option<Label> {
    let (key, label) = line.rsplit_once(':')?;
    let (rest, task) = key.rsplit_once('-')?;
    let (obj, grasp) = rest.rsplit_once('-')?;
    Some(Label {
        object_id: obj.to_string(),
        grasp_id: grasp.trim().parse().ok()?,
        task: task.to_string(),
        label: label.trim().parse().ok()?,
    })
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| DataError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The label lines of a task2-format file; a malformed line is an error naming it.
fn read_labels(path: &Path) -> Result<Vec<Label>> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            parse_label(l.trim()).ok_or_else(|| DataError::Dataset {
                path: path.to_path_buf(),
                reason: format!(
                    "line {}: {l:?} is not <objId>-<graspId>-<task>:<label>",
                    i + 1
                ),
            })
        })
        .collect()
}

fn push_unique(v: &mut Vec<String>, s: &str) {
    if !v.iter().any(|x| x == s) {
        v.push(s.to_string());
    }
}

impl TaskGraspImage {
    /// Reads the label files and lists the objects and their views.
    pub fn open(root: &Path) -> Result<Self> {
        let scans = root.join("scans");
        if !scans.is_dir() {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                reason: "has no scans/ folder (a TaskGrasp-Image folder holds scans/, \
                         task1_results.txt, task2_results.txt and splits_final/)"
                    .into(),
            });
        }
        let t1 = root.join("task1_results.txt");
        let mut task1 = HashMap::new();
        for (i, line) in read_text(&t1)?.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            // `<objId>-<task>-<label>`; the label may hold a space ("Weak True").
            let parsed = line
                .split_once('-')
                .and_then(|(o, rest)| rest.split_once('-').map(|(t, l)| (o, t, l)));
            let Some((o, t, l)) = parsed else {
                return Err(DataError::Dataset {
                    path: t1.clone(),
                    reason: format!("line {}: {line:?} is not <objId>-<task>-<label>", i + 1),
                });
            };
            task1.insert((o.to_string(), t.to_string()), l.to_string());
        }
        let task2 = read_labels(&root.join("task2_results.txt"))?;
        let mut order: Vec<String> = Vec::new();
        for l in &task2 {
            push_unique(&mut order, &l.object_id);
        }
        let mut dirs: Vec<String> = std::fs::read_dir(&scans)
            .map_err(|e| DataError::Read {
                path: scans.clone(),
                reason: e.to_string(),
            })?
            .flatten()
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        dirs.sort();
        for d in &dirs {
            push_unique(&mut order, d);
        }
        let objects = order
            .into_iter()
            .filter(|o| dirs.contains(o))
            .map(|object_id| {
                let dir = scans.join(&object_id);
                let mut views: Vec<(String, bool)> = std::fs::read_dir(&dir)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .filter_map(|e| {
                        let n = e.file_name().to_string_lossy().into_owned();
                        // The library enumerates `[0-9]_color.png`: single-digit views only.
                        let k = n.strip_suffix("_color.png")?;
                        (k.len() == 1 && k.chars().all(|c| c.is_ascii_digit()))
                            .then(|| k.to_string())
                    })
                    .map(|k| {
                        let registered = dir.join(format!("{k}_registered_grasps.npy")).is_file();
                        (k, registered)
                    })
                    .collect();
                views.sort();
                TgObject {
                    name: object_name(&object_id),
                    object_id,
                    views,
                }
            })
            .collect();
        Ok(Self {
            root: root.to_path_buf(),
            objects,
            task1,
            task2,
        })
    }

    /// The held-out tasks and train-split keys of `splits_final/<mode>/<fold>/`.
    pub fn split(&self, mode: &str, fold: u32) -> Result<TaskSplit> {
        let dir = self
            .root
            .join("splits_final")
            .join(mode)
            .join(fold.to_string());
        if !dir.is_dir() {
            return Err(DataError::Dataset {
                path: dir,
                reason: "does not exist (split modes are t, o, i; folds 0-3)".into(),
            });
        }
        let tasks = |which: &str| -> Result<Vec<String>> {
            Ok(read_text(&dir.join(format!("{which}_{mode}.txt")))?
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect())
        };
        let train = read_labels(&dir.join("train_split.txt"))?;
        Ok(TaskSplit {
            mode: mode.to_string(),
            fold,
            train_tasks: tasks("train")?,
            test_tasks: tasks("test")?,
            val_tasks: tasks("val")?,
            train_keys: train
                .iter()
                .map(|l| (l.object_id.clone(), l.grasp_id, l.task.clone()))
                .collect(),
            train_pairs: train
                .iter()
                .map(|l| (l.object_id.clone(), l.task.clone()))
                .collect(),
        })
    }

    fn object(&self, object_id: &str) -> Option<&TgObject> {
        self.objects.iter().find(|o| o.object_id == object_id)
    }

    /// Tasks of an object in order of first appearance in `task2_results.txt`.
    fn tasks_of(&self, object_id: &str) -> Vec<String> {
        let mut out = Vec::new();
        for l in self.task2.iter().filter(|l| l.object_id == object_id) {
            push_unique(&mut out, &l.task);
        }
        for (o, t) in self.task1.keys() {
            if o == object_id && !out.contains(t) {
                out.push(t.clone());
            }
        }
        out
    }

    /// How many registered grasps a view has (its `<k>_registered_grasps.npy`, G x 4 x 4).
    pub fn n_grasps(
        &self,
        object_id: &str,
        view_id: &str,
    ) -> std::result::Result<usize, SampleError> {
        Ok(self.registered_grasps(object_id, view_id)?.len())
    }

    fn view_file(&self, object_id: &str, name: String) -> PathBuf {
        self.root.join("scans").join(object_id).join(name)
    }

    fn npy(&self, path: &Path, what: &str) -> std::result::Result<NpyArray, SampleError> {
        NpyArray::read(path).map_err(|e| SampleError::Io {
            path: path.to_path_buf(),
            what: what.to_string(),
            reason: e.to_string(),
        })
    }

    /// The registered grasps of a view.
    pub fn registered_grasps(
        &self,
        object_id: &str,
        view_id: &str,
    ) -> std::result::Result<Vec<CameraFromGrasp>, SampleError> {
        let path = self.view_file(object_id, format!("{view_id}_registered_grasps.npy"));
        if !path.is_file() {
            return Err(SampleError::Missing {
                path: path.display().to_string(),
                what: "registered grasps".into(),
            });
        }
        crate::geometry::read_grasps(&path).map_err(|e| SampleError::Io {
            path,
            what: "registered grasps".into(),
            reason: e.to_string(),
        })
    }

    /// The evaluation triples of a split (§4.2), and the (object, task) pairs that give none.
    /// Order: objects as listed, views sorted, tasks in order of first appearance.
    pub fn eval_triples(
        &self,
        split: &TaskSplit,
    ) -> std::result::Result<(Vec<EvalTriple>, Vec<DroppedPair>), SampleError> {
        let mut triples = Vec::new();
        let mut dropped = Vec::new();
        for obj in &self.objects {
            let registered: Vec<&String> = obj.views.iter().filter(|v| v.1).map(|v| &v.0).collect();
            let mut per_task: Vec<(String, Vec<usize>)> = Vec::new();
            for task in self.tasks_of(&obj.object_id) {
                let accepted = matches!(
                    self.task1
                        .get(&(obj.object_id.clone(), task.clone()))
                        .map(String::as_str),
                    Some("True" | "Weak True")
                );
                let mut positives: Vec<usize> = self
                    .task2
                    .iter()
                    .filter(|l| l.object_id == obj.object_id && l.task == task && l.label == 1)
                    .filter(|l| {
                        !split.train_keys.contains(&(
                            l.object_id.clone(),
                            l.grasp_id,
                            l.task.clone(),
                        ))
                    })
                    .map(|l| l.grasp_id)
                    .collect();
                positives.sort_unstable();
                positives.dedup();
                let reason = if !accepted
                    && !self
                        .task2
                        .iter()
                        .any(|l| l.object_id == obj.object_id && l.task == task)
                {
                    Some("stage1_rejected")
                } else if split.split_of(&task) == Some("train") {
                    Some("train_task")
                } else if positives.is_empty() {
                    Some("no_positives")
                } else {
                    None
                };
                match reason {
                    Some(reason) => dropped.push(DroppedPair {
                        object_id: obj.object_id.clone(),
                        task,
                        reason,
                    }),
                    None => per_task.push((task, positives)),
                }
            }
            for view in registered {
                let n = self.n_grasps(&obj.object_id, view)?;
                for (task, positives) in &per_task {
                    triples.push(EvalTriple {
                        object_id: obj.object_id.clone(),
                        view_id: view.clone(),
                        task: task.clone(),
                        task_split: split.split_of(task).unwrap_or("test").to_string(),
                        task_text: format!("Grasp the {} to {task}", obj.name),
                        positives: positives.clone(),
                        n_candidates: n,
                    });
                }
            }
        }
        Ok((triples, dropped))
    }

    /// The views without registration (skipped by evaluation and training).
    pub fn unregistered_views(&self) -> Vec<(String, String)> {
        self.objects
            .iter()
            .flat_map(|o| {
                o.views
                    .iter()
                    .filter(|v| !v.1)
                    .map(move |v| (o.object_id.clone(), v.0.clone()))
            })
            .collect()
    }

    /// Loads a view: colour, corrected depth, K and registered grasps.
    pub fn view(&self, object_id: &str, view_id: &str) -> std::result::Result<TgView, SampleError> {
        let color = self.view_file(object_id, format!("{view_id}_color.png"));
        let rgb = RgbImage::open(&color).map_err(|e| SampleError::Io {
            path: color.clone(),
            what: "the colour image".into(),
            reason: e.to_string(),
        })?;
        let intrinsics = self.intrinsics(object_id, view_id)?;
        let depth_path = self.view_file(object_id, format!("{view_id}_depth.npy"));
        let raw = self.npy(&depth_path, "the depth")?;
        if raw.shape != [rgb.height, rgb.width] {
            return Err(SampleError::BadView {
                path: depth_path.display().to_string(),
                reason: format!(
                    "depth has shape {:?}, the colour image is {}x{}",
                    raw.shape, rgb.width, rgb.height
                ),
            });
        }
        let depth = corrected_depth(&raw.data, rgb.width, rgb.height, &intrinsics);
        Ok(TgView {
            object_id: object_id.to_string(),
            view_id: view_id.to_string(),
            rgb,
            depth,
            intrinsics,
            grasps: self.registered_grasps(object_id, view_id)?,
        })
    }

    fn intrinsics(
        &self,
        object_id: &str,
        view_id: &str,
    ) -> std::result::Result<Intrinsics, SampleError> {
        let path = self.view_file(object_id, format!("{view_id}_camerainfo.npy"));
        let k = self.npy(&path, "the camera info")?;
        if k.shape != [3, 3] {
            return Err(SampleError::BadView {
                path: path.display().to_string(),
                reason: format!("camera info has shape {:?}, expected [3, 3]", k.shape),
            });
        }
        let d = &k.data;
        Intrinsics::from_k([[d[0], d[1], d[2]], [d[3], d[4], d[5]], [d[6], d[7], d[8]]]).map_err(
            |e| SampleError::BadView {
                path: path.display().to_string(),
                reason: e.to_string(),
            },
        )
    }

    /// The training examples of `package_tg_train.py` (§3.13) for the pairs a whitelist (a file in
    /// task2 format, e.g. `splits_final/t/0/train_split.txt`) names, in library order (sorted
    /// colour paths, then the task's first appearance).
    pub fn training_examples(
        &self,
        whitelist: &HashSet<(String, String)>,
        positives: Positives,
    ) -> std::result::Result<Vec<TgTrainExample>, SampleError> {
        // labels[obj] = [(task, [positives in file order])], tasks in first-appearance order.
        let mut labels: Vec<(String, Vec<TaskPositives>)> = Vec::new();
        for l in self.task2.iter().filter(|l| l.label == 1) {
            if !whitelist.contains(&(l.object_id.clone(), l.task.clone())) {
                continue;
            }
            let obj = match labels.iter().position(|(o, _)| *o == l.object_id) {
                Some(i) => i,
                None => {
                    labels.push((l.object_id.clone(), vec![]));
                    labels.len() - 1
                }
            };
            let tasks = &mut labels[obj].1;
            match tasks.iter_mut().find(|(t, _)| *t == l.task) {
                Some((_, g)) => g.push(l.grasp_id),
                None => tasks.push((l.task.clone(), vec![l.grasp_id])),
            }
        }
        let mut views: Vec<(PathBuf, String, String)> = self
            .objects
            .iter()
            .flat_map(|o| {
                o.views.iter().filter(|v| v.1).map(move |v| {
                    (
                        Path::new("scans")
                            .join(&o.object_id)
                            .join(format!("{}_color.png", v.0)),
                        o.object_id.clone(),
                        v.0.clone(),
                    )
                })
            })
            .collect();
        views.sort();
        let gripper = GripperGeometry::default();
        let mut out = Vec::new();
        for (color, object_id, view_id) in views {
            let Some((_, tasks)) = labels.iter().find(|(o, _)| *o == object_id) else {
                continue;
            };
            let seg_path = self.view_file(&object_id, format!("{view_id}_segmented_pc.npy"));
            if !seg_path.is_file() {
                continue;
            }
            let seg = self.npy(&seg_path, "the segmented cloud")?;
            if seg.shape.len() != 2 || seg.shape[1] < 3 {
                return Err(SampleError::BadView {
                    path: seg_path.display().to_string(),
                    reason: format!("segmented cloud has shape {:?}, expected [N, 6]", seg.shape),
                });
            }
            let cols = seg.shape[1];
            let cloud = PointCloud {
                points: seg
                    .data
                    .chunks_exact(cols)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect(),
                pixels: vec![],
            };
            // f32, as the reference matches (the printed target is the same either way).
            let index =
                CloudIndex::build(&cloud.rounded_to_f32()).map_err(|e| SampleError::BadView {
                    path: seg_path.display().to_string(),
                    reason: e.to_string(),
                })?;
            let grasps = self.registered_grasps(&object_id, &view_id)?;
            let k = self.intrinsics(&object_id, &view_id)?;
            let (w, h) = image_size(&self.root.join(&color)).map_err(|reason| SampleError::Io {
                path: self.root.join(&color),
                what: "the colour image".into(),
                reason,
            })?;
            let name = object_name(&object_id);
            for (task, grasp_ids) in tasks {
                let chosen: Vec<usize> = match positives {
                    Positives::Last => grasp_ids.last().copied().into_iter().collect(),
                    Positives::All => grasp_ids.clone(),
                };
                for g in chosen {
                    let Some(grasp) = grasps.get(g) else {
                        return Err(SampleError::BadView {
                            path: self
                                .view_file(&object_id, format!("{view_id}_registered_grasps.npy"))
                                .display()
                                .to_string(),
                            reason: format!(
                                "grasp {g} is labelled but the view has {} grasps",
                                grasps.len()
                            ),
                        });
                    };
                    let gp = index.grasp_point(grasp, &gripper);
                    let px = k.project(gp.point, MIN_Z).unwrap_or([f64::NAN; 2]);
                    let point = Point {
                        x: px[0] / w as f64 * 100.0,
                        y: px[1] / h as f64 * 100.0,
                    };
                    out.push(TgTrainExample {
                        id: format!("{object_id}_{view_id}_{task}_{g}"),
                        image: color.clone(),
                        object_id: object_id.clone(),
                        view_id: view_id.clone(),
                        task: task.clone(),
                        grasp_id: g,
                        positives_in_file_order: grasp_ids.clone(),
                        prompt: format!("{PROMPT_PREFIX}Grasp the {name} to {task}"),
                        target: point_xml(point),
                        grasp_point: gp.point,
                        grasp_point_px: px,
                        point_percent: [point.x, point.y],
                        fallback: matches!(gp.source, PointSource::Fallback { .. }),
                    });
                }
            }
        }
        Ok(out)
    }

    /// The object of an id, for callers that have one.
    pub fn object_of(&self, object_id: &str) -> Option<&TgObject> {
        self.object(object_id)
    }
}

/// Width and height of an image file, from its header.
fn image_size(path: &Path) -> std::result::Result<(usize, usize), String> {
    let (w, h) = ::image::image_dimensions(path).map_err(|e| e.to_string())?;
    Ok((w as usize, h as usize))
}

/// The depth in the colour camera's frame (§3.12), metres: back-project the raw millimetre depth
/// with K, shift by [`DEPTH_SHIFT`], re-project, truncate (u, v) to integers, last write wins, 0
/// where nothing lands. Computed in f64, stored in f32.
pub fn corrected_depth(raw_mm: &[f64], width: usize, height: usize, k: &Intrinsics) -> DepthImage {
    let mut out = vec![0f32; width * height];
    for v in 0..height {
        for u in 0..width {
            let d = raw_mm[v * width + u] / 1000.0;
            if d.is_nan() || d <= 0.0 {
                continue;
            }
            let p = k.back_project_f64(u as f64, v as f64, d);
            let q = [
                p[0] + DEPTH_SHIFT[0],
                p[1] + DEPTH_SHIFT[1],
                p[2] + DEPTH_SHIFT[2],
            ];
            let Some(px) = k.project(q, 0.0) else {
                continue;
            };
            let (nu, nv) = (px[0].trunc(), px[1].trunc());
            if nu >= 0.0 && nv >= 0.0 && (nu as usize) < width && (nv as usize) < height {
                out[nv as usize * width + nu as usize] = q[2] as f32;
            }
        }
    }
    DepthImage {
        width,
        height,
        data: out,
    }
}
