//! LoRA (docs/training.md, "LoRA and memory planning"): the `[lora]` config, the adapters a run
//! trains (`W + alpha / rank * B A` on the decoder blocks' target linears, A seeded, B zero, as
//! PEFT starts), their files in the PEFT layout (`adapter_model.safetensors`,
//! `adapter_config.json`) and the merge of saved adapters into a base model's weights.
//! `TrainModel::with_lora` and `checkpoint::merge_lora` are the trainer's and the CLI's calls.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::{Result, TrainError};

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

/// Linear layers LoRA adapts by default: the decoder's attention and MLP projections.
pub const LORA_TARGETS: [&str; 4] = ["att_proj", "attn_out", "ff_proj", "ff_out"];

/// Low-rank adapters: for each target weight `W` [out, in], `A` [r, in] and `B` [out, r];
/// the model runs `W + scale * B A` with `scale = alpha / r`.
#[derive(Debug, Clone)]
pub struct Lora {
    pub rank: usize,
    pub alpha: f64,
    pub targets: Vec<String>,
    /// (weight name, A, B) in name order.
    pub adapters: Vec<(String, Var, Var)>,
}

impl Lora {
    /// Adapters for every decoder-block weight of `weights` whose module is one of the targets:
    /// A seeded uniform in `±1/sqrt(in)`, B zero, or, with `saved` (PEFT names), the saved ones.
    pub fn new(
        cfg: &LoraConfig,
        weights: &BTreeMap<String, Tensor>,
        saved: Option<&HashMap<String, Tensor>>,
        device: &Device,
    ) -> Result<Self> {
        let mut rng = graspmolmo_data::rng::SplitMix64(cfg.seed ^ 0x10_4A);
        let mut adapters = Vec::new();
        for (name, w) in weights {
            let is_target = name.contains("transformer.blocks.")
                && name.ends_with(".weight")
                && w.rank() == 2
                && cfg.targets.iter().any(|t| name.contains(&format!(".{t}.")));
            if !is_target {
                continue;
            }
            let (out_f, in_f) = w.dims2()?;
            let m = Self::module(name);
            let (a, b) = match saved {
                Some(saved) => {
                    let get = |k: String| {
                        saved
                            .get(&k)
                            .cloned()
                            .ok_or_else(|| TrainError::Checkpoint {
                                path: ADAPTER_FILE.into(),
                                reason: format!("no tensor {k}"),
                            })
                    };
                    (
                        get(format!("base_model.model.{m}.lora_A.weight"))?.to_device(device)?,
                        get(format!("base_model.model.{m}.lora_B.weight"))?.to_device(device)?,
                    )
                }
                None => {
                    let bound = (in_f as f64).powf(-0.5);
                    let v: Vec<f32> = (0..cfg.rank * in_f)
                        .map(|_| ((rng.next_f64() * 2.0 - 1.0) * bound) as f32)
                        .collect();
                    (
                        Tensor::from_vec(v, (cfg.rank, in_f), device)?,
                        Tensor::zeros((out_f, cfg.rank), DType::F32, device)?,
                    )
                }
            };
            if a.dims() != [cfg.rank, in_f] || b.dims() != [out_f, cfg.rank] {
                return Err(TrainError::Config(format!(
                    "lora: adapters of {name} have shapes {:?} and {:?}, expected [{}, {in_f}] and [{out_f}, {}]",
                    a.dims(),
                    b.dims(),
                    cfg.rank,
                    cfg.rank
                )));
            }
            adapters.push((
                name.clone(),
                Var::from_tensor(&a.to_dtype(DType::F32)?)?,
                Var::from_tensor(&b.to_dtype(DType::F32)?)?,
            ));
        }
        if adapters.is_empty() {
            return Err(TrainError::Config(format!(
                "lora: no decoder weight matches the targets {:?}",
                cfg.targets
            )));
        }
        Ok(Self {
            rank: cfg.rank,
            alpha: cfg.alpha,
            targets: cfg.targets.clone(),
            adapters,
        })
    }

    /// The trained tensors: each adapter's A and B under `<module>.lora_A.weight` /
    /// `lora_B.weight`, in name order.
    pub fn trained(&self) -> Vec<(String, Var)> {
        let mut out = Vec::new();
        for (w, a, b) in &self.adapters {
            let m = Self::module(w);
            out.push((format!("{m}.lora_A.weight"), a.clone()));
            out.push((format!("{m}.lora_B.weight"), b.clone()));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Replaces each target weight of `weights` by `W + scale B A` (in the adapters' graph).
    pub fn merge_into(&self, weights: &mut HashMap<String, Tensor>) -> Result<()> {
        for (name, a, b) in &self.adapters {
            let w = weights.get(name).ok_or_else(|| {
                TrainError::Config(format!("lora: the model has no weight {name}"))
            })?;
            let merged = merge_adapter(w, a.as_tensor(), b.as_tensor(), self.scale())?;
            weights.insert(name.clone(), merged);
        }
        Ok(())
    }

    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }

    /// The PEFT module name of a weight (`...att_proj.weight` -> `...att_proj`).
    pub fn module(weight: &str) -> &str {
        weight.strip_suffix(".weight").unwrap_or(weight)
    }

    /// The adapters under PEFT's names (`base_model.model.<module>.lora_A.weight`, `lora_B`).
    pub fn peft_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (w, a, b) in &self.adapters {
            let m = Self::module(w);
            out.insert(
                format!("base_model.model.{m}.lora_A.weight"),
                a.as_tensor().clone(),
            );
            out.insert(
                format!("base_model.model.{m}.lora_B.weight"),
                b.as_tensor().clone(),
            );
        }
        out
    }

    /// PEFT's `adapter_config.json`.
    pub fn peft_config(&self, base: &Path) -> serde_json::Value {
        serde_json::json!({
            "peft_type": "LORA",
            "task_type": "CAUSAL_LM",
            "r": self.rank,
            "lora_alpha": self.alpha,
            "lora_dropout": 0.0,
            "bias": "none",
            "fan_in_fan_out": false,
            "target_modules": self.targets,
            "base_model_name_or_path": base.display().to_string(),
        })
    }
}

/// `W + scale * B A`, the merged weight of one adapter.
pub fn merge_adapter(w: &Tensor, a: &Tensor, b: &Tensor, scale: f64) -> Result<Tensor> {
    let delta = (b.matmul(a)? * scale)?.to_dtype(w.dtype())?;
    Ok((w + delta)?)
}

/// PEFT's adapter files of a LoRA checkpoint.
pub const ADAPTER_FILE: &str = "adapter_model.safetensors";
pub const ADAPTER_CONFIG: &str = "adapter_config.json";

/// The saved adapters of a LoRA checkpoint (PEFT names).
pub fn read_adapters(dir: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let p = dir.join(ADAPTER_FILE);
    candle_core::safetensors::load(&p, device).map_err(|e| TrainError::Checkpoint {
        path: p.clone(),
        reason: format!("{e} (a LoRA run resumes from a LoRA checkpoint)"),
    })
}

/// `lora_alpha / r` of a checkpoint's `adapter_config.json`.
pub fn read_scale(dir: &Path) -> Result<f64> {
    let cpath = dir.join(ADAPTER_CONFIG);
    let bad = |reason: String| TrainError::Checkpoint {
        path: cpath.clone(),
        reason,
    };
    let text = std::fs::read_to_string(&cpath).map_err(|e| bad(e.to_string()))?;
    let acfg: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    match (acfg["r"].as_f64(), acfg["lora_alpha"].as_f64()) {
        (Some(r), Some(a)) if r > 0.0 => Ok(a / r),
        _ => Err(bad("needs positive r and lora_alpha".into())),
    }
}

/// Merges saved adapters (PEFT names) into `weights`: `W + scale B A` for each `lora_A`/`lora_B`
/// pair; the number merged, or what is missing.
pub fn merge_peft(
    weights: &mut BTreeMap<String, Tensor>,
    adapters: &HashMap<String, Tensor>,
    scale: f64,
) -> std::result::Result<usize, String> {
    let mut merged = 0;
    for (k, a) in adapters {
        let Some(m) = k
            .strip_prefix("base_model.model.")
            .and_then(|k| k.strip_suffix(".lora_A.weight"))
        else {
            continue;
        };
        let name = format!("{m}.weight");
        let b = adapters
            .get(&format!("base_model.model.{m}.lora_B.weight"))
            .ok_or_else(|| format!("no lora_B for {m}"))?;
        let w = weights
            .get(&name)
            .ok_or_else(|| format!("the base has no weight {name}"))?;
        let m = merge_adapter(w, a, b, scale).map_err(|e| e.to_string())?;
        weights.insert(name, m);
        merged += 1;
    }
    Ok(merged)
}
