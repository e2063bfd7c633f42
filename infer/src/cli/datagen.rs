//! `graspmolmo datagen`: PRISM data generation. `datagen --assets builtin --out DIR --scenes N`
//! composes, renders and matches scenes into the released PRISM layout; `datagen assets` writes
//! the built-in procedural assets as a processed asset library (meshes, ACRONYM grasp files with
//! grasp points, annotations).

use std::path::PathBuf;

use graspmolmo_data::datagen::library;
use graspmolmo_data::datagen::llm::LlmConfig;
use graspmolmo_data::datagen::pipeline::{
    builtin_scene_assets, builtin_tasks, generate, DatagenConfig, Matching,
};
use graspmolmo_data::datagen::scene::{Mode, Palette, SceneConfig};
use graspmolmo_data::datagen::{acronym, antipodal::AntipodalConfig, assets};
use graspmolmo_infer::InferError;

/// `graspmolmo datagen`: a generation run, or one of its subcommands.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct DatagenArgs {
    #[command(subcommand)]
    command: Option<DatagenCommand>,
    #[command(flatten)]
    run: RunArgs,
}

impl DatagenArgs {
    pub fn run(self) -> anyhow::Result<u8> {
        match self.command {
            Some(c) => c.run(),
            None => self.run.run(),
        }
    }
}

/// `LO-HI` (or `N`) objects per scene, 1 <= LO <= HI.
fn parse_objects(s: &str) -> Result<(usize, usize), String> {
    let (lo, hi) = s.split_once('-').unwrap_or((s, s));
    let num = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("{s:?} is not LO-HI (e.g. 6-11)"))
    };
    let (lo, hi) = (num(lo)?, num(hi)?);
    if lo == 0 || lo > hi {
        return Err(format!("{s:?}: need 1 <= LO <= HI"));
    }
    Ok((lo, hi))
}

/// `LO-HI` in `unit` with 0 < LO <= HI < `max` (`example` shows the form).
fn parse_range(s: &str, unit: &str, example: &str, max: f64) -> Result<(f64, f64), String> {
    let bad = || format!("{s:?} is not LO-HI in {unit} (e.g. {example})");
    let (lo, hi) = s.split_once('-').ok_or_else(bad)?;
    let (lo, hi) = (
        lo.trim().parse::<f64>().map_err(|_| bad())?,
        hi.trim().parse::<f64>().map_err(|_| bad())?,
    );
    if !(lo > 0.0 && lo <= hi && hi < max) {
        let below = if max.is_finite() {
            format!(" < {max}")
        } else {
            String::new()
        };
        return Err(format!("{s:?}: need 0 < LO <= HI{below}"));
    }
    Ok((lo, hi))
}

/// `LO-HI` metres of camera distance.
fn parse_distance(s: &str) -> Result<(f64, f64), String> {
    parse_range(s, "metres", "0.25-1.25", f64::INFINITY)
}

/// `LO-HI` degrees of diagonal field of view, below 180.
fn parse_fov(s: &str) -> Result<(f64, f64), String> {
    parse_range(s, "degrees", "60-110", 180.0)
}

/// A generation run.
#[derive(clap::Args)]
pub struct RunArgs {
    /// The asset library: `builtin` (the procedural set), or a processed library folder in the
    /// original's layout (grasps/*.h5 with grasps/points, meshes/<Category>/*.obj,
    /// annotations/*.json), such as `datagen assets` writes.
    #[arg(long)]
    assets: Option<String>,
    /// tasks.json (§3.4) for a library folder; default <assets>/tasks.json.
    #[arg(long)]
    tasks: Option<PathBuf>,
    /// Output folder: obs/<scene_id>.hdf5, train.csv, test.csv, PRISM-train/ and PRISM-test/
    /// tar shards, tasks.json, annotated_grasp_library.json.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Number of scenes; scenes already in obs/ are kept (a killed run resumes).
    #[arg(long)]
    scenes: Option<usize>,
    /// Views per scene.
    #[arg(long, default_value_t = 10)]
    views: usize,
    /// Global seed: scene i is seeded f(seed, i), the same seed gives the same files.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scenes rendered in parallel (one renderer each); the output does not depend on it.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// compat: the released PRISM's camera sampling (its REF-BUG); fixed: as intended.
    #[arg(long, default_value = "compat", value_parser = ["compat", "fixed"])]
    mode: String,
    /// Image width and height.
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Objects per scene, `LO-HI` (inclusive; one instance per category, capped by the number of
    /// categories): the original's 6-11, or fewer for a curriculum (`1-1`: one object per scene; a
    /// view then needs one visible annotated grasp instead of two).
    #[arg(long, default_value = "6-11", value_parser = parse_objects)]
    objects: (usize, usize),
    /// Camera distance to the table point it looks at, `LO-HI` in metres (the original's
    /// 0.25-1.25; nearer cameras make larger objects, for a curriculum's first stage).
    #[arg(long, default_value = "0.25-1.25", value_parser = parse_distance)]
    camera_distance: (f64, f64),
    /// Camera diagonal field of view, `LO-HI` in degrees (the original's 60-110; a narrower one
    /// makes larger objects).
    #[arg(long, default_value = "60-110", value_parser = parse_fov)]
    fov: (f64, f64),
    /// random: every part a random colour (the original's stand-ins); category: each category's
    /// parts their own fixed colours (slightly jittered), so that a model trained from random
    /// weights can tell the categories apart by colour (the mini model's data, docs/training.md).
    #[arg(long, default_value = "random", value_parser = ["random", "category"])]
    palette: String,
    /// Scene i goes to the test split when i % test-every == 0.
    #[arg(long, default_value_t = 10)]
    test_every: usize,
    /// Scenes per tar shard.
    #[arg(long, default_value_t = 16)]
    scenes_per_tar: usize,
    /// Match tasks to grasps with an OpenAI-compatible endpoint (base URL, e.g.
    /// https://api.openai.com/v1) instead of the built-in rule-based matcher.
    #[arg(long)]
    llm_url: Option<String>,
    #[arg(long, default_value = "gpt-4o")]
    llm_model: String,
    /// Environment variable holding the API key (sent as a bearer token when set).
    #[arg(long, default_value = "OPENAI_API_KEY")]
    llm_key_env: String,
    /// LLM requests in flight at once.
    #[arg(long, default_value_t = 8)]
    llm_batch: usize,
    /// The summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

impl RunArgs {
    fn run(self) -> anyhow::Result<u8> {
        let missing = |what: &'static str| InferError::Argument {
            what,
            why: "required (or use a subcommand: datagen assets)".into(),
        };
        let assets_arg = self.assets.ok_or_else(|| missing("assets"))?;
        let out = self.out.ok_or_else(|| missing("out"))?;
        let scenes = self.scenes.ok_or_else(|| missing("scenes"))?;
        if self.views == 0 || self.width == 0 || self.height == 0 {
            return Err(InferError::Argument {
                what: "views",
                why: "views, width and height must be positive".into(),
            }
            .into());
        }
        // One generator per output folder (a second one would write the same scenes and CSVs).
        let _lock = graspmolmo_data::lock::FolderLock::acquire(&out, "graspmolmo datagen")
            .map_err(|e| InferError::Argument {
                what: "out",
                why: e.to_string(),
            })?;
        let cfg = DatagenConfig {
            scenes,
            seed: self.seed,
            jobs: self.jobs.max(1),
            scene: SceneConfig {
                views: self.views,
                width: self.width,
                height: self.height,
                mode: Mode::parse(&self.mode).unwrap_or(Mode::Compat),
                objects: (self.objects.0, self.objects.1 + 1),
                distance: self.camera_distance,
                dfov_deg: self.fov,
                palette: Palette::parse(&self.palette).unwrap_or(Palette::Random),
                // A view needs two visible annotated grasps, one with a single object.
                min_annotations_per_view: SceneConfig::default()
                    .min_annotations_per_view
                    .min(self.objects.0),
                ..SceneConfig::default()
            },
            test_every: self.test_every.max(1),
            scenes_per_tar: self.scenes_per_tar.max(1),
        };
        let matching = match self.llm_url {
            Some(url) => Matching::Llm(LlmConfig {
                url,
                model: self.llm_model,
                api_key: std::env::var(&self.llm_key_env)
                    .ok()
                    .filter(|k| !k.is_empty()),
                batch: self.llm_batch.max(1),
                cache: out.join("llm_matches.jsonl"),
                timeout_s: 120,
            }),
            None => Matching::RuleBased,
        };
        tracing::info!(seed = cfg.seed, scenes, jobs = cfg.jobs, mode = %self.mode, "datagen");
        let bar = indicatif::ProgressBar::new(scenes as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} scenes {pos}/{len} [{elapsed_precise} < {eta_precise}] {per_sec}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let (scene_assets, tasks) = if assets_arg == "builtin" {
            let procedural = assets::builtin_assets();
            (
                builtin_scene_assets(&procedural, cfg.seed).map_err(InferError::from)?,
                builtin_tasks(&procedural),
            )
        } else {
            let dir = PathBuf::from(&assets_arg);
            let tasks_path = self.tasks.unwrap_or_else(|| dir.join("tasks.json"));
            (
                library::read_library(&dir).map_err(InferError::from)?,
                library::read_tasks(&tasks_path).map_err(InferError::from)?,
            )
        };
        let report = generate(&out, &scene_assets, &tasks, &cfg, &matching, &|| bar.inc(1))
            .map_err(InferError::from)?;
        bar.finish_and_clear();
        if self.json {
            println!("{}", serde_json::to_string(&report)?);
        } else {
            println!(
                "{} scenes ({} rendered, {} already there), {} views, {} obs; {} train + {} test \
                 samples; {} match sets{}; renderer {}; {:.1} s",
                report.scenes_rendered + report.scenes_skipped,
                report.scenes_rendered,
                report.scenes_skipped,
                report.views,
                report.obs,
                report.train_samples,
                report.test_samples,
                report.match_sets,
                if report.llm_requests > 0 {
                    format!(" ({} LLM requests)", report.llm_requests)
                } else {
                    String::new()
                },
                report.renderer,
                report.seconds
            );
        }
        Ok(0)
    }
}

#[derive(clap::Subcommand)]
pub enum DatagenCommand {
    /// Write the built-in procedural assets (mug, teapot, knife, spatula, bottle, pan, scissors,
    /// hammer) as a processed asset library: meshes/<Category>/<id>.obj, grasps/<stem>.h5 in
    /// ACRONYM's layout (antipodal grasps checked against the Franka hand, grasp points,
    /// sampled_idxs) and annotations/synthetic__*.json. The same seed gives the same files.
    Assets(AssetsCmd),
}

#[derive(clap::Args)]
pub struct AssetsCmd {
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Seed of the grasp sampler (each object's seed is derived from it and its index).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Grasps kept per object at most.
    #[arg(long, default_value_t = 1000)]
    grasps: usize,
    /// Candidate contact pairs drawn per object.
    #[arg(long, default_value_t = 20000)]
    candidates: usize,
    /// One JSON line per object instead of the table.
    #[arg(long)]
    json: bool,
}

impl DatagenCommand {
    pub fn run(self) -> anyhow::Result<u8> {
        match self {
            DatagenCommand::Assets(c) => c.run(),
        }
    }
}

impl AssetsCmd {
    fn run(self) -> anyhow::Result<u8> {
        std::fs::create_dir_all(&self.out).map_err(|e| InferError::Argument {
            what: "out",
            why: format!("cannot create {}: {e}", self.out.display()),
        })?;
        let cfg = AntipodalConfig {
            candidates: self.candidates,
            max_grasps: self.grasps,
            ..AntipodalConfig::default()
        };
        let assets = assets::builtin_assets();
        let library = acronym::write_library(&self.out, &assets, &cfg, self.seed)
            .map_err(InferError::from)?;
        if !self.json {
            println!("| object | parts | grasps | grasp points by ray | annotated |");
            println!("|---|---|---|---|---|");
        }
        for (asset, obj) in assets.iter().zip(&library) {
            let by_ray = obj.points.iter().filter(|(_, hit)| *hit).count();
            if self.json {
                let row = serde_json::json!({
                    "category": obj.category,
                    "object_id": obj.object_id,
                    "parts": asset.mesh.parts,
                    "grasps": obj.grasps.len(),
                    "grasp_points_by_ray": by_ray,
                    "sampled_idxs": obj.sampled,
                    "h5": obj.h5,
                });
                println!("{row}");
            } else {
                println!(
                    "| {} | {} | {} | {by_ray} | {} |",
                    obj.category,
                    asset.mesh.parts.join(", "),
                    obj.grasps.len(),
                    obj.sampled.len()
                );
            }
        }
        eprintln!("wrote {} objects to {}", library.len(), self.out.display());
        Ok(0)
    }
}

#[cfg(test)]
mod tests {
    use super::{parse_distance, parse_objects};

    #[test]
    fn objects_are_an_inclusive_range_or_one_count() {
        assert_eq!(parse_objects("6-11"), Ok((6, 11)));
        assert_eq!(parse_objects("1"), Ok((1, 1)));
        for bad in ["0-3", "4-2", "a-b", "", "3-"] {
            assert!(parse_objects(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_distance("0.25-1.25"), Ok((0.25, 1.25)));
        for bad in ["0-1", "1-0.5", "x-1", "0.5", "nan-1"] {
            assert!(parse_distance(bad).is_err(), "{bad}");
        }
    }
}
