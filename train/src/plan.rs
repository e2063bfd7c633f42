//! `graspmolmo-train plan`: per-GPU memory of a run under plain data parallelism, ZeRO-1 and
//! LoRA, computed from the model config (parameter counts from the module tree, the run's
//! freeze settings) rather than hard-coded, with the standard mixed-precision accounting: bf16
//! weights and gradients, f32 master weights and two f32 Adam moments; ZeRO-1 divides the master
//! weights and moments by the number of GPUs; LoRA trains adapters on a frozen bf16 base.
//! Activations are those of one example (this trainer runs the examples of a step one at a
//! time), stored in bf16: per decoder layer and token `6 H + 2 kv + 4 I + heads * seq` values,
//! per ViT layer and patch `6 Hv + 4 Iv + heads_v * patches` (attention probabilities are
//! materialised), plus the f32 logits of the target tokens. A component with activation
//! checkpointing keeps one hidden state per block instead, plus one block's activations.

use serde::Serialize;

use crate::config::RunConfig;
use crate::recompute::{Checkpointed, Recompute};
use crate::{Result, TrainError};

const GIB: f64 = (1u64 << 30) as f64;

/// The inputs of a plan besides the run config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanInputs {
    pub gpus: usize,
    pub gpu_memory_gib: f64,
    /// Tokens of one example (image tokens included): 760 for a 640x480 frame and the
    /// GraspMolmo prompt.
    pub tokens: usize,
    /// Crops of one example's image (7 for 640x480).
    pub crops: usize,
    /// Target tokens of one example (the CoT answer).
    pub target_tokens: usize,
    pub lora_rank: usize,
}

impl Default for PlanInputs {
    fn default() -> Self {
        Self {
            gpus: 1,
            gpu_memory_gib: 80.0,
            tokens: 760,
            crops: 7,
            target_tokens: 64,
            lora_rank: 16,
        }
    }
}

/// Memory terms of one GPU, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MemoryTerms {
    pub weights: f64,
    pub gradients: f64,
    pub master_weights: f64,
    pub moments: f64,
    pub activations: f64,
    pub total: f64,
}

impl MemoryTerms {
    fn new(
        weights: f64,
        gradients: f64,
        master_weights: f64,
        moments: f64,
        activations: f64,
    ) -> Self {
        Self {
            weights,
            gradients,
            master_weights,
            moments,
            activations,
            total: weights + gradients + master_weights + moments + activations,
        }
    }
}

/// One scheme's memory and whether it fits the GPU.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scheme {
    pub scheme: &'static str,
    pub terms: MemoryTerms,
    pub total_gib: f64,
    pub fits: bool,
}

/// The plan of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    pub parameters: usize,
    pub trained_parameters: usize,
    pub lora_parameters: usize,
    pub gpus: usize,
    pub gpu_memory_gib: f64,
    pub tokens_per_example: usize,
    pub crops_per_example: usize,
    /// Components whose blocks are recomputed (`[run] activation_checkpointing`).
    pub activation_checkpointing: Vec<Checkpointed>,
    pub schemes: Vec<Scheme>,
}

pub use crate::config::LORA_TARGETS;

/// The plan of `cfg` on `inputs`.
pub fn plan(cfg: &RunConfig, inputs: PlanInputs) -> Result<Plan> {
    if inputs.gpus == 0 || inputs.gpu_memory_gib.is_nan() || inputs.gpu_memory_gib <= 0.0 {
        return Err(TrainError::Config(
            "plan: --gpus and --gpu-memory must be positive".into(),
        ));
    }
    let path = cfg
        .model
        .config
        .clone()
        .unwrap_or_else(|| cfg.model.base.join("config.json"));
    let mc = graspmolmo_model::Config::from_file(&path)?;
    let specs = graspmolmo_model::loading::expected_tensors(&mc)?;
    let freeze = &cfg.optim.freeze;
    let p: usize = specs.iter().map(|s| s.numel()).sum();
    let t: usize = specs
        .iter()
        .filter(|s| !freeze.is_frozen(&s.name))
        .map(|s| s.numel())
        .sum();
    let lora: usize = specs
        .iter()
        .filter(|s| {
            s.shape.len() == 2
                && s.name.contains("transformer.blocks")
                && LORA_TARGETS
                    .iter()
                    .any(|m| s.name.contains(&format!(".{m}.")))
        })
        .map(|s| inputs.lora_rank * (s.shape[0] + s.shape[1]))
        .sum();
    // Activations of one example, bf16.
    let (h, layers, i) = (mc.hidden_size, mc.num_hidden_layers, mc.intermediate_size);
    let kv = mc.num_key_value_heads * mc.head_dim();
    let seq = inputs.tokens;
    // A recomputed component keeps each block's input and, in backward, one block's activations.
    let ckpt = Recompute::of(&cfg.run.activation_checkpointing);
    let stored = |on: bool, layers: usize, input: usize, per_layer: usize| match on {
        true => layers * input + per_layer,
        false => layers * per_layer,
    };
    let decoder = stored(
        ckpt.decoder,
        layers,
        seq * h,
        seq * (6 * h + 2 * kv + 4 * i + mc.num_attention_heads * seq),
    );
    let v = &mc.vision;
    let patches = v.patches_per_crop() + 1;
    let vision = stored(
        ckpt.vit,
        v.image_num_layers,
        inputs.crops * patches * v.image_emb_dim,
        inputs.crops
            * patches
            * (6 * v.image_emb_dim + 4 * v.image_mlp_dim + v.image_num_heads * patches),
    );
    let activations =
        2.0 * (decoder + vision) as f64 + 4.0 * (inputs.target_tokens * mc.embedding_size) as f64;
    let (p, t, l, n) = (p as f64, t as f64, lora as f64, inputs.gpus as f64);
    let cap = inputs.gpu_memory_gib * GIB;
    let scheme = |scheme, terms: MemoryTerms| Scheme {
        scheme,
        total_gib: terms.total / GIB,
        fits: terms.total <= cap,
        terms,
    };
    Ok(Plan {
        parameters: p as usize,
        trained_parameters: t as usize,
        lora_parameters: lora,
        gpus: inputs.gpus,
        gpu_memory_gib: inputs.gpu_memory_gib,
        tokens_per_example: inputs.tokens,
        crops_per_example: inputs.crops,
        activation_checkpointing: cfg.run.activation_checkpointing.iter().copied().collect(),
        schemes: vec![
            scheme(
                "ddp",
                MemoryTerms::new(2.0 * p, 2.0 * t, 4.0 * t, 8.0 * t, activations),
            ),
            scheme(
                "zero1",
                MemoryTerms::new(2.0 * p, 2.0 * t, 4.0 * t / n, 8.0 * t / n, activations),
            ),
            // The base frozen in bf16; the adapters trained in f32 (their own masters).
            scheme(
                "lora",
                MemoryTerms::new(2.0 * p + 4.0 * l, 4.0 * l, 0.0, 8.0 * l, activations),
            ),
        ],
    })
}
