//! The whole PRISM generation run (§5.5-§5.9): scenes composed and rendered in parallel into
//! `obs/<scene_id>.hdf5` (atomic, skipped when present, so a killed run resumes), then the task
//! matching over every observation file (§5.8: the annotated library scanned from the files, one
//! match set per object and candidate grasp, rows per view) and the Hugging Face layout of §3.9:
//! `train.csv` / `test.csv` and tar shards of the HDF5s under `PRISM-train/` and `PRISM-test/`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;

use super::acronym::{library_object, write};
use super::antipodal::AntipodalConfig;
use super::assets::ProceduralAsset;
use super::obs::{observation_hdf5, observe};
use super::render::Renderer;
use super::scene::{compose, scene_id, SceneAsset, SceneConfig};
use crate::datasets::prism::{PrismScene, ViewLabels, CSV_COLUMNS};
use crate::rng::SplitMix64;
use crate::{DataError, Result};

pub use super::tasks::{builtin_tasks, tasks_json, AnnotatedLibrary, MatchSets, TaskGrasp, Tasks};

/// The rule-based matcher: a candidate matches the annotated description of the same words. For
/// the procedural set that is the part rule (a part's candidate and its annotations share their
/// description); other libraries need the LLM matcher.
pub fn rule_based_matches(tasks: &Tasks, library: &AnnotatedLibrary) -> MatchSets {
    let mut out = MatchSets::new();
    for ((category, object), descriptions) in library {
        for g in tasks.get(category).into_iter().flatten() {
            if descriptions.contains(&g.description) {
                out.insert(
                    (category.clone(), object.clone(), g.description.clone()),
                    BTreeSet::from([g.description.clone()]),
                );
            }
        }
    }
    out
}

fn dataset_error(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Dataset {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// One generation run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatagenConfig {
    pub scenes: usize,
    pub seed: u64,
    pub jobs: usize,
    pub scene: SceneConfig,
    /// Scene `i` goes to the test split when `i % test_every == 0`.
    pub test_every: usize,
    pub scenes_per_tar: usize,
}

impl Default for DatagenConfig {
    fn default() -> Self {
        Self {
            scenes: 20,
            seed: 0,
            jobs: 1,
            scene: SceneConfig::default(),
            test_every: 10,
            scenes_per_tar: 16,
        }
    }
}

/// How candidate grasps are matched to the annotated descriptions.
#[derive(Debug, Clone, PartialEq)]
pub enum Matching {
    /// [`rule_based_matches`]: the procedural set's part rule, offline.
    RuleBased,
    /// An OpenAI-compatible endpoint ([`super::llm`]).
    Llm(super::llm::LlmConfig),
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatagenReport {
    pub scenes_rendered: usize,
    pub scenes_skipped: usize,
    /// Seconds summed over the workers: composing scenes, rendering them, encoding and
    /// writing the HDF5s.
    pub compose_s: f64,
    pub render_s: f64,
    pub write_s: f64,
    pub views: usize,
    pub obs: usize,
    pub train_samples: usize,
    pub test_samples: usize,
    pub renderer: String,
    /// Match sets found, and LLM requests sent by this run.
    pub match_sets: usize,
    pub llm_requests: usize,
    pub seconds: f64,
}

/// The built-in assets as scene assets, their grasps sampled with `seed` as `datagen assets`
/// writes them ([`AntipodalConfig::default`]).
pub fn builtin_scene_assets(assets: &[ProceduralAsset], seed: u64) -> Result<Vec<SceneAsset>> {
    let cfg = AntipodalConfig::default();
    assets
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let obj = library_object(Path::new(""), a, &cfg, seed, i)?;
            Ok(SceneAsset::from_library(a, &obj))
        })
        .collect()
}

/// The observation file of scene `index`.
pub fn obs_path(out: &Path, seed: u64, index: usize) -> PathBuf {
    out.join("obs")
        .join(format!("{}.hdf5", scene_id(seed, index)))
}

/// What [`render_scenes`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RenderStats {
    pub rendered: usize,
    pub skipped: usize,
    pub adapter: String,
    /// Seconds summed over the workers.
    pub compose_s: f64,
    pub render_s: f64,
    pub write_s: f64,
}

/// Renders the scenes missing under `out/obs` with `cfg.jobs` workers (one renderer each);
/// `progress` is called once per scene done or skipped.
pub fn render_scenes(
    out: &Path,
    assets: &[SceneAsset],
    cfg: &DatagenConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<RenderStats> {
    let obs_dir = out.join("obs");
    std::fs::create_dir_all(&obs_dir).map_err(|e| dataset_error(&obs_dir, e))?;
    let next = AtomicUsize::new(0);
    let rendered = AtomicUsize::new(0);
    let skipped = AtomicUsize::new(0);
    let first_error: Mutex<Option<DataError>> = Mutex::new(None);
    let adapter: Mutex<String> = Mutex::new(String::new());
    // Nanoseconds per stage: compose, render, write.
    let stage_ns = [AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0)];
    let timed = |stage: usize, t: std::time::Instant| {
        stage_ns[stage].fetch_add(t.elapsed().as_nanos() as u64, Ordering::SeqCst);
    };
    let failed = || first_error.lock().map(|e| e.is_some()).unwrap_or(true);
    std::thread::scope(|s| {
        for _ in 0..cfg.jobs.max(1) {
            s.spawn(|| {
                let mut renderer: Option<Renderer> = None;
                let result = (|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, Ordering::SeqCst);
                        if i >= cfg.scenes || failed() {
                            return Ok(());
                        }
                        let path = obs_path(out, cfg.seed, i);
                        if path.is_file() {
                            skipped.fetch_add(1, Ordering::SeqCst);
                            progress();
                            continue;
                        }
                        let t = std::time::Instant::now();
                        let scene = compose(assets, &cfg.scene, cfg.seed, i)?;
                        timed(0, t);
                        tracing::info!(index = i, seed = scene.seed, id = %scene.scene_id, "scene composed");
                        let r = match renderer.as_mut() {
                            Some(r) => r,
                            None => {
                                let r = Renderer::new(
                                    cfg.scene.width as u32,
                                    cfg.scene.height as u32,
                                )?;
                                if let Ok(mut a) = adapter.lock() {
                                    a.clone_from(&r.adapter);
                                }
                                renderer.insert(r)
                            }
                        };
                        let t = std::time::Instant::now();
                        let views = observe(r, &scene)?;
                        timed(1, t);
                        let t = std::time::Instant::now();
                        write(&path, &observation_hdf5(&scene, &views)?)?;
                        timed(2, t);
                        rendered.fetch_add(1, Ordering::SeqCst);
                        progress();
                    }
                })();
                if let Err(e) = result {
                    if let Ok(mut slot) = first_error.lock() {
                        slot.get_or_insert(e);
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let [c, r, w] = stage_ns.map(|n| n.into_inner() as f64 * 1e-9);
    Ok(RenderStats {
        rendered: rendered.into_inner(),
        skipped: skipped.into_inner(),
        adapter: adapter.into_inner().unwrap_or_default(),
        compose_s: c,
        render_s: r,
        write_s: w,
    })
}

fn read_scene(path: &Path) -> Result<PrismScene> {
    let bytes = std::fs::read(path).map_err(|e| dataset_error(path, e))?;
    PrismScene::from_bytes(bytes, path.display().to_string()).map_err(|e| dataset_error(path, e))
}

/// The labels of one observation file: what task matching reads.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneLabels {
    /// `<scene_id>.hdf5`.
    pub file_name: String,
    /// `(view_id, labels)` in view order.
    pub views: Vec<(String, ViewLabels)>,
}

/// Reads the labels of an observation file (object names and annotations; no images).
pub fn read_labels(path: &Path) -> Result<SceneLabels> {
    let scene = read_scene(path)?;
    let views = scene
        .view_ids()
        .map_err(|e| dataset_error(path, e))?
        .into_iter()
        .map(|v| {
            let l = scene.view_labels(&v).map_err(|e| dataset_error(path, e))?;
            Ok((v, l))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(SceneLabels {
        file_name: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        views,
    })
}

/// The annotated library (§5.8 step 1) of the scenes.
pub fn annotated_library(scenes: &[SceneLabels]) -> AnnotatedLibrary {
    let mut lib = AnnotatedLibrary::new();
    for (_, view) in scenes.iter().flat_map(|s| &s.views) {
        for (_, a) in &view.obs {
            lib.entry((a.object_category.clone(), a.object_id.clone()))
                .or_default()
                .insert(a.grasp_description.clone());
        }
    }
    lib
}

/// The CSV rows of one scene (§5.8 step 5); the random choice among matching descriptions is
/// seeded per (run seed, scene index, view).
pub fn scene_rows(
    scene: &SceneLabels,
    scene_index: usize,
    seed: u64,
    tasks: &Tasks,
    matches: &MatchSets,
) -> Vec<[String; 7]> {
    let name = &scene.file_name;
    let scene_id = name.trim_end_matches(".hdf5").to_string();
    let mut rows = Vec::new();
    for (vi, (v, view)) in scene.views.iter().enumerate() {
        let mut rng = SplitMix64(SplitMix64::derive(
            SplitMix64::derive(seed, scene_index as u64),
            vi as u64,
        ));
        for object in &view.object_names {
            // A visible object `<Category>_<objId>`, split on its first `_`.
            let Some((category, object_id)) = object.split_once('_') else {
                continue;
            };
            let Some(grasps) = tasks.get(category) else {
                continue;
            };
            let of_category: Vec<_> = view
                .obs
                .iter()
                .filter(|(_, a)| a.object_category == category)
                .collect();
            if of_category.is_empty() {
                continue;
            }
            for g in grasps {
                let key = (
                    category.to_string(),
                    object_id.to_string(),
                    g.description.clone(),
                );
                let Some(set) = matches.get(&key) else {
                    continue;
                };
                let mut m: Vec<&str> = Vec::new();
                for (_, a) in &of_category {
                    let d = a.grasp_description.as_str();
                    if set.contains(d) && !m.contains(&d) {
                        m.push(d);
                    }
                }
                if m.is_empty() {
                    continue;
                }
                let pick = m[rng.below(m.len())];
                let Some((obs_id, _)) = of_category
                    .iter()
                    .find(|(_, a)| a.grasp_description == pick)
                else {
                    continue;
                };
                for t in &g.tasks {
                    rows.push([
                        name.clone(),
                        scene_id.clone(),
                        v.clone(),
                        obs_id.clone(),
                        t.clone(),
                        g.description.clone(),
                        pick.to_string(),
                    ]);
                }
            }
        }
    }
    rows
}

/// Writes `train.csv` / `test.csv` and the tar shards from the observation files, atomically;
/// returns the row counts (train, test).
pub fn package(
    out: &Path,
    cfg: &DatagenConfig,
    scenes: &[SceneLabels],
    tasks: &Tasks,
    matches: &MatchSets,
) -> Result<(usize, usize)> {
    let mut counts = (0, 0);
    for (split, is_test) in [("train", false), ("test", true)] {
        let indices: Vec<usize> = (0..cfg.scenes)
            .filter(|i| (i % cfg.test_every.max(1) == 0) == is_test)
            .collect();
        let mut csv = csv::WriterBuilder::new()
            .terminator(csv::Terminator::CRLF)
            .from_writer(Vec::new());
        let csv_path = out.join(format!("{split}.csv"));
        csv.write_record(CSV_COLUMNS)
            .map_err(|e| dataset_error(&csv_path, e))?;
        let tar_dir = out.join(format!("PRISM-{split}"));
        std::fs::create_dir_all(&tar_dir).map_err(|e| dataset_error(&tar_dir, e))?;
        for (shard, chunk) in indices.chunks(cfg.scenes_per_tar.max(1)).enumerate() {
            let tar_path = tar_dir.join(format!("{split}_shard_{shard:03}.tar"));
            let mut tar = tar::Builder::new(Vec::new());
            for &i in chunk {
                let file = obs_path(out, cfg.seed, i);
                let rows = scene_rows(&scenes[i], i, cfg.seed, tasks, matches);
                for r in &rows {
                    csv.write_record(r)
                        .map_err(|e| dataset_error(&csv_path, e))?;
                }
                if is_test {
                    counts.1 += rows.len();
                } else {
                    counts.0 += rows.len();
                }
                let bytes = std::fs::read(&file).map_err(|e| dataset_error(&file, e))?;
                let mut header = tar::Header::new_ustar();
                header.set_size(bytes.len() as u64);
                header.set_mode(0o644);
                header.set_mtime(1_735_689_600);
                header.set_cksum();
                let name = format!("{}.hdf5", scene_id(cfg.seed, i));
                tar.append_data(&mut header, &name, bytes.as_slice())
                    .map_err(|e| dataset_error(&tar_path, e))?;
            }
            let bytes = tar.into_inner().map_err(|e| dataset_error(&tar_path, e))?;
            write(&tar_path, &bytes)?;
        }
        let bytes = csv
            .into_inner()
            .map_err(|e| dataset_error(&csv_path, e.to_string()))?;
        write(&csv_path, &bytes)?;
    }
    Ok(counts)
}

/// The whole run on `assets` with `tasks`: render, match, package. `tasks.json` and the
/// annotated library are written beside the output for inspection.
pub fn generate(
    out: &Path,
    assets: &[SceneAsset],
    tasks: &Tasks,
    cfg: &DatagenConfig,
    matching: &Matching,
    progress: &(dyn Fn() + Sync),
) -> Result<DatagenReport> {
    let start = std::time::Instant::now();
    let stats = render_scenes(out, assets, cfg, progress)?;
    let scenes = (0..cfg.scenes)
        .map(|i| read_labels(&obs_path(out, cfg.seed, i)))
        .collect::<Result<Vec<_>>>()?;
    let library = annotated_library(&scenes);
    write(&out.join("tasks.json"), tasks_json(tasks).as_bytes())?;
    let lib_json: BTreeMap<String, &BTreeSet<String>> = library
        .iter()
        .map(|((c, o), d)| (format!("{c}_{o}"), d))
        .collect();
    write(
        &out.join("annotated_grasp_library.json"),
        serde_json::to_string_pretty(&lib_json)
            .unwrap_or_default()
            .as_bytes(),
    )?;
    let (matches, llm_requests) = match matching {
        Matching::RuleBased => (rule_based_matches(tasks, &library), 0),
        Matching::Llm(llm) => super::llm::llm_matches(llm, tasks, &library)?,
    };
    let (train_samples, test_samples) = package(out, cfg, &scenes, tasks, &matches)?;
    let views = scenes.iter().map(|s| s.views.len()).sum();
    let obs = scenes
        .iter()
        .flat_map(|s| &s.views)
        .map(|(_, v)| v.obs.len())
        .sum();
    Ok(DatagenReport {
        scenes_rendered: stats.rendered,
        scenes_skipped: stats.skipped,
        compose_s: stats.compose_s,
        render_s: stats.render_s,
        write_s: stats.write_s,
        views,
        obs,
        train_samples,
        test_samples,
        renderer: stats.adapter,
        match_sets: matches.len(),
        llm_requests,
        seconds: start.elapsed().as_secs_f64(),
    })
}
