//! The paper's benchmarks (`docs/design/graspmolmo-pipeline.md` §4) as runs over a dataset: PRISM-Test
//! (§4.1) and TaskGrasp-Image (§4.2), with a model or the random baseline. Every sample's result
//! is appended to `results.jsonl` and flushed as it finishes, so a killed run loses at most the
//! sample in flight and `resume` continues where it stopped; the summary is computed from the
//! results file alone, so a resumed run and an uninterrupted one give the same `summary.json`.
//! A failing sample (scene in no tar, corrupt HDF5, missing obs, answer without a point) is
//! counted incorrect with its reason and never stops the run.

use std::collections::{BTreeMap, HashSet};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use graspmolmo_data::datasets::prism::{Prism, PrismRow, Split, FAR_CLIP};
use graspmolmo_data::datasets::taskgrasp::{EvalTriple, TaskGraspImage};
use graspmolmo_data::datasets::SampleError;
use graspmolmo_data::hash::fnv1a;
use graspmolmo_data::rng::SplitMix64;
use graspmolmo_data::{CameraFromGrasp, Intrinsics, PointCloud, RgbImage};
use serde::{Deserialize, Serialize};

use crate::matcher::{match_indexed, CloudIndex, MatchOptions};
use crate::{FrameRef, GraspPredictor, InferError, Outcome, Result};

/// Who picks the grasp.
pub enum Chooser<'a> {
    /// GraspMolmo (or any Molmo) through the predictor: its point, matched to a candidate;
    /// `name` says which model in the summary.
    Model {
        predictor: &'a GraspPredictor,
        name: String,
    },
    /// A candidate drawn uniformly, seeded per sample (so a resumed run draws the same).
    Random { seed: u64 },
    /// A perfect pointer: the label's own grasp point (PRISM: the obs's `grasp_point_px`;
    /// TaskGrasp-Image: the smallest positive's grasp point against the scene cloud), matched.
    /// It bounds what pointing can reach and times the data path without a model.
    Oracle,
}

impl Chooser<'_> {
    pub fn name(&self) -> String {
        match self {
            Chooser::Model { name, .. } => name.clone(),
            Chooser::Random { seed } => format!("random (seed {seed})"),
            Chooser::Oracle => "oracle (the label's grasp point)".into(),
        }
    }
}

/// One sample's answer: the point (pixels) and the chosen candidate, or why there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub point: Option<[f64; 2]>,
    pub chosen: Option<usize>,
    pub error: Option<String>,
}

impl Answer {
    fn failed(reason: impl Into<String>) -> Self {
        Self {
            point: None,
            chosen: None,
            error: Some(reason.into()),
        }
    }
}

/// One task of a frame: its sample key (seeds the random baseline), its text, and the pixel the
/// oracle points at.
struct Task {
    key: String,
    text: String,
    oracle: Option<[f64; 2]>,
}

/// Several tasks about one frame, answered with one vision encoding (`predict_many`).
fn answer_tasks(
    chooser: &Chooser<'_>,
    frame: (&RgbImage, &PointCloud, &Intrinsics),
    tasks: &[Task],
    candidates: &[CameraFromGrasp],
) -> Vec<Answer> {
    if candidates.is_empty() {
        return tasks
            .iter()
            .map(|_| Answer::failed("no_candidates: the view has no candidate grasp"))
            .collect();
    }
    match chooser {
        Chooser::Oracle => {
            let index = match CloudIndex::build(frame.1) {
                Ok(i) => i,
                Err(e) => {
                    return tasks
                        .iter()
                        .map(|_| Answer::failed(format!("match_error: {e}")))
                        .collect()
                }
            };
            tasks
                .iter()
                .map(|t| match t.oracle {
                    None => Answer::failed("no_point: the sample has no label point"),
                    Some(px) => match match_indexed(
                        &index,
                        frame.2,
                        candidates,
                        px,
                        &MatchOptions::default(),
                    ) {
                        Ok(m) => Answer {
                            point: Some(px),
                            chosen: Some(m.chosen),
                            error: None,
                        },
                        Err(e) => Answer::failed(format!("match_error: {e}")),
                    },
                })
                .collect()
        }
        Chooser::Random { seed } => tasks
            .iter()
            .map(|t| {
                let mut rng = SplitMix64(*seed ^ fnv1a(&t.key));
                Answer {
                    point: None,
                    chosen: Some(rng.below(candidates.len())),
                    error: None,
                }
            })
            .collect(),
        Chooser::Model { predictor: p, .. } => {
            let texts: Vec<&str> = tasks.iter().map(|t| t.text.as_str()).collect();
            let frame = FrameRef {
                rgb: frame.0,
                cloud: frame.1,
                intrinsics: frame.2,
            };
            match p.predict_many(frame, &texts, &[candidates]) {
                Ok(preds) => preds
                    .into_iter()
                    .map(|pred| {
                        let point = pred.point.as_ref().and_then(|q| q.pixel);
                        match pred.outcome {
                            Outcome::Chosen { index, .. } => Answer {
                                point,
                                chosen: Some(index),
                                error: None,
                            },
                            Outcome::NoPoint { reason, .. } => Answer {
                                point,
                                chosen: None,
                                error: Some(format!("no_point: {reason}")),
                            },
                        }
                    })
                    .collect(),
                Err(e) => {
                    let code = match &e {
                        InferError::Match(_) => "match_error",
                        _ => "predict_error",
                    };
                    tasks
                        .iter()
                        .map(|_| Answer::failed(format!("{code}: {e}")))
                        .collect()
                }
            }
        }
    }
}

/// The reason code of a failure message (`no_point: ...` -> `no_point`).
pub fn reason_code(error: &str) -> &str {
    error.split(':').next().unwrap_or(error).trim()
}

// ------------------------------------------------------------------------------------------------
// Results files
// ------------------------------------------------------------------------------------------------

/// `results.jsonl` of a run: complete lines are kept, a torn last line (a kill mid-write) is cut
/// off when the file is opened for resuming.
pub struct ResultsFile {
    pub path: PathBuf,
    file: std::fs::File,
}

impl ResultsFile {
    /// Opens `<out>/results.jsonl`: fresh (refusing to overwrite existing results unless
    /// `resume`), or for appending after its complete lines. Returns those lines.
    pub fn open(out: &Path, resume: bool) -> Result<(Self, Vec<serde_json::Value>)> {
        let path = out.join("results.jsonl");
        let io = |e: std::io::Error| InferError::Argument {
            what: "out",
            why: format!("{}: {e}", path.display()),
        };
        std::fs::create_dir_all(out).map_err(io)?;
        let mut done = Vec::new();
        if path.exists() {
            if !resume {
                return Err(InferError::Argument {
                    what: "out",
                    why: format!(
                        "{} already holds results; pass --resume to continue that run, or choose another --out",
                        path.display()
                    ),
                });
            }
            let bytes = std::fs::read(&path).map_err(io)?;
            let mut good = 0usize;
            for line in bytes.split_inclusive(|&b| b == b'\n') {
                if !line.ends_with(b"\n") {
                    break;
                }
                match serde_json::from_slice::<serde_json::Value>(line) {
                    Ok(v) => {
                        done.push(v);
                        good += line.len();
                    }
                    Err(_) => break,
                }
            }
            if good < bytes.len() {
                tracing::warn!(
                    "{}: dropping {} bytes of an unfinished line",
                    path.display(),
                    bytes.len() - good
                );
                let f = std::fs::OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io)?;
                f.set_len(good as u64).map_err(io)?;
            }
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io)?;
        Ok((Self { path, file }, done))
    }

    /// Appends one line (one write, then flush).
    pub fn append(&mut self, line: &impl Serialize) -> Result<()> {
        let mut bytes = serde_json::to_vec(line).map_err(|e| InferError::Argument {
            what: "out",
            why: e.to_string(),
        })?;
        bytes.push(b'\n');
        self.file
            .write_all(&bytes)
            .and_then(|()| self.file.flush())
            .map_err(|e| InferError::Argument {
                what: "out",
                why: format!("{}: {e}", self.path.display()),
            })
    }
}

/// Reads every line of a results file (for summaries and tests).
pub fn read_results(path: &Path) -> Result<Vec<serde_json::Value>> {
    let f = std::fs::File::open(path).map_err(|e| InferError::Argument {
        what: "results",
        why: format!("{}: {e}", path.display()),
    })?;
    let mut out = Vec::new();
    for line in std::io::BufReader::new(f).lines() {
        let line = line.map_err(|e| InferError::Argument {
            what: "results",
            why: format!("{}: {e}", path.display()),
        })?;
        if let Ok(v) = serde_json::from_str(&line) {
            out.push(v);
        }
    }
    Ok(out)
}

// ------------------------------------------------------------------------------------------------
// Summaries
// ------------------------------------------------------------------------------------------------

/// Accuracy of one group (a category, a verb, or everything) beside the random expectation.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Tally {
    pub samples: usize,
    pub correct: usize,
    pub top1: f64,
    /// §4.3: mean of |positives| / |candidates| (0 for a failed sample).
    pub random_expected: f64,
}

impl Tally {
    fn add(&mut self, correct: bool, random: f64) {
        self.samples += 1;
        self.correct += correct as usize;
        self.random_expected += random;
    }

    fn finish(mut self) -> Self {
        if self.samples > 0 {
            self.top1 = self.correct as f64 / self.samples as f64;
            self.random_expected /= self.samples as f64;
        }
        self
    }
}

/// A failed sample, as the summary lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub sample: String,
    pub reason: String,
    pub error: String,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub benchmark: String,
    pub split: String,
    pub chooser: String,
    pub samples: usize,
    pub correct: usize,
    /// Failures by reason code.
    pub failures: BTreeMap<String, usize>,
    pub failed_samples: Vec<Failure>,
    /// PRISM: micro top-1 over every row. TaskGrasp-Image: equal to `top1_micro`.
    pub top1: f64,
    /// §4.3 over every sample (failed ones count 0).
    pub random_expected: f64,
    /// TaskGrasp-Image: micro top-1 over (object, view, task) triples, and the mean over verbs
    /// of the per-verb top-1 (the two readings of "normalize across tasks").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub top1_micro: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub top1_task_mean: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub random_expected_task_mean: Option<f64>,
    /// Per object category (PRISM) or per task verb (TaskGrasp-Image).
    pub groups: BTreeMap<String, Tally>,
    /// What `groups` is keyed by: `category` or `task`.
    pub group_by: String,
}

/// The summary of a run's result lines (PRISM or TaskGrasp-Image lines).
pub fn summarize(
    benchmark: &str,
    split: &str,
    chooser: &str,
    lines: &[serde_json::Value],
) -> Summary {
    let tg = benchmark == "taskgrasp-image";
    let mut all = Tally::default();
    let mut groups: BTreeMap<String, Tally> = BTreeMap::new();
    let mut failures = BTreeMap::new();
    let mut failed_samples = Vec::new();
    for l in lines {
        let correct = l["correct"].as_bool().unwrap_or(false);
        let candidates = l["candidates"].as_u64().unwrap_or(0) as f64;
        let error = l["error"].as_str();
        let random = match (error, tg) {
            (Some(_), false) => 0.0,
            _ if candidates == 0.0 => 0.0,
            (_, true) => l["positives"].as_array().map_or(0, |p| p.len()) as f64 / candidates,
            (None, false) => 1.0 / candidates,
        };
        all.add(correct, random);
        let key = if tg {
            l["task"].as_str().unwrap_or("?").to_string()
        } else {
            l["category"].as_str().unwrap_or("unknown").to_string()
        };
        groups.entry(key).or_default().add(correct, random);
        if let Some(e) = error {
            *failures.entry(reason_code(e).to_string()).or_insert(0) += 1;
            failed_samples.push(Failure {
                sample: if tg {
                    format!(
                        "{}/{}/{}",
                        l["object"].as_str().unwrap_or(""),
                        l["view"].as_str().unwrap_or(""),
                        l["task"].as_str().unwrap_or("")
                    )
                } else {
                    format!("row {}", l["row"])
                },
                reason: reason_code(e).to_string(),
                error: e.to_string(),
            });
        }
    }
    let all = all.finish();
    let groups: BTreeMap<String, Tally> =
        groups.into_iter().map(|(k, t)| (k, t.finish())).collect();
    let mean = |f: &dyn Fn(&Tally) -> f64| {
        if groups.is_empty() {
            0.0
        } else {
            groups.values().map(f).sum::<f64>() / groups.len() as f64
        }
    };
    Summary {
        benchmark: benchmark.into(),
        split: split.into(),
        chooser: chooser.into(),
        samples: all.samples,
        correct: all.correct,
        failures,
        failed_samples,
        top1: all.top1,
        random_expected: all.random_expected,
        top1_micro: tg.then_some(all.top1),
        top1_task_mean: tg.then(|| mean(&|t| t.top1)),
        random_expected_task_mean: tg.then(|| mean(&|t| t.random_expected)),
        groups,
        group_by: if tg { "task" } else { "category" }.into(),
    }
}

// ------------------------------------------------------------------------------------------------
// Runs
// ------------------------------------------------------------------------------------------------

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub out: PathBuf,
    pub resume: bool,
    /// Only the first N samples.
    pub limit: Option<usize>,
}

/// Reports progress: called after each sample with (done, total, correct so far).
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize, usize);

/// One PRISM result line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrismLine {
    pub row: usize,
    pub scene_id: String,
    pub view_id: String,
    pub obs_id: String,
    pub task: String,
    pub label: Option<usize>,
    pub candidates: Option<usize>,
    pub point: Option<[f64; 2]>,
    pub chosen: Option<usize>,
    pub correct: bool,
    pub error: Option<String>,
    /// The label obs's object category (the summary's groups).
    pub category: Option<String>,
}

fn sample_failure(e: &SampleError) -> String {
    format!("{}: {e}", e.code())
}

/// PRISM on a split (§4.1): per row the view's RGB, its cloud (0 < z < 1.1 m), K and the view's
/// obs grasps as candidates; correct iff the chosen index is the row's obs. Rows on one view
/// share one scene read and one vision encoding.
pub fn run_prism(
    data: &Prism,
    split: Split,
    chooser: &Chooser<'_>,
    opts: &RunOptions,
    progress: Progress<'_>,
) -> Result<Summary> {
    let mut rows = data.rows(split).map_err(InferError::from)?;
    if let Some(n) = opts.limit {
        rows.truncate(n);
    }
    let (mut results, done) = ResultsFile::open(&opts.out, opts.resume)?;
    let done_rows: HashSet<u64> = done.iter().filter_map(|l| l["row"].as_u64()).collect();
    let mut correct = done.iter().filter(|l| l["correct"] == true).count();
    let total = rows.len();
    let mut finished = done_rows.len();
    let todo: Vec<&PrismRow> = rows
        .iter()
        .filter(|r| !done_rows.contains(&(r.row as u64)))
        .collect();
    // Consecutive rows of one (scene, view) form a group.
    for group in todo.chunk_by(|a, b| a.scene_path == b.scene_path && a.view_id == b.view_id) {
        let view = data
            .scene(&group[0].scene_path)
            .and_then(|s| s.view(&group[0].view_id));
        let lines: Vec<PrismLine> = match view {
            Err(e) => group
                .iter()
                .map(|r| prism_line(r, None, None, Answer::failed(sample_failure(&e)), None))
                .collect(),
            Ok(view) => {
                let candidates = view.candidates();
                let cloud = view.cloud(FAR_CLIP);
                let mut lines: Vec<Option<PrismLine>> = vec![None; group.len()];
                let mut asked = Vec::new();
                for (k, r) in group.iter().enumerate() {
                    match view.obs_index(&r.obs_id) {
                        Some(label) => asked.push((k, label)),
                        None => {
                            let e = SampleError::Missing {
                                path: format!("{}:{}", r.scene_path, r.view_id),
                                what: r.obs_id.clone(),
                            };
                            lines[k] = Some(prism_line(
                                r,
                                None,
                                Some(candidates.len()),
                                Answer::failed(sample_failure(&e)),
                                None,
                            ));
                        }
                    }
                }
                let tasks: Vec<Task> = asked
                    .iter()
                    .map(|&(k, label)| Task {
                        key: format!("prism/{}", group[k].row),
                        text: group[k].task.clone(),
                        oracle: Some(view.obs[label].grasp_point_px),
                    })
                    .collect();
                let answers = if tasks.is_empty() {
                    vec![]
                } else {
                    answer_tasks(
                        chooser,
                        (&view.rgb, &cloud, &view.intrinsics),
                        &tasks,
                        &candidates,
                    )
                };
                for (&(k, label), answer) in asked.iter().zip(answers) {
                    let category = view.obs[label].annotation.object_category.clone();
                    lines[k] = Some(prism_line(
                        group[k],
                        Some(label),
                        Some(candidates.len()),
                        answer,
                        Some(category),
                    ));
                }
                lines.into_iter().flatten().collect()
            }
        };
        for line in lines {
            results.append(&line)?;
            finished += 1;
            correct += line.correct as usize;
            progress(finished, total, correct);
        }
    }
    finish(&opts.out, "prism", split.name(), chooser, &results.path)
}

fn prism_line(
    r: &PrismRow,
    label: Option<usize>,
    candidates: Option<usize>,
    a: Answer,
    category: Option<String>,
) -> PrismLine {
    PrismLine {
        row: r.row,
        scene_id: r.scene_id.clone(),
        view_id: r.view_id.clone(),
        obs_id: r.obs_id.clone(),
        task: r.task.clone(),
        correct: a.error.is_none() && label.is_some() && a.chosen == label,
        label,
        candidates,
        point: a.point,
        chosen: a.chosen,
        error: a.error,
        category,
    }
}

/// One TaskGrasp-Image result line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskGraspLine {
    pub object: String,
    pub view: String,
    pub task: String,
    pub task_split: String,
    pub positives: Vec<usize>,
    pub candidates: usize,
    pub point: Option<[f64; 2]>,
    pub chosen: Option<usize>,
    pub correct: bool,
    pub error: Option<String>,
}

fn triple_key(t: &EvalTriple) -> String {
    format!("{}/{}/{}", t.object_id, t.view_id, t.task)
}

/// TaskGrasp-Image on a split (§4.2): per (object, view, task) the colour image, the corrected
/// depth's whole-image cloud, K and every registered grasp; correct iff the chosen grasp is a
/// positive. Triples on one view share one vision encoding.
pub fn run_taskgrasp(
    data: &TaskGraspImage,
    mode: &str,
    fold: u32,
    chooser: &Chooser<'_>,
    opts: &RunOptions,
    progress: Progress<'_>,
) -> Result<Summary> {
    let split = data.split(mode, fold).map_err(InferError::from)?;
    let (mut triples, _) = data
        .eval_triples(&split)
        .map_err(|e| InferError::Argument {
            what: "data",
            why: e.to_string(),
        })?;
    if let Some(n) = opts.limit {
        triples.truncate(n);
    }
    let (mut results, done) = ResultsFile::open(&opts.out, opts.resume)?;
    let done_keys: HashSet<String> = done
        .iter()
        .map(|l| {
            format!(
                "{}/{}/{}",
                l["object"].as_str().unwrap_or(""),
                l["view"].as_str().unwrap_or(""),
                l["task"].as_str().unwrap_or("")
            )
        })
        .collect();
    let mut correct = done.iter().filter(|l| l["correct"] == true).count();
    let total = triples.len();
    let mut finished = done_keys.len();
    let todo: Vec<&EvalTriple> = triples
        .iter()
        .filter(|t| !done_keys.contains(&triple_key(t)))
        .collect();
    for group in todo.chunk_by(|a, b| a.object_id == b.object_id && a.view_id == b.view_id) {
        let answers = match data.view(&group[0].object_id, &group[0].view_id) {
            Err(e) => group
                .iter()
                .map(|_| Answer::failed(sample_failure(&e)))
                .collect(),
            Ok(view) => {
                let cloud = view.cloud();
                let oracle = |t: &EvalTriple| -> Option<[f64; 2]> {
                    let g = view.grasps.get(*t.positives.first()?)?;
                    let index = CloudIndex::build(&cloud).ok()?;
                    let gp = index.grasp_point(g, &MatchOptions::default().gripper);
                    view.intrinsics.project(gp.point, crate::matcher::MIN_Z)
                };
                let tasks: Vec<Task> = group
                    .iter()
                    .map(|t| Task {
                        key: format!("taskgrasp/{}", triple_key(t)),
                        text: t.task_text.clone(),
                        oracle: matches!(chooser, Chooser::Oracle)
                            .then(|| oracle(t))
                            .flatten(),
                    })
                    .collect();
                answer_tasks(
                    chooser,
                    (&view.rgb, &cloud, &view.intrinsics),
                    &tasks,
                    &view.grasps,
                )
            }
        };
        for (t, a) in group.iter().zip(answers) {
            let line = TaskGraspLine {
                object: t.object_id.clone(),
                view: t.view_id.clone(),
                task: t.task.clone(),
                task_split: t.task_split.clone(),
                positives: t.positives.clone(),
                candidates: t.n_candidates,
                point: a.point,
                correct: a.error.is_none() && a.chosen.is_some_and(|c| t.positives.contains(&c)),
                chosen: a.chosen,
                error: a.error,
            };
            results.append(&line)?;
            finished += 1;
            correct += line.correct as usize;
            progress(finished, total, correct);
        }
    }
    finish(
        &opts.out,
        "taskgrasp-image",
        &format!("{mode}/{fold}"),
        chooser,
        &results.path,
    )
}

/// Writes `summary.json` (atomically) from the results file.
fn finish(
    out: &Path,
    benchmark: &str,
    split: &str,
    chooser: &Chooser<'_>,
    results: &Path,
) -> Result<Summary> {
    let lines = read_results(results)?;
    let summary = summarize(benchmark, split, &chooser.name(), &lines);
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| InferError::Argument {
        what: "out",
        why: e.to_string(),
    })?;
    graspmolmo_weights::fsutil::write_atomic(&out.join("summary.json"), &json)?;
    Ok(summary)
}
