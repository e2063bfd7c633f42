//! Molmo's configuration: the Hugging Face `config.json` of a Molmo checkpoint (`Config`) and
//! its vision tower settings (`VisionConfig`, overridable for test models), as specified in
//! `docs/design/molmo-model.md`.

use serde::Deserialize;

use crate::{ModelError, Result};

/// Vision tower settings; the reference hard-codes CLIP ViT-L/14-336 and tiny test models
/// override fields through `vision_backbone_override` in `config.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct VisionConfig {
    pub image_default_input_size: [usize; 2],
    pub image_patch_size: usize,
    pub image_emb_dim: usize,
    pub image_num_heads: usize,
    pub image_num_key_value_heads: usize,
    pub image_num_layers: usize,
    pub image_head_dim: usize,
    pub image_mlp_dim: usize,
    pub image_num_pos: usize,
    pub image_norm_eps: f64,
    /// Block outputs concatenated as the image features, Python-style negative indices.
    pub vit_layers: Vec<i64>,
    pub image_pooling_h: usize,
    pub image_pooling_w: usize,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            image_default_input_size: [336, 336],
            image_patch_size: 14,
            image_emb_dim: 1024,
            image_num_heads: 16,
            image_num_key_value_heads: 16,
            image_num_layers: 23,
            image_head_dim: 64,
            image_mlp_dim: 4096,
            image_num_pos: 577,
            image_norm_eps: 1e-5,
            vit_layers: vec![-2, -9],
            image_pooling_h: 2,
            image_pooling_w: 2,
        }
    }
}

impl VisionConfig {
    /// Patches per side of a crop (24).
    pub fn grid(&self) -> usize {
        self.image_default_input_size[0] / self.image_patch_size
    }
    pub fn patches_per_crop(&self) -> usize {
        self.grid() * self.grid()
    }
    /// Values per flattened patch (14 * 14 * 3 = 588).
    pub fn patch_dim(&self) -> usize {
        self.image_patch_size * self.image_patch_size * 3
    }
    /// Pooled cells per crop (12 x 12 = 144).
    pub fn pooled_per_crop(&self) -> usize {
        self.grid().div_ceil(self.image_pooling_h) * self.grid().div_ceil(self.image_pooling_w)
    }
    /// Channels of the concatenated layer features (2048 for 7B-D).
    pub fn feature_dim(&self) -> usize {
        self.image_emb_dim * self.vit_layers.len()
    }
    /// The block indices (0-based) selected by `vit_layers`.
    pub fn selected_blocks(&self) -> Result<Vec<usize>> {
        let n = self.image_num_layers as i64;
        self.vit_layers
            .iter()
            .map(|&l| {
                let i = if l < 0 { n + l } else { l };
                if (0..n).contains(&i) {
                    Ok(i as usize)
                } else {
                    Err(ModelError::Unsupported {
                        field: "vit_layers",
                        value: format!("{:?}", self.vit_layers),
                        why: "every entry must index one of the image_num_layers blocks",
                    })
                }
            })
            .collect()
    }
}

/// Fields of `vision_backbone_override`: each replaces the hard-coded CLIP value when present.
/// Unknown fields are rejected rather than silently ignored.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionOverride {
    /// Crop size in pixels (the processor's `base_image_input_size` must match).
    pub image_default_input_size: Option<[usize; 2]>,
    /// Positional embeddings: patches per crop + 1 (class token).
    pub image_num_pos: Option<usize>,
    pub image_norm_eps: Option<f64>,
    pub image_emb_dim: Option<usize>,
    pub image_num_heads: Option<usize>,
    pub image_num_key_value_heads: Option<usize>,
    pub image_num_layers: Option<usize>,
    pub image_head_dim: Option<usize>,
    pub image_mlp_dim: Option<usize>,
}

fn default_additional_vocab() -> usize {
    128
}

/// A `config.json` of a mid-size Molmo, the benchmarks' model: a decoder of Qwen2-0.5B-like
/// widths on the full CLIP ViT-L/14-336.
pub const MID_CONFIG: &str = r#"{
  "hidden_size": 896, "num_attention_heads": 14, "num_key_value_heads": 2, "num_hidden_layers": 24,
  "intermediate_size": 9728, "vocab_size": 152064, "embedding_size": 152064,
  "max_position_embeddings": 4096, "rope_theta": 1000000.0, "layer_norm_eps": 1e-6, "qkv_bias": true,
  "layer_norm_type": "rms"
}"#;

/// The Hugging Face `config.json` of a Molmo checkpoint (`model_type = "molmo"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Config {
    pub hidden_size: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub num_hidden_layers: usize,
    /// Width of the fused `ff_proj` (twice the SwiGLU hidden width).
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub embedding_size: usize,
    pub max_position_embeddings: usize,
    pub rope_theta: f64,
    pub layer_norm_eps: f64,
    pub qkv_bias: bool,
    #[serde(default = "default_additional_vocab")]
    pub additional_vocab_size: usize,
    #[serde(default)]
    pub layer_norm_type: Option<String>,
    #[serde(default)]
    pub attention_layer_norm: bool,
    #[serde(default)]
    pub clip_qkv: Option<f64>,
    #[serde(default)]
    pub norm_after: bool,
    #[serde(default)]
    pub weight_tying: bool,
    #[serde(default)]
    pub vision_backbone_override: Option<VisionOverride>,
    /// The effective vision settings (defaults plus overrides), filled by [`Config::resolve`].
    #[serde(skip)]
    pub vision: VisionConfig,
}

impl Config {
    /// Reads and checks a `config.json`; errors name the file and the field.
    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Config {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        Self::from_json(&text).map_err(|e| match e {
            ModelError::Config { reason, .. } => ModelError::Config {
                path: path.to_path_buf(),
                reason,
            },
            other => other,
        })
    }

    /// Parses `config.json` text and resolves the vision settings.
    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Config = serde_json::from_str(text).map_err(|e| ModelError::Config {
            path: "<config.json>".into(),
            reason: e.to_string(),
        })?;
        cfg.resolve()
    }

    fn resolve(mut self) -> Result<Self> {
        let mut v = VisionConfig::default();
        if let Some(o) = &self.vision_backbone_override {
            v.image_emb_dim = o.image_emb_dim.unwrap_or(v.image_emb_dim);
            v.image_num_heads = o.image_num_heads.unwrap_or(v.image_num_heads);
            v.image_num_key_value_heads = o
                .image_num_key_value_heads
                .unwrap_or(v.image_num_key_value_heads);
            v.image_num_layers = o.image_num_layers.unwrap_or(v.image_num_layers);
            v.image_head_dim = o.image_head_dim.unwrap_or(v.image_head_dim);
            v.image_mlp_dim = o.image_mlp_dim.unwrap_or(v.image_mlp_dim);
            v.image_default_input_size = o
                .image_default_input_size
                .unwrap_or(v.image_default_input_size);
            v.image_num_pos = o.image_num_pos.unwrap_or(v.image_num_pos);
            v.image_norm_eps = o.image_norm_eps.unwrap_or(v.image_norm_eps);
        }
        self.vision = v;
        self.check()?;
        Ok(self)
    }

    fn check(&self) -> Result<()> {
        let unsupported =
            |field, value: String, why| Err(ModelError::Unsupported { field, value, why });
        // Sizes a file may claim, bounded first: every later product of them fits a usize, and
        // a hostile config.json cannot make the tensor list (or a loop over layers) unbounded.
        // The limits are far above any Molmo (7B-D: 28 layers, width 3584, 152,064 tokens).
        let v = &self.vision;
        let bounded: [(&'static str, usize, usize); 15] = [
            ("hidden_size", self.hidden_size, 1 << 16),
            ("num_attention_heads", self.num_attention_heads, 1 << 10),
            ("num_key_value_heads", self.num_key_value_heads, 1 << 10),
            ("num_hidden_layers", self.num_hidden_layers, 1 << 10),
            ("intermediate_size", self.intermediate_size, 1 << 20),
            ("vocab_size", self.vocab_size, 1 << 24),
            ("embedding_size", self.embedding_size, 1 << 24),
            ("additional_vocab_size", self.additional_vocab_size, 1 << 20),
            (
                "max_position_embeddings",
                self.max_position_embeddings,
                1 << 24,
            ),
            ("image_emb_dim", v.image_emb_dim, 1 << 16),
            ("image_num_heads", v.image_num_heads, 1 << 10),
            ("image_num_layers", v.image_num_layers, 1 << 10),
            ("image_head_dim", v.image_head_dim, 1 << 12),
            ("image_mlp_dim", v.image_mlp_dim, 1 << 20),
            ("image_num_pos", v.image_num_pos, 1 << 20),
        ];
        for (field, value, limit) in bounded {
            if value > limit {
                return unsupported(
                    field,
                    value.to_string(),
                    "beyond the sizes this implementation accepts (see Config::check)",
                );
            }
        }
        let [h, w] = v.image_default_input_size;
        if h > 1 << 14 || h != w {
            return unsupported(
                "vision_backbone_override",
                format!("image_default_input_size {h}x{w}"),
                "the crop is square, at most 16384 pixels wide",
            );
        }
        if let Some(t) = &self.layer_norm_type {
            if t != "rms" {
                return unsupported("layer_norm_type", t.clone(), "Molmo-7B-D uses RMSNorm");
            }
        }
        if self.attention_layer_norm {
            return unsupported(
                "attention_layer_norm",
                "true".into(),
                "q/k norms are not implemented",
            );
        }
        if self.clip_qkv.is_some() {
            return unsupported(
                "clip_qkv",
                format!("{:?}", self.clip_qkv),
                "qkv clamping is not implemented",
            );
        }
        if self.norm_after {
            return unsupported(
                "norm_after",
                "true".into(),
                "only pre-norm blocks are implemented",
            );
        }
        if self.weight_tying {
            return unsupported(
                "weight_tying",
                "true".into(),
                "Molmo-7B-D has an untied output head",
            );
        }
        if self.num_attention_heads == 0
            || self.num_key_value_heads == 0
            || !self.hidden_size.is_multiple_of(self.num_attention_heads)
            || !self
                .num_attention_heads
                .is_multiple_of(self.num_key_value_heads)
        {
            return unsupported(
                "num_attention_heads",
                format!(
                    "{} (kv {}, hidden {})",
                    self.num_attention_heads, self.num_key_value_heads, self.hidden_size
                ),
                "hidden_size must split into heads and heads into KV groups",
            );
        }
        if !self.head_dim().is_multiple_of(2) {
            return unsupported(
                "hidden_size",
                self.hidden_size.to_string(),
                "RoPE needs an even head_dim",
            );
        }
        if !self.intermediate_size.is_multiple_of(2) {
            return unsupported(
                "intermediate_size",
                self.intermediate_size.to_string(),
                "the fused SwiGLU needs an even width",
            );
        }
        let v = &self.vision;
        if v.image_num_heads == 0
            || v.image_num_key_value_heads == 0
            || !v
                .image_num_heads
                .is_multiple_of(v.image_num_key_value_heads)
            || !v.image_default_input_size[0].is_multiple_of(v.image_patch_size)
            || v.image_num_pos != v.patches_per_crop() + 1
        {
            return unsupported(
                "vision_backbone_override",
                format!("{v:?}"),
                "heads must split into KV groups and image_num_pos must be patches + 1",
            );
        }
        v.selected_blocks()?;
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
    /// The SwiGLU hidden width, shared by the decoder MLP and the image projector.
    pub fn mlp_hidden(&self) -> usize {
        self.intermediate_size / 2
    }
    /// Rows of the full embedding table (base + additional).
    pub fn total_vocab(&self) -> usize {
        self.embedding_size + self.additional_vocab_size
    }
}
