//! The run config (TOML): every hyper-parameter of a run, unknown keys rejected. Defaults are the
//! GraspMolmo/Molmo fine-tuning recipe (betas 0.9/0.95, eps 1e-6, weight decay 0, warmup 200,
//! clip 1.0, lrs vit 5e-6 / connector 5e-6 / llm 1e-5, z-loss 1e-4, base embedding frozen).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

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

/// LoRA (`W x + alpha / rank * B A x` on the target linears of the decoder blocks); adapters are
/// saved in the PEFT layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    #[serde(default = "lora_rank")]
    pub rank: usize,
    #[serde(default = "lora_alpha")]
    pub alpha: f64,
    /// Linear layers of the decoder blocks to adapt (module names).
    #[serde(default = "lora_targets")]
    pub targets: Vec<String>,
    /// Seed of the A matrices' initialisation (B starts at zero).
    #[serde(default)]
    pub seed: u64,
}

fn lora_rank() -> usize {
    16
}
fn lora_alpha() -> f64 {
    32.0
}
fn lora_targets() -> Vec<String> {
    LORA_TARGETS.iter().map(|s| s.to_string()).collect()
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

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceConfig {
    pub name: String,
    /// `jsonl` (GraspMolmo's packaged samples, `path`), `prism` (the allenai/PRISM folder,
    /// `path`, `split`, `target`), `taskgrasp-image` (the TaskGrasp-Image folder, `path`, `split`
    /// mode, `fold`, `all_positives`) or `synthetic-pointing`.
    pub kind: String,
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
    /// PixMo sets and `parquet-qa` with URLs: the image cache of `graspmolmo-train fetch-images`.
    #[serde(default)]
    pub images: Option<PathBuf>,
    /// PixMo-Points / PixMo-Count: `pointing` or `point_count` (defaults: point_count for
    /// PixMo-Points, pointing for PixMo-Count, as Molmo's `counting=False` gives them);
    /// `parquet-qa` (required): Molmo's style of the set (`vqa2`, `text_vqa`, `chart_qa`, ...),
    /// which prefixes every question (`vqa2: <question>`).
    #[serde(default)]
    pub style: Option<String>,
    /// PixMo-Cap: train on a random transcript instead of the caption.
    #[serde(default)]
    pub transcripts: bool,
    /// `parquet-qa`: the question, answer and image columns (default question, answer, image).
    #[serde(default)]
    pub question_column: Option<String>,
    #[serde(default)]
    pub answer_column: Option<String>,
    #[serde(default)]
    pub image_column: Option<String>,
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// synthetic-pointing: number of examples, image size and seed.
    #[serde(default)]
    pub count: Option<usize>,
    #[serde(default)]
    pub image_size: Option<(usize, usize)>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// synthetic-pointing: shapes per scene, `[min, max]` (default [2, 3]).
    #[serde(default)]
    pub shapes: Option<(usize, usize)>,
    /// synthetic-pointing: shape radius range as a fraction of the image's short side,
    /// `[min, max]` (default [0.10, 0.18]).
    #[serde(default)]
    pub shape_radius: Option<(f64, f64)>,
    /// synthetic-pointing: one background colour `[r, g, b]` for every scene (default: a random
    /// light colour per scene).
    #[serde(default)]
    pub background: Option<[u8; 3]>,
    /// synthetic-pointing: ask "point to the shape" without naming it (needs `shapes = [1, 1]`);
    /// the answer's colour and kind then come from the image.
    #[serde(default)]
    pub anonymous: bool,
    /// prism: `train` (default) or `test`; taskgrasp-image: the split mode, `t` (default), `o`, `i`.
    #[serde(default)]
    pub split: Option<String>,
    /// taskgrasp-image: the fold (default 0).
    #[serde(default)]
    pub fold: Option<u32>,
    /// prism: what an example asks and answers: `cot` (default: the task, answered with the
    /// chain of thought, as GraspMolmo trained), `point` (the task, the point alone) or `object`
    /// ("point to the object", answered "The mug is here." and the point; for one-object views,
    /// a curriculum's first stage).
    #[serde(default)]
    pub target: Option<String>,
    /// taskgrasp-image: one example per positive grasp instead of the reference's last positive.
    #[serde(default)]
    pub all_positives: bool,
}

impl SourceConfig {
    /// A prism source's `target` (default `cot`); an unknown name is an error naming the source.
    pub fn prism_target(&self) -> Result<graspmolmo_data::datasets::prism::PrismTarget> {
        use graspmolmo_data::datasets::prism::PrismTarget;
        match self.target.as_deref() {
            None => Ok(PrismTarget::Cot),
            Some(t) => PrismTarget::parse(t).ok_or_else(|| {
                TrainError::Config(format!(
                    "data source {:?}: target {t:?} is not cot, point or object",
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
            if let Some(p) = &mut s.path {
                fix(p);
            }
            if let Some(p) = &mut s.images {
                fix(p);
            }
        }
        cfg.check()?;
        Ok(cfg)
    }

    pub fn from_toml(text: &str) -> Result<Self> {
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
            if s.target.is_some() && s.kind != "prism" {
                return bad(format!(
                    "data source {:?}: target is a prism option",
                    s.name
                ));
            }
            match s.kind.as_str() {
                "jsonl" => match &s.path {
                    Some(p) if p.is_file() => {}
                    Some(p) => {
                        return bad(format!(
                            "data source {:?}: {} does not exist",
                            s.name,
                            p.display()
                        ))
                    }
                    None => return bad(format!("data source {:?} (jsonl) needs a path", s.name)),
                },
                "prism" | "taskgrasp-image" => {
                    let Some(p) = &s.path else {
                        return bad(format!("data source {:?} ({}) needs a path", s.name, s.kind));
                    };
                    if !p.is_dir() {
                        return bad(format!(
                            "data source {:?}: {} is not a folder",
                            s.name,
                            p.display()
                        ));
                    }
                    let split_ok = match (s.kind.as_str(), s.split.as_deref()) {
                        (_, None) => true,
                        ("prism", Some(v)) => matches!(v, "train" | "test"),
                        (_, Some(v)) => matches!(v, "t" | "o" | "i"),
                    };
                    if !split_ok {
                        return bad(format!(
                            "data source {:?}: split {:?} is not {}",
                            s.name,
                            s.split.as_deref().unwrap_or(""),
                            if s.kind == "prism" { "train or test" } else { "t, o or i" }
                        ));
                    }
                    if s.kind == "prism" {
                        s.prism_target()?;
                    }
                }
                "synthetic-pointing" => {
                    if s.count.unwrap_or(0) == 0 {
                        return bad(format!("data source {:?}: count must be > 0", s.name));
                    }
                    check_radius(s.shape_radius, &format!("data source {:?}", s.name))?;
                    if s.anonymous && s.shapes != Some((1, 1)) {
                        return bad(format!(
                            "data source {:?}: anonymous prompts need shapes = [1, 1] (\"point to the shape\" is ambiguous with several)",
                            s.name
                        ));
                    }
                }
                k if k == "parquet-qa" || graspmolmo_data::datasets::pixmo::PixmoKind::parse(k).is_some() => {
                    let Some(p) = &s.path else {
                        return bad(format!("data source {:?} ({k}) needs a path (the dataset folder)", s.name));
                    };
                    if !p.is_dir() {
                        return bad(format!("data source {:?}: {} is not a folder", s.name, p.display()));
                    }
                    if k != "parquet-qa" && s.images.is_none() {
                        return bad(format!(
                            "data source {:?} ({k}) needs images = the cache folder of `graspmolmo-train fetch-images`",
                            s.name
                        ));
                    }
                    if k == "parquet-qa" && s.style.is_none() {
                        return bad(format!(
                            "data source {:?} (parquet-qa) needs style, Molmo's style name of the set (vqa2, text_vqa, chart_qa, ...)",
                            s.name
                        ));
                    }
                    if matches!(k, "pixmo-points" | "pixmo-count")
                        && !matches!(s.style.as_deref(), None | Some("pointing" | "point_count"))
                    {
                        return bad(format!(
                            "data source {:?}: style must be pointing or point_count",
                            s.name
                        ));
                    }
                }
                k => {
                    return bad(format!(
                        "data source {:?}: unknown kind {k:?} (jsonl, prism, taskgrasp-image, synthetic-pointing, parquet-qa, {})",
                        s.name,
                        graspmolmo_data::datasets::pixmo::PixmoKind::NAMES.join(", ")
                    ))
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
}

/// Linear layers LoRA adapts by default: the decoder's attention and MLP projections.
pub const LORA_TARGETS: [&str; 4] = ["att_proj", "attn_out", "ff_proj", "ff_out"];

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
