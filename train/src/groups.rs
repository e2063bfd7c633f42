//! Parameter groups: the three parts of Molmo that get their own optimizer settings
//! (`Component`: vision tower, connector, LLM) and which tensor belongs to which, each group's
//! settings (`GroupConfig`), a trained tensor with its AdamW state (`Param`), and the
//! per-component clip report. Shared by the optimizer (`optim`) and the flat layout (`flat`).

use std::collections::BTreeMap;

use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

/// The three parts of Molmo that get their own optimizer settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Component {
    Vit,
    Connector,
    Llm,
}

impl Component {
    pub const ALL: [Component; 3] = [Component::Vit, Component::Connector, Component::Llm];

    pub fn name(self) -> &'static str {
        match self {
            Component::Vit => "vit",
            Component::Connector => "connector",
            Component::Llm => "llm",
        }
    }
}

/// Every dot-separated part of `pattern` occurs in `name` (olmo's `listinstr(.., '.')`).
fn matches_parts(name: &str, pattern: &str) -> bool {
    pattern.split('.').all(|p| name.contains(p))
}

/// The component of a weight (olmo `get_multimodal_param_groups`): connector first (pooling,
/// projector, pad embedding, the new token embeddings), then the ViT, else the LLM.
pub fn component_of(name: &str) -> Component {
    const CONNECTOR: [&str; 5] = [
        "vision_backbone.image_pooling_2d",
        "vision_backbone.image_projector",
        "vision_backbone.cls_projector",
        "vision_backbone.pad_embed",
        "transformer.wte.new_embedding",
    ];
    if CONNECTOR.iter().any(|p| matches_parts(name, p)) {
        Component::Connector
    } else if matches_parts(name, "vision_backbone.image_vit") {
        Component::Vit
    } else {
        Component::Llm
    }
}

/// Whether weight decay applies (olmo `get_weight_decay_exclusions`: embeddings and norms are
/// excluded; biases decay).
pub fn decays(name: &str) -> bool {
    const EXCLUDED: [&str; 8] = [
        "wte",
        "attn_norm",
        "ff_norm",
        "ln_f",
        "pre_ln",
        "attention_norm",
        "ffn_norm",
        "positional_embedding",
    ];
    !(EXCLUDED.iter().any(|p| name.contains(p)) || name.contains("class_embedding"))
}

/// The optimizer group name of a weight (`vit_decay`, `llm_no_decay`, ...).
pub fn group_name(name: &str) -> String {
    format!(
        "{}_{}",
        component_of(name).name(),
        if decays(name) { "decay" } else { "no_decay" }
    )
}

/// Settings of one component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupConfig {
    /// Peak learning rate (after warmup).
    pub lr: f64,
    #[serde(default = "default_betas")]
    pub betas: (f64, f64),
    #[serde(default = "default_eps")]
    pub eps: f64,
    #[serde(default)]
    pub weight_decay: f64,
    /// Gradient-norm clip of this component (olmo clips each component on its own).
    #[serde(default = "default_clip")]
    pub max_grad_norm: f64,
}

fn default_betas() -> (f64, f64) {
    (0.9, 0.95)
}
fn default_eps() -> f64 {
    1e-6
}
fn default_clip() -> f64 {
    1.0
}

impl GroupConfig {
    /// The GraspMolmo/Molmo fine-tuning recipe with the given peak lr.
    pub fn recipe(lr: f64) -> Self {
        Self {
            lr,
            betas: default_betas(),
            eps: default_eps(),
            weight_decay: 0.0,
            max_grad_norm: default_clip(),
        }
    }
}

/// One trained tensor and its AdamW state.
#[derive(Debug)]
pub struct Param {
    pub name: String,
    pub var: Var,
    pub component: Component,
    pub exp_avg: Option<Tensor>,
    pub exp_avg_sq: Option<Tensor>,
}

/// Per-component gradient norms before clipping and the clip coefficients applied.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClipReport {
    pub pre_clip_norm: BTreeMap<Component, f32>,
    pub clip_coef: BTreeMap<Component, f32>,
}
