//! Checkpoints: `<out>/checkpoints/step-000010/` in the Hugging Face layout (config.json,
//! model.safetensors, the tokenizer and processor files), so `graspmolmo predict --model` loads it
//! directly, with `optimizer.safetensors` (AdamW moments) and `trainer_state.json` (step, sampler
//! position, RNG state) beside it. Each is written into a hidden `.step-*.partial` folder, every
//! file fsynced, then renamed into place: a killed write leaves only the partial folder, which is
//! never picked up.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use graspmolmo_weights::checkpoint::{write_safetensors_streaming, SafetensorsEntry};
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::data::{SamplerState, SplitMix64};
use crate::optim::Optimizer;
use crate::trainer::TrainModel;
use crate::{Result, TrainError};

/// Files copied from the base model folder when present (the processor config from
/// `model.preprocessor` when set).
const MODEL_FILES: [&str; 6] = [
    "config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "preprocessor_config.json",
    "generation_config.json",
];

pub const STATE_FILE: &str = "trainer_state.json";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// Environment variable for fault-injection tests: during the N-th checkpoint write of the
/// process, stall (after the weights are written, before the rename) so a test can kill it.
pub const STALL_ENV: &str = "GRASPMOLMO_TRAIN_STALL_IN_CHECKPOINT";

/// Everything besides weights and moments needed to continue a run exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub step: u64,
    pub sampler: SamplerState,
    pub style_rng: SplitMix64,
    pub skipped_examples: u64,
    pub tokens_seen: f64,
    /// Processes of the run that wrote it (1 for older checkpoints).
    #[serde(default = "one")]
    pub world_size: usize,
    /// Whether the moments are ZeRO-1 shards (`optimizer-zero-*.safetensors`).
    #[serde(default)]
    pub zero1: bool,
}

fn one() -> usize {
    1
}

/// The ZeRO-1 layout file: which flat range each shard file holds.
pub const ZERO_LAYOUT_FILE: &str = "optimizer-zero.json";

/// The shard file of one rank.
pub fn zero_shard_file(rank: usize, world: usize) -> String {
    format!("optimizer-zero-{rank:03}-of-{world:03}.safetensors")
}

/// How the shard files of a checkpoint cut the flat vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZeroLayout {
    pub world: usize,
    pub shard_len: usize,
    pub total: usize,
    pub segments: Vec<crate::flat::Segment>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn fsync(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

/// The checkpoint folder name of a step.
pub fn step_dir_name(step: u64) -> String {
    format!("step-{step:06}")
}

/// The step of a checkpoint folder name (`step-000010` -> 10); `None` for any other name.
pub fn parse_step_dir_name(name: &str) -> Option<u64> {
    name.strip_prefix("step-")?.parse().ok()
}

static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Writes the checkpoint of `step` under `root` atomically; returns its folder. Every rank
/// calls it: rank 0 writes the model, the trainer state and (unsharded) the moments; with ZeRO-1
/// every rank writes its shard of the moments into the same partial folder before rank 0 renames
/// it into place.
pub fn save(
    root: &Path,
    files: &ModelConfig,
    model: &TrainModel,
    optimizer: &Optimizer,
    state: &TrainerState,
    par: &crate::dist::parallel::DataParallel,
) -> Result<PathBuf> {
    let comm = par.comm.as_ref();
    let lead = comm.rank() == 0;
    // Half-precision weights on the ranks: the model file gets the gathered f32 masters.
    let gathered = par.zero.as_ref().is_some_and(|z| z.master.is_some());
    let name = step_dir_name(state.step);
    let target = root.join(&name);
    let partial = root.join(format!(".{name}.partial"));
    if lead {
        std::fs::create_dir_all(root).map_err(io(root))?;
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(io(&partial))?;
        }
        std::fs::create_dir_all(&partial).map_err(io(&partial))?;
        match gathered {
            true => write_model_files(&partial, files, &model.config_json)?,
            false => write_model(&partial, files, model)?,
        }
        let nth = WRITES.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
        if std::env::var(STALL_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            == Some(nth)
        {
            eprintln!("STALLING IN CHECKPOINT WRITE {nth} ({})", partial.display());
            std::thread::sleep(std::time::Duration::from_secs(600));
        }
        if par.zero.is_none() {
            let mut moments: HashMap<String, Tensor> = HashMap::new();
            for p in &optimizer.params {
                if let (Some(m), Some(v)) = (&p.exp_avg, &p.exp_avg_sq) {
                    moments.insert(format!("exp_avg.{}", p.name), m.clone());
                    moments.insert(format!("exp_avg_sq.{}", p.name), v.clone());
                }
            }
            let opath = partial.join(OPTIMIZER_FILE);
            candle_core::safetensors::save(&moments, &opath)?;
            fsync(&opath)?;
        } else {
            let layout = ZeroLayout {
                world: comm.world_size(),
                shard_len: par.layout.shard_len(),
                total: par.layout.total,
                segments: par.layout.segments.clone(),
            };
            let lpath = partial.join(ZERO_LAYOUT_FILE);
            let json = serde_json::to_vec_pretty(&layout).map_err(|e| TrainError::Checkpoint {
                path: lpath.clone(),
                reason: e.to_string(),
            })?;
            std::fs::write(&lpath, json).map_err(io(&lpath))?;
            fsync(&lpath)?;
        }
    }
    comm.barrier()?;
    if gathered {
        write_gathered_weights(&partial, model, optimizer, par)?;
    }
    if let Some(z) = &par.zero {
        let n = z.exp_avg.len();
        let dev = candle_core::Device::Cpu;
        let shard: HashMap<String, Tensor> = [
            (
                "exp_avg".to_string(),
                Tensor::from_slice(&z.exp_avg, n, &dev)?,
            ),
            (
                "exp_avg_sq".to_string(),
                Tensor::from_slice(&z.exp_avg_sq, n, &dev)?,
            ),
        ]
        .into();
        let spath = partial.join(zero_shard_file(comm.rank(), comm.world_size()));
        candle_core::safetensors::save(&shard, &spath)?;
        fsync(&spath)?;
    }
    comm.barrier()?;
    if lead {
        let spath = partial.join(STATE_FILE);
        let json = serde_json::to_vec_pretty(state).map_err(|e| TrainError::Checkpoint {
            path: spath.clone(),
            reason: e.to_string(),
        })?;
        std::fs::write(&spath, json).map_err(io(&spath))?;
        fsync(&spath)?;
        // Last: the sha256 of every file, which resume and every model load check.
        graspmolmo_weights::checksums::write(&partial)?;
        if target.exists() {
            std::fs::remove_dir_all(&target).map_err(io(&target))?;
        }
        std::fs::rename(&partial, &target).map_err(io(&target))?;
        fsync(root)?;
    }
    comm.barrier()?;
    Ok(target)
}

/// `model.safetensors` of a run whose ranks hold half-precision weights: the f32 master weights
/// gathered from the ZeRO-1 shards one tensor at a time (a collective: every rank takes part,
/// rank 0 writes), the frozen weights as loaded.
fn write_gathered_weights(
    dir: &Path,
    model: &TrainModel,
    optimizer: &Optimizer,
    par: &crate::dist::parallel::DataParallel,
) -> Result<()> {
    let index: HashMap<&str, usize> = optimizer
        .params
        .iter()
        .enumerate()
        .map(|(i, p)| (p.name.as_str(), i))
        .collect();
    let names: Vec<&String> = model.weights.keys().collect();
    let tensor = |i: usize| -> Result<Tensor> {
        match index.get(names[i].as_str()) {
            Some(&k) => par.gather_master(optimizer, k),
            None => Ok(model.weights[names[i]].to_dtype(DType::F32)?),
        }
    };
    if par.rank() != 0 {
        for (i, n) in names.iter().enumerate() {
            if index.contains_key(n.as_str()) {
                tensor(i)?;
            }
        }
        return Ok(());
    }
    let entries: Vec<SafetensorsEntry> = names
        .iter()
        .map(|n| SafetensorsEntry {
            name: n.to_string(),
            dtype: DType::F32,
            shape: model.weights[*n].dims().to_vec(),
        })
        .collect();
    let path = dir.join("model.safetensors");
    let mut failure = None;
    let written = write_safetensors_streaming(&path, &entries, |i| {
        tensor(i).map_err(|e| {
            let what = format!("the master weights of {}", names[i]);
            failure = Some(e);
            graspmolmo_weights::WeightsError::Fetch {
                what,
                reason: "see the trainer's error".into(),
            }
        })
    });
    match (written, failure) {
        (_, Some(e)) => Err(e),
        (Err(e), None) => Err(e.into()),
        (Ok(()), None) => Ok(()),
    }
}

pub use crate::lora::{ADAPTER_CONFIG, ADAPTER_FILE};

/// The model files of a checkpoint: config, tokenizer and processor files, weights; with LoRA,
/// the adapters in the PEFT layout instead (the base stays where `model.base` names it).
fn write_model(dir: &Path, files: &ModelConfig, model: &TrainModel) -> Result<()> {
    if let Some(lora) = &model.lora {
        let apath = dir.join(ADAPTER_FILE);
        let tensors: HashMap<String, Tensor> = lora.peft_tensors().into_iter().collect();
        candle_core::safetensors::save(&tensors, &apath)?;
        fsync(&apath)?;
        let cpath = dir.join(ADAPTER_CONFIG);
        let json = serde_json::to_vec_pretty(&lora.peft_config(&files.base)).map_err(|e| {
            TrainError::Checkpoint {
                path: cpath.clone(),
                reason: e.to_string(),
            }
        })?;
        std::fs::write(&cpath, json).map_err(io(&cpath))?;
        return fsync(&cpath);
    }
    write_model_files(dir, files, &model.config_json)?;
    let weights: HashMap<String, Tensor> = model.current_weights().into_iter().collect();
    let wpath = dir.join("model.safetensors");
    candle_core::safetensors::save(&weights, &wpath)?;
    fsync(&wpath)
}

/// A model folder's files besides the weights: `config_json` as config.json, the tokenizer and
/// processor files from the base.
fn write_model_files(dir: &Path, files: &ModelConfig, config_json: &str) -> Result<()> {
    for f in MODEL_FILES {
        let src = match f {
            "preprocessor_config.json" => files.preprocessor_path(),
            _ => files.base.join(f),
        };
        if f == "config.json" {
            // The architecture actually trained (it differs from base/ for a random init of another config).
            let dst = dir.join(f);
            std::fs::write(&dst, config_json).map_err(io(&dst))?;
            fsync(&dst)?;
            continue;
        }
        if src.is_file() {
            let dst = dir.join(f);
            std::fs::copy(&src, &dst).map_err(io(&dst))?;
            fsync(&dst)?;
        }
    }
    Ok(())
}

pub use crate::lora::read_adapters;

/// Merges a LoRA checkpoint's adapters into its base: a model folder (the base's files with
/// `W + alpha / r * B A` written into `model.safetensors`) that inference loads as is.
pub fn merge_lora(base: &Path, adapter_dir: &Path, out: &Path) -> Result<PathBuf> {
    let scale = crate::lora::read_scale(adapter_dir)?;
    let adapters = read_adapters(adapter_dir, &Device::Cpu)?;
    let model = TrainModel::from_dir(base, &crate::trainer::FreezeSpec::none(), &Device::Cpu)?;
    let mut weights = model.current_weights();
    let merged = crate::lora::merge_peft(&mut weights, &adapters, scale).map_err(|reason| {
        TrainError::Checkpoint {
            path: adapter_dir.join(ADAPTER_FILE),
            reason,
        }
    })?;
    std::fs::create_dir_all(out).map_err(io(out))?;
    let files = ModelConfig {
        base: base.to_path_buf(),
        init: "pretrained".into(),
        config: None,
        preprocessor: None,
        seed: 0,
        positions: Default::default(),
    };
    let partial = out.join(".merge.partial");
    std::fs::create_dir_all(&partial).map_err(io(&partial))?;
    write_model_files(&partial, &files, &model.config_json)?;
    let tensors: HashMap<String, Tensor> = weights.into_iter().collect();
    let wpath = partial.join("model.safetensors");
    candle_core::safetensors::save(&tensors, &wpath)?;
    fsync(&wpath)?;
    for e in std::fs::read_dir(&partial).map_err(io(&partial))?.flatten() {
        let to = out.join(e.file_name());
        std::fs::rename(e.path(), &to).map_err(io(&to))?;
    }
    let _ = std::fs::remove_dir(&partial);
    tracing::info!("merged {merged} adapters into {}", out.display());
    Ok(out.to_path_buf())
}

/// This rank's ZeRO-1 moments from a checkpoint written by any number of ranks: the saved shard
/// files are read where they overlap this rank's range of `layout` (re-sharding on another
/// world size).
pub fn restore_zero(
    dir: &Path,
    layout: &crate::flat::FlatLayout,
    rank: usize,
) -> Result<crate::dist::parallel::ZeroShard> {
    let lpath = dir.join(ZERO_LAYOUT_FILE);
    let bad = |path: &Path, reason: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(&lpath).map_err(|e| {
        bad(
            &lpath,
            format!("{e} (a ZeRO-1 run resumes from a ZeRO-1 checkpoint)"),
        )
    })?;
    let saved: ZeroLayout = serde_json::from_str(&text).map_err(|e| bad(&lpath, e.to_string()))?;
    if saved.total != layout.total || saved.segments != layout.segments {
        return Err(bad(
            &lpath,
            "the checkpoint's trained parameters differ from this run's (freeze settings or model)"
                .into(),
        ));
    }
    let range = layout.shard(rank);
    let mut out = crate::dist::parallel::ZeroShard {
        exp_avg: vec![0.0; range.len()],
        exp_avg_sq: vec![0.0; range.len()],
        master: None,
    };
    for q in 0..saved.world {
        let qr = q * saved.shard_len..(q + 1) * saved.shard_len;
        let (a, b) = (
            qr.start.max(range.start),
            qr.end.min(range.end).min(saved.total),
        );
        if a >= b {
            continue;
        }
        let p = dir.join(zero_shard_file(q, saved.world));
        let t =
            candle_core::safetensors::load(&p, &Device::Cpu).map_err(|e| bad(&p, e.to_string()))?;
        for (key, dst) in [
            ("exp_avg", &mut out.exp_avg),
            ("exp_avg_sq", &mut out.exp_avg_sq),
        ] {
            let v: Vec<f32> = t
                .get(key)
                .ok_or_else(|| bad(&p, format!("no tensor {key}")))?
                .narrow(0, a - qr.start, b - a)?
                .to_vec1()?;
            dst[a - range.start..b - range.start].copy_from_slice(&v);
        }
    }
    Ok(out)
}

/// The complete checkpoints under `root` (`step-*` folders with their state file), newest first.
fn complete_newest_first(root: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(root) else {
        return Vec::new();
    };
    let mut steps: Vec<(u64, PathBuf)> = entries
        .flatten()
        .filter_map(|e| {
            let step = parse_step_dir_name(&e.file_name().to_string_lossy())?;
            e.path()
                .join(STATE_FILE)
                .is_file()
                .then(|| (step, e.path()))
        })
        .collect();
    steps.sort_by_key(|s| std::cmp::Reverse(s.0));
    steps
}

/// The newest complete checkpoint under `root` (a `step-*` folder with its state file).
pub fn latest(root: &Path) -> Option<PathBuf> {
    complete_newest_first(root)
        .into_iter()
        .next()
        .map(|(_, p)| p)
}

/// The newest complete checkpoint under `root` whose files match their recorded sha256
/// (`checksums.json`; older checkpoints without one are taken as they are): a damaged one is
/// skipped with a warning naming its bad file, and the one before it is tried.
pub fn latest_verified(root: &Path) -> Option<PathBuf> {
    for (_, dir) in complete_newest_first(root) {
        match graspmolmo_weights::checksums::verify(&dir) {
            Ok(_) => return Some(dir),
            Err(e) => tracing::warn!(
                "checkpoint {} is damaged ({e}); resuming from the one before it",
                dir.display()
            ),
        }
    }
    None
}

/// Deletes all but the newest `keep` complete checkpoints, and stale partial folders.
pub fn prune(root: &Path, keep: usize) -> Result<()> {
    let mut steps: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(root).map_err(io(root))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(step) = parse_step_dir_name(&name) {
            steps.push((step, e.path()));
        } else if name.starts_with(".step-") && name.contains(".partial") {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    steps.sort();
    let n = steps.len().saturating_sub(keep);
    for (_, p) in steps.into_iter().take(n) {
        std::fs::remove_dir_all(&p).map_err(io(&p))?;
    }
    Ok(())
}

/// Reads a checkpoint's trainer state.
pub fn read_state(dir: &Path) -> Result<TrainerState> {
    let p = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
        path: p,
        reason: e.to_string(),
    })
}

/// Restores the AdamW moments of `optimizer`'s parameters from a checkpoint.
pub fn restore_optimizer(dir: &Path, optimizer: &mut Optimizer, device: &Device) -> Result<()> {
    let p = dir.join(OPTIMIZER_FILE);
    let mut t = candle_core::safetensors::load(&p, device).map_err(|e| TrainError::Checkpoint {
        path: p.clone(),
        reason: e.to_string(),
    })?;
    for param in &mut optimizer.params {
        param.exp_avg = t.remove(&format!("exp_avg.{}", param.name));
        param.exp_avg_sq = t.remove(&format!("exp_avg_sq.{}", param.name));
    }
    Ok(())
}
