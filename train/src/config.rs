//! The run config (TOML): every hyper-parameter of a run, unknown keys rejected. Defaults are the
//! GraspMolmo/Molmo fine-tuning recipe (betas 0.9/0.95, eps 1e-6, weight decay 0, warmup 200,
//! clip 1.0, lrs vit 5e-6 / connector 5e-6 / llm 1e-5, z-loss 1e-4, base embedding frozen).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

pub use crate::lora::{LoraConfig, LORA_TARGETS};

use crate::optim::{Component, GroupConfig};
use crate::{Result, TrainError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub model: ModelConfig,
    pub data: DataConfig,
    #[serde(default)]
    pub optim: OptimConfig,
    pub run: RunSettings,
    #[serde(default)]
    pub eval: Option<EvalConfig>,
    /// Train low-rank adapters on a frozen base instead of the weights themselves.
    #[serde(default)]
    pub lora: Option<LoraConfig>,
}

/// Where the starting weights come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// A model folder (config.json, safetensors, tokenizer.json, preprocessor_config.json).
    pub base: PathBuf,
    /// `pretrained` (the folder's weights) or `random` (seeded weights for `config`).
    #[serde(default = "default_init")]
    pub init: String,
    /// Architecture for `random` init (default: the base folder's config.json); the tokenizer and
    /// processor come from `base` (the processor from `preprocessor` when set).
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// A `preprocessor_config.json` to use instead of the base folder's (for a random init whose
    /// ViT takes another crop size); written into every checkpoint.
    #[serde(default)]
    pub preprocessor: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
    /// How a `random` init sets the ViT's patch position embeddings.
    #[serde(default)]
    pub positions: PositionInit,
}

/// The ViT position embedding of a random init (`[model] positions`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PositionInit {
    /// Seeded uniform at CLIP's `emb_dim^-0.5` standard deviation.
    #[default]
    Random,
    /// A 2-D cosine/sine code of each patch's row and column (a DCT basis over the crop's patch
    /// grid), so every patch token carries a position a linear read-out can decode from step 0;
    /// the class position stays random. Trained like the random one.
    Sincos,
}

impl ModelConfig {
    /// The processor config file of the run: `preprocessor`, else the base folder's.
    pub fn preprocessor_path(&self) -> PathBuf {
        self.preprocessor
            .clone()
            .unwrap_or_else(|| self.base.join("preprocessor_config.json"))
    }
}

fn default_init() -> String {
    "pretrained".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Seed of the mixture sampler and the style-prefix draws.
    #[serde(default)]
    pub seed: u64,
    /// Shares of source groups (`[data.groups] pointing = 0.20`): a source with `group = ".."`
    /// gets the group's share split by the square root of its size, as Molmo's
    /// `RootSizeMixture` does; sources without a group keep their `weight`.
    #[serde(default)]
    pub groups: std::collections::BTreeMap<String, f64>,
    pub sources: Vec<SourceConfig>,
}

/// One `[[data.sources]]` entry: what every source has (its name and share of the mixture) and,
/// under `kind`, what it reads with that kind's own fields (unknown fields of a kind are errors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceConfig {
    pub name: String,
    /// Share of the mixture (normalised over all sources); leave out for a source in a group.
    #[serde(default)]
    pub weight: f64,
    /// The group (`data.groups`) whose share this source takes part in.
    #[serde(default)]
    pub group: Option<String>,
    /// The size used for the square-root split within the group (default: the source's
    /// length; Molmo overrides PixMo-Cap with 50,000).
    #[serde(default)]
    pub size: Option<usize>,
    #[serde(flatten)]
    pub kind: SourceKind,
}

/// What a source reads, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum SourceKind {
    /// GraspMolmo's packaged samples (`{"image": .., "conversations": [..]}` per line).
    Jsonl(JsonlSourceConfig),
    /// The allenai/PRISM folder (or `graspmolmo datagen`'s output).
    Prism(PrismSourceConfig),
    /// A TaskGrasp-Image folder.
    TaskgraspImage(TaskGraspSourceConfig),
    /// Coloured shapes with "point to the red circle" prompts, rendered on the fly.
    SyntheticPointing(SyntheticSourceConfig),
    PixmoPoints(PixmoSourceConfig),
    PixmoCount(PixmoSourceConfig),
    PixmoCap(PixmoSourceConfig),
    PixmoCapQa(PixmoSourceConfig),
    PixmoAskModelAnything(PixmoSourceConfig),
    PixmoPointExplanations(PixmoSourceConfig),
    /// Any question/answer parquet set.
    ParquetQa(ParquetQaSourceConfig),
}

impl SourceKind {
    /// The `kind` name as written in the config.
    pub fn name(&self) -> &'static str {
        match self {
            SourceKind::Jsonl(_) => "jsonl",
            SourceKind::Prism(_) => "prism",
            SourceKind::TaskgraspImage(_) => "taskgrasp-image",
            SourceKind::SyntheticPointing(_) => "synthetic-pointing",
            SourceKind::PixmoPoints(_) => "pixmo-points",
            SourceKind::PixmoCount(_) => "pixmo-count",
            SourceKind::PixmoCap(_) => "pixmo-cap",
            SourceKind::PixmoCapQa(_) => "pixmo-cap-qa",
            SourceKind::PixmoAskModelAnything(_) => "pixmo-ask-model-anything",
            SourceKind::PixmoPointExplanations(_) => "pixmo-point-explanations",
            SourceKind::ParquetQa(_) => "parquet-qa",
        }
    }

    /// The PixMo set and its fields, for the six PixMo kinds.
    pub fn pixmo(
        &self,
    ) -> Option<(
        graspmolmo_data::datasets::pixmo::PixmoKind,
        &PixmoSourceConfig,
    )> {
        use graspmolmo_data::datasets::pixmo::PixmoKind as K;
        Some(match self {
            SourceKind::PixmoPoints(c) => (K::Points, c),
            SourceKind::PixmoCount(c) => (K::Count, c),
            SourceKind::PixmoCap(c) => (K::Cap, c),
            SourceKind::PixmoCapQa(c) => (K::CapQa, c),
            SourceKind::PixmoAskModelAnything(c) => (K::AskModelAnything, c),
            SourceKind::PixmoPointExplanations(c) => (K::PointExplanations, c),
            _ => return None,
        })
    }
}

/// `kind = "jsonl"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonlSourceConfig {
    /// The `.jsonl` file (image paths in it are relative to its folder).
    pub path: PathBuf,
}

/// `kind = "prism"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrismSourceConfig {
    pub path: PathBuf,
    /// `train` (default) or `test`.
    #[serde(default)]
    pub split: Option<String>,
    /// What an example asks and answers: `cot` (default: the task, answered with the chain of
    /// thought, as GraspMolmo trained), `point` (the task, the point alone) or `object` ("point
    /// to the object", answered "The mug is here." and the point; for one-object views, a
    /// curriculum's first stage).
    #[serde(default)]
    pub target: Option<String>,
}

/// `kind = "taskgrasp-image"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskGraspSourceConfig {
    pub path: PathBuf,
    /// The split mode: `t` (default), `o` or `i`.
    #[serde(default)]
    pub split: Option<String>,
    /// The fold (default 0).
    #[serde(default)]
    pub fold: Option<u32>,
    /// One example per positive grasp instead of the reference's last positive.
    #[serde(default)]
    pub all_positives: bool,
}

/// `kind = "synthetic-pointing"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticSourceConfig {
    /// Number of examples.
    pub count: usize,
    /// `[width, height]` (default [96, 72]).
    #[serde(default)]
    pub image_size: Option<(usize, usize)>,
    #[serde(default)]
    pub seed: u64,
    /// Shapes per scene, `[min, max]` (default [2, 3]).
    #[serde(default)]
    pub shapes: Option<(usize, usize)>,
    /// Shape radius range as a fraction of the image's short side, `[min, max]` (default
    /// [0.10, 0.18]).
    #[serde(default)]
    pub shape_radius: Option<(f64, f64)>,
    /// One background colour `[r, g, b]` for every scene (default: a random light colour per
    /// scene).
    #[serde(default)]
    pub background: Option<[u8; 3]>,
    /// Ask "point to the shape" without naming it (needs `shapes = [1, 1]`); the answer's
    /// colour and kind then come from the image.
    #[serde(default)]
    pub anonymous: bool,
}

/// The six PixMo kinds (`pixmo-points`, `pixmo-count`, `pixmo-cap`, `pixmo-cap-qa`,
/// `pixmo-ask-model-anything`, `pixmo-point-explanations`): the Hugging Face parquet shards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixmoSourceConfig {
    /// The dataset folder with `data/*.parquet`.
    pub path: PathBuf,
    /// Selects `<split>-*.parquet`.
    #[serde(default)]
    pub split: Option<String>,
    /// The image cache of `graspmolmo-train fetch-images`.
    pub images: PathBuf,
    /// PixMo-Points / PixMo-Count: `pointing` or `point_count` (defaults: point_count for
    /// PixMo-Points, pointing for PixMo-Count, as Molmo's `counting=False` gives them).
    #[serde(default)]
    pub style: Option<String>,
    /// PixMo-Cap: train on a random transcript instead of the caption.
    #[serde(default)]
    pub transcripts: bool,
}

/// `kind = "parquet-qa"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParquetQaSourceConfig {
    /// The dataset folder with `data/*.parquet`.
    pub path: PathBuf,
    #[serde(default)]
    pub split: Option<String>,
    /// Molmo's style of the set (`vqa2`, `text_vqa`, `chart_qa`, ...), which prefixes every
    /// question (`vqa2: <question>`).
    pub style: String,
    /// The question, answer and image columns (default question, answer, image).
    #[serde(default)]
    pub question_column: Option<String>,
    #[serde(default)]
    pub answer_column: Option<String>,
    #[serde(default)]
    pub image_column: Option<String>,
    /// The image cache for URL images.
    #[serde(default)]
    pub images: Option<PathBuf>,
}

impl SourceConfig {
    /// A prism source's `target` (default `cot`); an unknown name is an error naming the
    /// source.
    pub fn prism_target(
        &self,
        target: Option<&str>,
    ) -> Result<graspmolmo_data::datasets::prism::PrismTarget> {
        use graspmolmo_data::datasets::prism::PrismTarget;
        match target {
            None => Ok(PrismTarget::Cot),
            Some(t) => PrismTarget::parse(t).ok_or_else(|| {
                TrainError::Config(format!(
                    "data source {:?}: target {t:?} is not cot, point, object or named",
                    self.name
                ))
            }),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    #[serde(default = "vit_default")]
    pub vit: GroupConfig,
    #[serde(default = "connector_default")]
    pub connector: GroupConfig,
    #[serde(default = "llm_default")]
    pub llm: GroupConfig,
    #[serde(default = "warmup_default")]
    pub warmup_steps: u64,
    #[serde(default)]
    pub warmup_min_lr: f64,
    #[serde(default = "alpha_default")]
    pub alpha_f: f64,
    #[serde(default = "z_default")]
    pub z_loss_scale: f64,
    #[serde(default)]
    pub freeze: FreezeSpec,
}

fn vit_default() -> GroupConfig {
    GroupConfig::recipe(5e-6)
}
fn connector_default() -> GroupConfig {
    GroupConfig::recipe(5e-6)
}
fn llm_default() -> GroupConfig {
    GroupConfig::recipe(1e-5)
}
fn warmup_default() -> u64 {
    200
}
fn alpha_default() -> f64 {
    0.1
}
fn z_default() -> f64 {
    1e-4
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            vit: vit_default(),
            connector: connector_default(),
            llm: llm_default(),
            warmup_steps: warmup_default(),
            warmup_min_lr: 0.0,
            alpha_f: alpha_default(),
            z_loss_scale: z_default(),
            freeze: FreezeSpec::default(),
        }
    }
}

impl OptimConfig {
    pub fn groups(&self) -> std::collections::BTreeMap<Component, GroupConfig> {
        [
            (Component::Vit, self.vit),
            (Component::Connector, self.connector),
            (Component::Llm, self.llm),
        ]
        .into_iter()
        .collect()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSettings {
    /// Output folder: checkpoints/, metrics.jsonl, config.toml.
    pub out: PathBuf,
    pub max_steps: u64,
    /// Examples per optimizer step (run one at a time, gradients summed: gradient accumulation).
    #[serde(default = "batch_default")]
    pub batch_size: usize,
    /// Write a checkpoint every this many steps (and at the end).
    #[serde(default = "ckpt_default")]
    pub checkpoint_every: u64,
    /// Checkpoints kept (older ones are deleted after a newer one is complete).
    #[serde(default = "keep_default")]
    pub keep_last: usize,
    /// Stop when this many examples in a row fail to load.
    #[serde(default = "skip_default")]
    pub max_consecutive_skips: usize,
    /// `auto` (bf16 compute with f32 master weights on a GPU, f32 on the CPU), `f32` or `bf16`.
    #[serde(default)]
    pub precision: Precision,
    /// Shard the Adam moments over the ranks of a distributed run (ZeRO-1).
    #[serde(default)]
    pub zero1: bool,
    /// Components whose blocks keep only their inputs and are recomputed in backward
    /// (`"vit"`, `"decoder"`): activation memory for compute, the gradients unchanged.
    #[serde(default)]
    pub activation_checkpointing: std::collections::BTreeSet<crate::recompute::Checkpointed>,
}

fn batch_default() -> usize {
    8
}
fn ckpt_default() -> u64 {
    500
}
fn keep_default() -> usize {
    3
}
fn skip_default() -> usize {
    100
}

/// Held-out evaluation on a synthetic pointing set (point inside the target shape).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub every: u64,
    pub count: usize,
    pub seed: u64,
    pub image_size: (usize, usize),
    /// Shapes per scene, `[min, max]` (default [2, 3]).
    #[serde(default)]
    pub shapes: Option<(usize, usize)>,
    /// Shape radius range as a fraction of the image's short side (default [0.10, 0.18]).
    #[serde(default)]
    pub shape_radius: Option<(f64, f64)>,
    /// One background colour `[r, g, b]` for every scene (default: a random light one per scene).
    #[serde(default)]
    pub background: Option<[u8; 3]>,
}

/// A `shape_radius` range must satisfy 0.02 <= min <= max <= 0.45 (a shape fits the image).
fn check_radius(r: Option<(f64, f64)>, what: &str) -> Result<()> {
    match r {
        Some((lo, hi)) if !(0.02..=0.45).contains(&lo) || !(lo..=0.45).contains(&hi) => {
            Err(TrainError::Config(format!(
                "{what}: shape_radius [{lo}, {hi}] must satisfy 0.02 <= min <= max <= 0.45"
            )))
        }
        _ => Ok(()),
    }
}

impl RunConfig {
    /// Parses TOML; relative paths are taken relative to the config file's folder.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        let mut cfg = Self::from_toml(&text).map_err(|e| match e {
            TrainError::Config(m) => TrainError::Config(format!("{}: {m}", path.display())),
            other => other,
        })?;
        let root = path.parent().unwrap_or(Path::new("."));
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = root.join(&*p);
            }
        };
        fix(&mut cfg.model.base);
        if let Some(c) = &mut cfg.model.config {
            fix(c);
        }
        if let Some(c) = &mut cfg.model.preprocessor {
            fix(c);
        }
        fix(&mut cfg.run.out);
        for s in &mut cfg.data.sources {
            match &mut s.kind {
                SourceKind::Jsonl(c) => fix(&mut c.path),
                SourceKind::Prism(c) => fix(&mut c.path),
                SourceKind::TaskgraspImage(c) => fix(&mut c.path),
                SourceKind::SyntheticPointing(_) => {}
                SourceKind::ParquetQa(c) => {
                    fix(&mut c.path);
                    if let Some(i) = &mut c.images {
                        fix(i);
                    }
                }
                SourceKind::PixmoPoints(c)
                | SourceKind::PixmoCount(c)
                | SourceKind::PixmoCap(c)
                | SourceKind::PixmoCapQa(c)
                | SourceKind::PixmoAskModelAnything(c)
                | SourceKind::PixmoPointExplanations(c) => {
                    fix(&mut c.path);
                    fix(&mut c.images);
                }
            }
        }
        cfg.check()?;
        Ok(cfg)
    }

    pub fn from_toml(text: &str) -> Result<Self> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| TrainError::Config(e.to_string()))?;
        // Each source on its own first, so that an error names the source at fault (the
        // kind's fields are flattened into the entry, where the parser's position is lost).
        let sources = table
            .get("data")
            .and_then(|d| d.get("sources"))
            .and_then(|s| s.as_array());
        for s in sources.into_iter().flatten() {
            let name = s.get("name").and_then(|n| n.as_str()).unwrap_or("?");
            let kind = s.get("kind").and_then(|n| n.as_str());
            if s.get("target").is_some() && kind != Some("prism") {
                return Err(TrainError::Config(format!(
                    "data source {name:?}: target is a prism option"
                )));
            }
            if let Err(e) = s.clone().try_into::<SourceConfig>() {
                return Err(TrainError::Config(format!(
                    "data source {name:?}: {}",
                    e.message()
                )));
            }
        }
        let cfg: RunConfig = toml::from_str(text).map_err(|e| TrainError::Config(e.to_string()))?;
        Ok(cfg)
    }

    /// Checks values and that every file the run needs exists.
    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if !self.model.base.join("config.json").is_file() {
            return bad(format!(
                "model.base {} has no config.json",
                self.model.base.display()
            ));
        }
        if let Some(c) = &self.model.config {
            if !c.is_file() {
                return bad(format!("model.config {} does not exist", c.display()));
            }
        }
        if let Some(c) = &self.model.preprocessor {
            if !c.is_file() {
                return bad(format!("model.preprocessor {} does not exist", c.display()));
            }
        }
        if !matches!(self.model.init.as_str(), "pretrained" | "random") {
            return bad(format!(
                "model.init must be pretrained or random, not {:?}",
                self.model.init
            ));
        }
        if self.data.sources.is_empty() {
            return bad("data.sources is empty".into());
        }
        for s in &self.data.sources {
            let at = |m: String| bad(format!("data source {:?}: {m}", s.name));
            let folder = |p: &Path| match p.is_dir() {
                true => Ok(()),
                false => at(format!("{} is not a folder", p.display())),
            };
            match &s.kind {
                SourceKind::Jsonl(c) => {
                    if !c.path.is_file() {
                        return at(format!("{} does not exist", c.path.display()));
                    }
                }
                SourceKind::Prism(c) => {
                    folder(&c.path)?;
                    if !matches!(c.split.as_deref(), None | Some("train" | "test")) {
                        return at(format!(
                            "split {:?} is not train or test",
                            c.split.as_deref().unwrap_or("")
                        ));
                    }
                    s.prism_target(c.target.as_deref())?;
                }
                SourceKind::TaskgraspImage(c) => {
                    folder(&c.path)?;
                    if !matches!(c.split.as_deref(), None | Some("t" | "o" | "i")) {
                        return at(format!(
                            "split {:?} is not t, o or i",
                            c.split.as_deref().unwrap_or("")
                        ));
                    }
                }
                SourceKind::SyntheticPointing(c) => {
                    if c.count == 0 {
                        return at("count must be > 0".into());
                    }
                    check_radius(c.shape_radius, &format!("data source {:?}", s.name))?;
                    if c.anonymous && c.shapes != Some((1, 1)) {
                        return at("anonymous prompts need shapes = [1, 1] (\"point to the shape\" is ambiguous with several)".into());
                    }
                }
                SourceKind::ParquetQa(c) => folder(&c.path)?,
                k => {
                    let Some((kind, c)) = k.pixmo() else {
                        return at(format!("kind {} has no check", k.name()));
                    };
                    folder(&c.path)?;
                    use graspmolmo_data::datasets::pixmo::PixmoKind;
                    if matches!(kind, PixmoKind::Points | PixmoKind::Count)
                        && !matches!(c.style.as_deref(), None | Some("pointing" | "point_count"))
                    {
                        return at("style must be pointing or point_count".into());
                    }
                }
            }
            match &s.group {
                Some(g) if !self.data.groups.contains_key(g) => {
                    return bad(format!(
                        "data source {:?}: group {g:?} is not in data.groups",
                        s.name
                    ))
                }
                Some(_) if s.weight != 0.0 => {
                    return bad(format!(
                        "data source {:?}: a source in a group takes its share from the group; leave out weight",
                        s.name
                    ))
                }
                _ => {}
            }
        }
        if self.run.max_steps == 0 || self.run.batch_size == 0 || self.run.checkpoint_every == 0 {
            return bad(
                "run.max_steps, run.batch_size and run.checkpoint_every must be > 0".into(),
            );
        }
        if self.run.keep_last == 0 {
            return bad("run.keep_last must be >= 1".into());
        }
        if let Some(e) = &self.eval {
            check_radius(e.shape_radius, "eval")?;
        }
        if let Some(l) = &self.lora {
            if l.rank == 0 || l.targets.is_empty() || !l.alpha.is_finite() {
                return bad("lora: rank must be > 0, targets not empty, alpha finite".into());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
[model]
base = "m"
[data]
sources = [{ name = "s", kind = "synthetic-pointing", weight = 1.0, count = 10 }]
[run]
out = "o"
max_steps = 3
"#;

    #[test]
    fn defaults_are_the_recipe_and_unknown_keys_are_rejected() {
        let cfg = RunConfig::from_toml(MINIMAL).unwrap();
        assert_eq!(cfg.optim.vit.lr, 5e-6);
        assert_eq!(cfg.optim.llm.lr, 1e-5);
        assert_eq!(cfg.optim.llm.betas, (0.9, 0.95));
        assert_eq!(cfg.optim.warmup_steps, 200);
        assert_eq!(cfg.optim.z_loss_scale, 1e-4);
        assert!(cfg
            .optim
            .freeze
            .is_frozen("model.transformer.wte.embedding"));
        assert!(!cfg
            .optim
            .freeze
            .is_frozen("model.transformer.wte.new_embedding"));
        let err =
            RunConfig::from_toml(&MINIMAL.replace("max_steps = 3", "max_steps = 3\nmax_stepz = 4"))
                .unwrap_err();
        assert!(err.to_string().contains("max_stepz"), "{err}");
    }

    #[test]
    fn each_source_kind_takes_its_own_fields_and_an_error_names_the_source() {
        let with = |src: &str| {
            RunConfig::from_toml(&MINIMAL.replace(
                r#"{ name = "s", kind = "synthetic-pointing", weight = 1.0, count = 10 }"#,
                src,
            ))
        };
        let cfg = with(
            r#"{ name = "p", kind = "prism", weight = 1.0, path = "x", split = "test", target = "point" }"#,
        )
        .unwrap();
        let SourceKind::Prism(c) = &cfg.data.sources[0].kind else {
            panic!("{:?}", cfg.data.sources[0]);
        };
        assert_eq!(
            (c.path.as_path(), c.split.as_deref(), c.target.as_deref()),
            (Path::new("x"), Some("test"), Some("point"))
        );
        assert_eq!(cfg.data.sources[0].kind.name(), "prism");
        let cfg =
            with(r#"{ name = "c", kind = "pixmo-count", group = "g", path = "x", images = "i" }"#)
                .unwrap();
        let (kind, c) = cfg.data.sources[0].kind.pixmo().unwrap();
        assert_eq!(kind, graspmolmo_data::datasets::pixmo::PixmoKind::Count);
        assert_eq!(c.images, PathBuf::from("i"));
        for (src, why) in [
            // Another kind's field.
            (
                r#"{ name = "p", kind = "prism", path = "x", fold = 2 }"#,
                "fold",
            ),
            // A kind's required field.
            (r#"{ name = "p", kind = "prism" }"#, "path"),
            (
                r#"{ name = "q", kind = "parquet-qa", path = "x" }"#,
                "style",
            ),
            (
                r#"{ name = "c", kind = "pixmo-cap", path = "x" }"#,
                "images",
            ),
            (r#"{ name = "k", kind = "no-such-kind" }"#, "no-such-kind"),
        ] {
            let err = with(src).unwrap_err().to_string();
            let name = src.split('"').nth(1).unwrap();
            assert!(
                err.contains(&format!("data source {name:?}")) && err.contains(why),
                "{src}: {err}"
            );
        }
    }
}

/// Which tensors are not trained.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FreezeSpec {
    /// Weights whose name contains one of these (default: the base token embedding, as the
    /// original's `ft_embedding = "lm_head"`).
    #[serde(default = "default_frozen")]
    pub names: Vec<String>,
    /// Whole components: "vit", "connector", "llm".
    #[serde(default)]
    pub components: Vec<crate::optim::Component>,
}

fn default_frozen() -> Vec<String> {
    vec!["transformer.wte.embedding".into()]
}

impl Default for FreezeSpec {
    fn default() -> Self {
        Self {
            names: default_frozen(),
            components: vec![],
        }
    }
}

impl FreezeSpec {
    /// Nothing frozen (every tensor gets a gradient).
    pub fn none() -> Self {
        Self {
            names: vec![],
            components: vec![],
        }
    }

    pub fn is_frozen(&self, name: &str) -> bool {
        self.names.iter().any(|n| name.contains(n.as_str()))
            || self.components.contains(&crate::optim::component_of(name))
    }
}

/// Compute precision of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// bf16 compute on a GPU, f32 on the CPU.
    #[default]
    Auto,
    /// Everything in f32.
    F32,
    /// Mixed precision: f32 master weights and optimizer state, bf16 forward and backward.
    Bf16,
}

impl Precision {
    /// The compute dtype on `device`.
    pub fn compute_dtype(self, device: &Device) -> DType {
        match self {
            Precision::Auto if device.is_cpu() => DType::F32,
            Precision::Auto | Precision::Bf16 => DType::BF16,
            Precision::F32 => DType::F32,
        }
    }
}
