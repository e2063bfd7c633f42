//! Checkpoints: `<out>/checkpoints/step-000010/` in the Hugging Face layout (config.json,
//! model.safetensors, the tokenizer and processor files), so `graspmolmo predict --model` loads it
//! directly, with `optimizer.safetensors` (AdamW moments) and `trainer_state.json` (step, sampler
//! position, RNG state) beside it. Each is written into a hidden `.step-*.partial` folder, every
//! file fsynced, then renamed into place: a killed write leaves only the partial folder, which is
//! never picked up.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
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

static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Writes the checkpoint of `step` under `root` atomically; returns its folder.
pub fn save(
    root: &Path,
    files: &ModelConfig,
    model: &TrainModel,
    optimizer: &Optimizer,
    state: &TrainerState,
) -> Result<PathBuf> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let name = step_dir_name(state.step);
    let target = root.join(&name);
    let partial = root.join(format!(".{name}.partial-{}", std::process::id()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(io(&partial))?;
    }
    std::fs::create_dir_all(&partial).map_err(io(&partial))?;
    for f in MODEL_FILES {
        let src = match f {
            "preprocessor_config.json" => files.preprocessor_path(),
            _ => files.base.join(f),
        };
        if f == "config.json" {
            // The architecture actually trained (it differs from base/ for a random init of another config).
            let dst = partial.join(f);
            std::fs::write(&dst, &model.config_json).map_err(io(&dst))?;
            fsync(&dst)?;
            continue;
        }
        if src.is_file() {
            let dst = partial.join(f);
            std::fs::copy(&src, &dst).map_err(io(&dst))?;
            fsync(&dst)?;
        }
    }
    let weights: HashMap<String, Tensor> = model.current_weights().into_iter().collect();
    let wpath = partial.join("model.safetensors");
    candle_core::safetensors::save(&weights, &wpath)?;
    fsync(&wpath)?;

    let nth = WRITES.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
    if std::env::var(STALL_ENV)
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        == Some(nth)
    {
        eprintln!("STALLING IN CHECKPOINT WRITE {nth} ({})", partial.display());
        std::thread::sleep(std::time::Duration::from_secs(600));
    }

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
    let spath = partial.join(STATE_FILE);
    let json = serde_json::to_vec_pretty(state).map_err(|e| TrainError::Checkpoint {
        path: spath.clone(),
        reason: e.to_string(),
    })?;
    std::fs::write(&spath, json).map_err(io(&spath))?;
    fsync(&spath)?;
    if target.exists() {
        std::fs::remove_dir_all(&target).map_err(io(&target))?;
    }
    std::fs::rename(&partial, &target).map_err(io(&target))?;
    fsync(root)?;
    Ok(target)
}

/// The newest complete checkpoint under `root` (a `step-*` folder with its state file).
pub fn latest(root: &Path) -> Option<PathBuf> {
    let mut best: Option<(u64, PathBuf)> = None;
    for e in std::fs::read_dir(root).ok()?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(step) = name
            .strip_prefix("step-")
            .and_then(|s| s.parse::<u64>().ok())
        else {
            continue;
        };
        if e.path().join(STATE_FILE).is_file() && best.as_ref().is_none_or(|(s, _)| step > *s) {
            best = Some((step, e.path()));
        }
    }
    best.map(|(_, p)| p)
}

/// Deletes all but the newest `keep` complete checkpoints, and stale partial folders.
pub fn prune(root: &Path, keep: usize) -> Result<()> {
    let mut steps: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(root).map_err(io(root))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(step) = name
            .strip_prefix("step-")
            .and_then(|s| s.parse::<u64>().ok())
        {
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
