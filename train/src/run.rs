//! A training run: the config's model, data mixture and optimizer, the step loop with a progress
//! bar and a JSON-lines metrics file, checkpoints every N steps and at the end, held-out pointing
//! evaluation, and `--resume` from the newest complete checkpoint, continuing bit for bit.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use graspmolmo_data::{Processor, ProcessorConfig};
use graspmolmo_model::{GenerationConfig, ImageInputs};
use serde::Serialize;

use crate::batch::{tokenize, TrainExample};
use crate::checkpoint::{self, TrainerState};
use crate::config::{EvalConfig, RunConfig, SourceKind};
use crate::data::sources::{ParquetQaSource, PixmoSource, PrismSource, TaskGraspSource};
use crate::data::synthetic::{SyntheticPointing, DEFAULT_RADIUS, DEFAULT_SHAPES};
use crate::data::{Dataset, JsonlDataset, MixtureSampler, SplitMix64};
use crate::dist::parallel::DataParallel;
use crate::dist::{Collective, SingleProcess};
use crate::optim::{Optimizer, Schedule};
use crate::trainer::{StepReport, TrainModel};
use crate::{Result, TrainError};
use graspmolmo_data::datasets::prism::Split;

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct MetricsLine {
    #[serde(flatten)]
    pub report: StepReport,
    pub source_names: Vec<String>,
    pub tokens: usize,
    pub tokens_per_s: f64,
    pub step_s: f64,
    pub skipped_examples: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval_point_accuracy: Option<f64>,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub last_checkpoint: Option<PathBuf>,
    pub final_loss: Option<f32>,
    pub skipped_examples: u64,
    pub eval_point_accuracy: Vec<(u64, f64)>,
}

pub struct Run {
    pub cfg: RunConfig,
    pub model: TrainModel,
    pub optimizer: Optimizer,
    /// The data-parallel step (one process: trivial collectives).
    pub par: DataParallel,
    pub sampler: MixtureSampler,
    pub style_rng: SplitMix64,
    pub sources: Vec<Box<dyn Dataset>>,
    pub processor: Processor,
    pub skipped: u64,
    pub tokens_seen: f64,
    device: Device,
    /// Rank 0's lock on `run.out` (graspmolmo_data::lock): no second run writes into it.
    _lock: Option<graspmolmo_data::lock::FolderLock>,
}

/// The configured sources, in config order.
pub fn build_sources(cfg: &RunConfig) -> Result<Vec<Box<dyn Dataset>>> {
    cfg.data
        .sources
        .iter()
        .map(|s| -> Result<Box<dyn Dataset>> {
            Ok(match &s.kind {
                SourceKind::Jsonl(c) => Box::new(JsonlDataset::open(&s.name, &c.path)?),
                SourceKind::Prism(c) => {
                    let split = Split::parse(c.split.as_deref().unwrap_or("train"))
                        .ok_or_else(|| TrainError::Config(format!("{}: bad split", s.name)))?;
                    let target = s.prism_target(c.target.as_deref())?;
                    Box::new(PrismSource::open(&s.name, &c.path, split, target)?)
                }
                SourceKind::TaskgraspImage(c) => Box::new(TaskGraspSource::open(
                    &s.name,
                    &c.path,
                    c.split.as_deref().unwrap_or("t"),
                    c.fold.unwrap_or(0),
                    c.all_positives,
                )?),
                SourceKind::ParquetQa(c) => Box::new(ParquetQaSource::open(
                    &s.name,
                    &c.path,
                    c.split.as_deref(),
                    (
                        c.question_column.as_deref().unwrap_or("question"),
                        c.answer_column.as_deref().unwrap_or("answer"),
                        c.image_column.as_deref().unwrap_or("image"),
                    ),
                    c.images.as_deref(),
                    &c.style,
                )?),
                SourceKind::SyntheticPointing(c) => {
                    Box::new(SyntheticPointing::from_config(&s.name, c))
                }
                k => {
                    let (kind, c) = k.pixmo().ok_or_else(|| {
                        TrainError::Config(format!("{}: kind {} has no reader", s.name, k.name()))
                    })?;
                    Box::new(PixmoSource::open(
                        &s.name,
                        kind,
                        &c.path,
                        c.split.as_deref(),
                        &c.images,
                        c.style.as_deref(),
                        c.transcripts,
                    )?)
                }
            })
        })
        .collect()
}

impl Run {
    /// Sets up a fresh run in one process, or continues from `resume` (a checkpoint folder, or a
    /// run folder whose newest complete checkpoint is used).
    pub fn new(cfg: RunConfig, resume: Option<&Path>, device: &Device) -> Result<Self> {
        Self::distributed(cfg, resume, device, Box::new(SingleProcess))
    }

    /// Like [`new`](Self::new), as one rank of a data-parallel run over `comm`. Every rank
    /// builds the same model and sampler; each trains on its share of every global batch.
    pub fn distributed(
        cfg: RunConfig,
        resume: Option<&Path>,
        device: &Device,
        comm: Box<dyn Collective>,
    ) -> Result<Self> {
        cfg.check()?;
        let lock = match comm.rank() {
            0 => {
                let l =
                    graspmolmo_data::lock::FolderLock::acquire(&cfg.run.out, "graspmolmo-train")?;
                if let Some(h) = &l.took_over {
                    tracing::warn!(
                        "took over the lock of {} left by {h}, which ended without releasing it",
                        cfg.run.out.display()
                    );
                }
                Some(l)
            }
            _ => None,
        };
        let sources = build_sources(&cfg)?;
        let lens: Vec<usize> = sources.iter().map(|s| s.len()).collect();
        let weights = crate::data::mixture_weights(&cfg.data, &lens)?;
        let mut sampler = MixtureSampler::new(&weights, &lens, cfg.data.seed)?;
        let mut processor = Processor::from_dir(&cfg.model.base)?;
        if let Some(pc) = &cfg.model.preprocessor {
            processor.config = ProcessorConfig::from_file(pc)?;
        }
        let freeze = &cfg.optim.freeze;
        let schedule = Schedule {
            warmup_steps: cfg.optim.warmup_steps,
            warmup_min_lr: cfg.optim.warmup_min_lr,
            alpha_f: cfg.optim.alpha_f,
            max_steps: cfg.run.max_steps,
        };
        let ckpt_root = cfg.run.out.join("checkpoints");
        let resume_dir = match resume {
            None => None,
            Some(p) if p.join(checkpoint::STATE_FILE).is_file() => {
                // A checkpoint named on the command line: a damaged file is an error naming it.
                graspmolmo_weights::checksums::verify(p)?;
                Some(p.to_path_buf())
            }
            Some(p) => Some(
                checkpoint::latest_verified(&p.join("checkpoints"))
                    .or_else(|| checkpoint::latest_verified(p))
                    .ok_or_else(|| TrainError::Checkpoint {
                        path: p.to_path_buf(),
                        reason: "no complete (and undamaged) checkpoint to resume from".into(),
                    })?,
            ),
        };
        let (mut model, state) = match &resume_dir {
            Some(dir) if cfg.lora.is_some() => (
                TrainModel::from_dir(&cfg.model.base, freeze, device)?,
                Some(checkpoint::read_state(dir)?),
            ),
            Some(dir) => (
                TrainModel::from_dir(dir, freeze, device)?,
                Some(checkpoint::read_state(dir)?),
            ),
            None => {
                if checkpoint::latest(&ckpt_root).is_some() {
                    return Err(TrainError::Config(format!(
                        "{} already holds checkpoints; pass --resume {} to continue, or choose another run.out",
                        ckpt_root.display(),
                        cfg.run.out.display()
                    )));
                }
                let m = match cfg.model.init.as_str() {
                    "random" => {
                        let path = cfg
                            .model
                            .config
                            .clone()
                            .unwrap_or_else(|| cfg.model.base.join("config.json"));
                        TrainModel::random_with(
                            &path,
                            cfg.model.seed,
                            cfg.model.positions,
                            freeze,
                            device,
                        )?
                    }
                    _ => TrainModel::from_dir(&cfg.model.base, freeze, device)?,
                };
                (m, None)
            }
        };
        let crop = model.model.config().vision.image_default_input_size;
        if processor.config.base_image_input_size != crop {
            return Err(TrainError::Config(format!(
                "the processor cuts {:?} crops ({}) but the model's ViT takes {crop:?}: set model.preprocessor to a preprocessor_config.json with base_image_input_size {crop:?}",
                processor.config.base_image_input_size,
                cfg.model.preprocessor_path().display()
            )));
        }
        model.set_compute_dtype(cfg.run.precision.compute_dtype(device))?;
        model.recompute = crate::recompute::Recompute::of(&cfg.run.activation_checkpointing);
        if let Some(l) = &cfg.lora {
            let saved = match &resume_dir {
                Some(dir) => Some(checkpoint::read_adapters(dir, device)?),
                None => None,
            };
            model = model.with_lora(l, saved.as_ref())?;
        }
        // ZeRO-1 with half-precision compute: every rank holds the trained weights in that
        // precision, and only its shard of the f32 master weights (beside its moments).
        let compute = model.compute_dtype();
        let masters = match cfg.run.zero1 && compute != DType::F32 && cfg.lora.is_none() {
            true => Some(model.hold_trained_in(compute)?),
            false => None,
        };
        let mut optimizer = Optimizer::new(model.trained.clone(), cfg.optim.groups(), schedule)?;
        let mut par = DataParallel::new(comm, cfg.run.zero1, &optimizer);
        let mut style_rng = SplitMix64(cfg.data.seed ^ 0x0057_171E);
        let (mut skipped, mut tokens_seen) = (0, 0.0);
        if let (Some(dir), Some(s)) = (&resume_dir, &state) {
            match (s.zero1, cfg.run.zero1) {
                (true, true) => par.zero = Some(checkpoint::restore_zero(dir, &par.layout, par.rank())?),
                (false, false) => checkpoint::restore_optimizer(dir, &mut optimizer, device)?,
                (saved, now) => {
                    return Err(TrainError::Config(format!(
                        "{} was written with run.zero1 = {saved}; resume it with the same setting (this run has {now})",
                        dir.display()
                    )))
                }
            }
            optimizer.step = s.step;
            sampler.state = s.sampler.clone();
            style_rng = s.style_rng;
            skipped = s.skipped_examples;
            tokens_seen = s.tokens_seen;
            if par.rank() == 0 {
                truncate_metrics(&cfg.run.out.join("metrics.jsonl"), s.step)?;
            }
            tracing::info!("resuming from {} (step {})", dir.display(), s.step);
        }
        if let Some(m) = masters {
            par.keep_masters(&m)?;
        }
        Ok(Self {
            cfg,
            model,
            optimizer,
            par,
            sampler,
            style_rng,
            sources,
            processor,
            skipped,
            tokens_seen,
            device: device.clone(),
            _lock: lock,
        })
    }

    pub fn step(&self) -> u64 {
        self.optimizer.step
    }

    fn state(&self) -> TrainerState {
        TrainerState {
            step: self.optimizer.step,
            sampler: self.sampler.state.clone(),
            style_rng: self.style_rng,
            skipped_examples: self.skipped,
            tokens_seen: self.tokens_seen,
            world_size: self.par.world(),
            zero1: self.par.zero.is_some(),
        }
    }

    /// The next `batch_size` usable examples; examples that fail to load are skipped and counted.
    fn next_batch(&mut self) -> Result<Vec<TrainExample>> {
        let mut out = Vec::with_capacity(self.cfg.run.batch_size);
        let mut consecutive = 0;
        while out.len() < self.cfg.run.batch_size {
            let (s, i) = self.sampler.draw();
            let ex = self.sources[s]
                .get_with(i, &mut self.style_rng)
                .and_then(|e| tokenize(&self.processor, &e, s, &mut self.style_rng, &self.device));
            match ex {
                Ok(e) => {
                    consecutive = 0;
                    out.push(e);
                }
                Err(e) => {
                    self.skipped += 1;
                    consecutive += 1;
                    tracing::warn!("skipping example {i} of {}: {e}", self.sources[s].name());
                    if consecutive >= self.cfg.run.max_consecutive_skips {
                        return Err(TrainError::Example {
                            source_name: self.sources[s].name().to_string(),
                            index: i,
                            reason: format!(
                                "{consecutive} examples in a row failed to load; last: {e}"
                            ),
                        });
                    }
                }
            }
        }
        Ok(out)
    }

    /// Writes a checkpoint now and prunes old ones.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let root = self.cfg.run.out.join("checkpoints");
        let dir = checkpoint::save(
            &root,
            &self.cfg.model,
            &self.model,
            &self.optimizer,
            &self.state(),
            &self.par,
        )?;
        if self.par.rank() == 0 {
            checkpoint::prune(&root, self.cfg.run.keep_last)?;
        }
        self.par.comm.barrier()?;
        Ok(dir)
    }

    /// Trains until `run.max_steps` (or `stop_at`, if smaller). Only rank 0 writes metrics, the
    /// config copy and the progress bar.
    pub fn train(&mut self, stop_at: Option<u64>, progress: bool) -> Result<RunSummary> {
        let end = stop_at.map_or(self.cfg.run.max_steps, |s| s.min(self.cfg.run.max_steps));
        let lead = self.par.rank() == 0;
        std::fs::create_dir_all(&self.cfg.run.out).map_err(|source| TrainError::Io {
            path: self.cfg.run.out.clone(),
            source,
        })?;
        let metrics_path = self.cfg.run.out.join("metrics.jsonl");
        let mut metrics = if lead {
            let cfg_copy = self.cfg.run.out.join("config.toml");
            if let Ok(text) = toml::to_string_pretty(&self.cfg) {
                graspmolmo_weights::fsutil::write_atomic(&cfg_copy, text.as_bytes())?;
            }
            Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&metrics_path)
                    .map_err(|source| TrainError::Io {
                        path: metrics_path.clone(),
                        source,
                    })?,
            )
        } else {
            None
        };
        let bar = if progress && lead {
            indicatif::ProgressBar::new(end)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} steps {msg} [{elapsed} < {eta}]",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(self.step());
        let names: Vec<String> = self.sources.iter().map(|s| s.name().to_string()).collect();
        let mut summary = RunSummary {
            steps: self.step(),
            last_checkpoint: None,
            final_loss: None,
            skipped_examples: self.skipped,
            eval_point_accuracy: vec![],
        };
        while self.step() < end {
            self.par.comm.set_step(self.step());
            let t = Instant::now();
            let batch = self.next_batch()?;
            let tokens: usize = batch.iter().map(|e| e.input_ids.len()).sum();
            let local = self.par.share(batch);
            let report = self.par.step(
                &self.model,
                &mut self.optimizer,
                &local,
                self.sources.len(),
                self.cfg.optim.z_loss_scale,
            )?;
            let step_s = t.elapsed().as_secs_f64();
            self.tokens_seen += tokens as f64;
            let eval = match &self.cfg.eval {
                Some(e) if lead && (self.step().is_multiple_of(e.every) || self.step() == end) => {
                    let acc = self.evaluate(e)?;
                    summary.eval_point_accuracy.push((self.step(), acc));
                    Some(acc)
                }
                _ => None,
            };
            bar.set_message(format!(
                "loss {:.4} | {:.0} tok/s{}",
                report.total_loss,
                tokens as f64 / step_s,
                eval.map_or(String::new(), |a| format!(" | eval {:.0}%", 100.0 * a))
            ));
            bar.set_position(self.step());
            summary.final_loss = Some(report.total_loss);
            let line = MetricsLine {
                report,
                source_names: names.clone(),
                tokens,
                tokens_per_s: tokens as f64 / step_s,
                step_s,
                skipped_examples: self.skipped,
                eval_point_accuracy: eval,
            };
            if let Some(metrics) = metrics.as_mut() {
                let mut json =
                    serde_json::to_vec(&line).map_err(|e| TrainError::Config(e.to_string()))?;
                json.push(b'\n');
                metrics
                    .write_all(&json)
                    .and_then(|_| metrics.flush())
                    .map_err(|source| TrainError::Io {
                        path: metrics_path.clone(),
                        source,
                    })?;
            }
            if self.step().is_multiple_of(self.cfg.run.checkpoint_every) || self.step() == end {
                summary.last_checkpoint = Some(self.save_checkpoint()?);
            }
        }
        bar.finish_and_clear();
        summary.steps = self.step();
        summary.skipped_examples = self.skipped;
        Ok(summary)
    }

    /// Share of held-out synthetic pointing examples whose greedy answer points inside the target.
    pub fn evaluate(&self, e: &EvalConfig) -> Result<f64> {
        let (lo, hi) = e.shapes.unwrap_or(DEFAULT_SHAPES);
        let (rmin, rmax) = e.shape_radius.unwrap_or(DEFAULT_RADIUS);
        let set = SyntheticPointing::new("eval", e.seed, e.count, e.image_size.0, e.image_size.1)
            .with_shapes(lo, hi)
            .with_radius(rmin, rmax)
            .with_background(e.background);
        // With LoRA the adapters are only in the compute model.
        let adapted = match self.model.lora {
            Some(_) => self.model.compute_model()?,
            None => None,
        };
        let model = adapted.as_ref().unwrap_or(&self.model.model);
        evaluate_pointing(model, &self.processor, &set, &self.device)
    }
}

/// Greedy answers on every example of `set`; the share that points inside the asked-for shape.
pub fn evaluate_pointing(
    model: &graspmolmo_model::Molmo,
    processor: &Processor,
    set: &SyntheticPointing,
    device: &Device,
) -> Result<f64> {
    let all: Vec<usize> = (0..set.len).collect();
    evaluate_pointing_scenes(model, processor, set, &all, device)
}

/// Like [`evaluate_pointing`], over the scenes `indices` of `set`.
pub fn evaluate_pointing_scenes(
    model: &graspmolmo_model::Molmo,
    processor: &Processor,
    set: &SyntheticPointing,
    indices: &[usize],
    device: &Device,
) -> Result<f64> {
    let cfg = GenerationConfig {
        max_new_tokens: 48,
        ..Default::default()
    };
    let mut hits = 0;
    for &i in indices {
        let scene = set.scene(i);
        let (prompt, _) = set.texts(&scene);
        let inputs = processor.process(&scene.image, &prompt)?;
        let n = inputs.n_crops;
        let image = ImageInputs::single(
            Tensor::from_vec(
                inputs.images.clone(),
                (n, inputs.patches_per_crop, inputs.patch_dim),
                device,
            )?,
            Some(Tensor::from_vec(
                inputs.image_masks.clone(),
                (n, inputs.patches_per_crop),
                device,
            )?),
            &inputs
                .image_input_idx
                .iter()
                .map(|&v| v as i64)
                .collect::<Vec<_>>(),
        )?;
        let encoded = model.encode_image(&image)?;
        let gen = model.generate(&inputs.input_ids, Some(&encoded), &cfg)?;
        let text = processor.tokenizer.decode(&gen.tokens, true)?;
        if set.is_hit(&scene, &text) {
            hits += 1;
        }
    }
    Ok(hits as f64 / indices.len().max(1) as f64)
}

/// Drops metrics lines of steps after `step` (a resumed run rewrites them).
fn truncate_metrics(path: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    graspmolmo_weights::fsutil::write_atomic(path, kept.as_bytes())?;
    Ok(())
}
