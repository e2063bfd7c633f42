//! Molmo-7B-D (allenai/Molmo-7B-D-0924, the base of allenai/GraspMolmo) as specified in
//! `design/molmo-model.md`: CLIP ViT-L/14-336 tower (23 blocks, two layer outputs concatenated),
//! pad embeddings, 2x2 attention pooling with the mean query, SwiGLU projector, and a Qwen2-shaped
//! decoder whose `<im_patch>` embeddings receive the projected image features by addition.

use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{DType, Device, IndexOp, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::attention::{attention, Causal};
use crate::bf16_ops;
use crate::dense::{dense, dense_no_bias, Dense};
use serde::Deserialize;

use crate::ops::{differentiable, quick_gelu};
use crate::quantized::{DecoderWeights, Proj, Quantization, WeightFormat};
use crate::{ModelError, Result};

// ------------------------------------------------------------------------------------------------
// Configuration
// ------------------------------------------------------------------------------------------------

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

// ------------------------------------------------------------------------------------------------
// Vision tower
// ------------------------------------------------------------------------------------------------

/// LayerNorm with weight and bias, computed in f32 whatever the activation dtype.
#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get(size, "weight")?.to_dtype(DType::F32)?,
        bias: vb.get(size, "bias")?.to_dtype(DType::F32)?,
        eps: eps as f32,
    })
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let xf = x.to_dtype(DType::F32)?.contiguous()?;
        if differentiable() {
            return candle_nn::ops::layer_norm_slow(&xf, &self.weight, &self.bias, self.eps)?
                .to_dtype(x.dtype());
        }
        candle_nn::ops::layer_norm(&xf, &self.weight, &self.bias, self.eps)?.to_dtype(x.dtype())
    }
}

/// Repeats each KV head `n` times contiguously (`repeat_interleave` on the head axis).
fn repeat_kv(x: Tensor, n: usize) -> candle_core::Result<Tensor> {
    if n == 1 {
        return Ok(x);
    }
    let (b, h, l, d) = x.dims4()?;
    x.unsqueeze(2)?
        .expand((b, h, n, l, d))?
        .reshape((b, h * n, l, d))
}

/// Multi-head attention with biases used by the ViT blocks and the pooling layer; q/k/v and the
/// softmax run in f32 as the reference does (`float32_attention`).
#[derive(Debug, Clone)]
struct VitAttention {
    wq: Dense,
    wk: Dense,
    wv: Dense,
    wo: Dense,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl VitAttention {
    fn new(
        in_dim: usize,
        out_dim: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            wq: dense(in_dim, heads * head_dim, vb.pp("wq"))?,
            wk: dense(in_dim, kv_heads * head_dim, vb.pp("wk"))?,
            wv: dense(in_dim, kv_heads * head_dim, vb.pp("wv"))?,
            wo: dense(heads * head_dim, out_dim, vb.pp("wo"))?,
            heads,
            kv_heads,
            head_dim,
        })
    }

    /// `q_in` [N, Lq, C], `kv_in` [N, Lk, C] -> [N, Lq, out_dim].
    fn forward(&self, q_in: &Tensor, kv_in: &Tensor) -> candle_core::Result<Tensor> {
        let (n, lq, _) = q_in.dims3()?;
        let lk = kv_in.dim(1)?;
        let split = |x: Tensor, h: usize, l: usize| -> candle_core::Result<Tensor> {
            x.reshape((n, l, h, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = split(self.wq.forward(q_in)?, self.heads, lq)?;
        let k = split(self.wk.forward(kv_in)?, self.kv_heads, lk)?;
        let v = split(self.wv.forward(kv_in)?, self.kv_heads, lk)?;
        let rep = self.heads / self.kv_heads;
        let (k, v) = (repeat_kv(k, rep)?, repeat_kv(v, rep)?);
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let heads_out = |out: Tensor| -> candle_core::Result<Tensor> {
            out.transpose(1, 2)?
                .reshape((n, lq, self.heads * self.head_dim))
        };
        let out = attention(&q, &k, &v, scale, None, true)?;
        self.wo.forward(&heads_out(out)?)
    }
}

#[derive(Debug, Clone)]
struct VitBlock {
    attention_norm: LayerNorm,
    attention: VitAttention,
    ffn_norm: LayerNorm,
    w1: Dense,
    w2: Dense,
}

impl VitBlock {
    fn new(v: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let e = v.image_emb_dim;
        Ok(Self {
            attention_norm: layer_norm(e, v.image_norm_eps, vb.pp("attention_norm"))?,
            attention: VitAttention::new(
                e,
                e,
                v.image_num_heads,
                v.image_num_key_value_heads,
                v.image_head_dim,
                vb.pp("attention"),
            )?,
            ffn_norm: layer_norm(e, v.image_norm_eps, vb.pp("ffn_norm"))?,
            w1: dense(e, v.image_mlp_dim, vb.pp("feed_forward").pp("w1"))?,
            w2: dense(v.image_mlp_dim, e, vb.pp("feed_forward").pp("w2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.attention_norm.forward(x)?;
        let x = crate::ops::residual_add(x, &self.attention.forward(&h, &h)?)?;
        let h = self.ffn_norm.forward(&x)?;
        crate::ops::residual_add(&x, &self.w2.forward(&quick_gelu(&self.w1.forward(&h)?)?)?)
    }
}

/// The CLIP ViT as Molmo uses it: no post-LN, only the blocks up to the deepest selected one run.
#[derive(Debug, Clone)]
struct VisionTransformer {
    patch_embedding: Dense,
    class_embedding: Tensor,
    positional_embedding: Tensor,
    pre_ln: LayerNorm,
    blocks: Vec<VitBlock>,
    selected: Vec<usize>,
}

impl VisionTransformer {
    fn new(v: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let e = v.image_emb_dim;
        let blocks_vb = vb.pp("transformer").pp("resblocks");
        let blocks = (0..v.image_num_layers)
            .map(|i| VitBlock::new(v, blocks_vb.pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            patch_embedding: dense_no_bias(v.patch_dim(), e, vb.pp("patch_embedding"))?,
            class_embedding: vb.get(e, "class_embedding")?,
            positional_embedding: vb.get((v.image_num_pos, e), "positional_embedding")?,
            pre_ln: layer_norm(e, v.image_norm_eps, vb.pp("pre_ln"))?,
            blocks,
            selected: v.selected_blocks()?,
        })
    }

    /// `crops` [N, 576, 588] -> the selected block outputs concatenated, class token kept: [N, 577, C].
    fn forward(&self, crops: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = self.stem(crops)?;
        let last = self.last_block();
        let mut kept: Vec<(usize, Tensor)> = Vec::with_capacity(self.selected.len());
        for (i, block) in self.blocks.iter().enumerate().take(last + 1) {
            x = block.forward(&x)?;
            if self.selected.contains(&i) {
                kept.push((i, x.clone()));
            }
        }
        let parts: Vec<Tensor> = self
            .selected
            .iter()
            .filter_map(|s| kept.iter().find(|(i, _)| i == s).map(|(_, t)| t.clone()))
            .collect();
        Tensor::cat(&parts, 2)
    }

    /// The last block whose output is used (later blocks never run).
    fn last_block(&self) -> usize {
        self.selected.iter().copied().max().unwrap_or(0)
    }

    /// Patch embedding, class token, positions and `pre_ln`: the input of block 0, [N, 577, E].
    fn stem(&self, crops: &Tensor) -> candle_core::Result<Tensor> {
        let (n, _, _) = crops.dims3()?;
        let x = self.patch_embedding.forward(crops)?;
        let e = x.dim(2)?;
        let cls = self
            .class_embedding
            .reshape((1, 1, e))?
            .expand((n, 1, e))?
            .to_dtype(x.dtype())?;
        let x = Tensor::cat(&[&cls, &x], 1)?;
        let x = x.broadcast_add(&self.positional_embedding.unsqueeze(0)?)?;
        self.pre_ln.forward(&x)
    }
}

/// Preprocessed image inputs of a batch: `images` [B, T, 576, 588], `image_masks` [B, T, 576]
/// (fraction of real pixels per patch, -1 rows as the processor emits them), and
/// `image_input_idx` [B, T, 144] (sequence position per pooled cell; negative = skipped).
#[derive(Debug, Clone)]
pub struct ImageInputs {
    pub images: Tensor,
    pub image_masks: Option<Tensor>,
    pub image_input_idx: Vec<Vec<i64>>,
}

impl ImageInputs {
    /// Builds batch-1 inputs from unbatched processor arrays, checking their shapes.
    pub fn single(
        images: Tensor,
        image_masks: Option<Tensor>,
        image_input_idx: &[i64],
    ) -> Result<Self> {
        let images = images.unsqueeze(0)?;
        let image_masks = image_masks.map(|m| m.unsqueeze(0)).transpose()?;
        Ok(Self {
            images,
            image_masks,
            image_input_idx: vec![image_input_idx.to_vec()],
        })
    }

    /// The same inputs on `device` (the model's), e.g. from host-built arrays to a GPU.
    pub fn to_device(&self, device: &Device) -> Result<Self> {
        Ok(Self {
            images: self.images.to_device(device)?,
            image_masks: self
                .image_masks
                .as_ref()
                .map(|m| m.to_device(device))
                .transpose()?,
            image_input_idx: self.image_input_idx.clone(),
        })
    }
}

/// Image features ready for injection: `features` [B, K, hidden] (only the cells whose index is
/// non-negative) and `positions` (per batch row, the K sequence positions they are added at).
#[derive(Debug, Clone)]
pub struct EncodedImage {
    pub features: Tensor,
    pub positions: Vec<Vec<u32>>,
}

/// Vision tower, pad embedding, pooling and projector.
#[derive(Debug, Clone)]
pub struct VisionBackbone {
    vit: VisionTransformer,
    pad_embed: Tensor,
    pooling: VitAttention,
    w1: Dense,
    w2: Dense,
    w3: Dense,
    cfg: VisionConfig,
}

impl VisionBackbone {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let v = &cfg.vision;
        let c = v.feature_dim();
        let proj = vb.pp("image_projector");
        Ok(Self {
            vit: VisionTransformer::new(v, vb.pp("image_vit"))?,
            pad_embed: vb.get((2, c), "pad_embed")?,
            pooling: VitAttention::new(
                c,
                v.image_emb_dim,
                v.image_num_heads,
                v.image_num_heads,
                v.image_head_dim,
                vb.pp("image_pooling_2d"),
            )?,
            w1: dense_no_bias(v.image_emb_dim, cfg.mlp_hidden(), proj.pp("w1"))?,
            w2: dense_no_bias(cfg.mlp_hidden(), cfg.hidden_size, proj.pp("w2"))?,
            w3: dense_no_bias(v.image_emb_dim, cfg.mlp_hidden(), proj.pp("w3"))?,
            cfg: v.clone(),
        })
    }

    fn check_images(&self, images: &Tensor, masks: Option<&Tensor>) -> Result<(usize, usize)> {
        let v = &self.cfg;
        let dims = images.dims().to_vec();
        let (np, pd) = (v.patches_per_crop(), v.patch_dim());
        if dims.len() != 4 || dims[2] != np || dims[3] != pd || dims[1] == 0 {
            return Err(ModelError::Shape {
                what: "images",
                found: dims,
                expected: format!("[batch, crops >= 1, {np}, {pd}]"),
            });
        }
        if let Some(m) = masks {
            if m.dims() != [dims[0], dims[1], np] {
                return Err(ModelError::Shape {
                    what: "image_masks",
                    found: m.dims().to_vec(),
                    expected: format!("[{}, {}, {np}]", dims[0], dims[1]),
                });
            }
        }
        Ok((dims[0], dims[1]))
    }

    /// ViT features of every crop: [B, T, 577, C], class token first.
    pub fn vit_features(&self, images: &Tensor) -> Result<Tensor> {
        let (b, t) = self.check_images(images, None)?;
        let v = &self.cfg;
        let crops = images.reshape((b * t, v.patches_per_crop(), v.patch_dim()))?;
        let f = self.vit.forward(&crops)?;
        Ok(f.reshape((b, t, v.image_num_pos, v.feature_dim()))?)
    }

    /// The ViT one layer at a time (training recomputes blocks in backward): the input of
    /// block 0 for `images` [B, T, 576, 588], as [B*T, 577, E].
    pub fn vit_stem(&self, images: &Tensor) -> Result<Tensor> {
        let (b, t) = self.check_images(images, None)?;
        let v = &self.cfg;
        let crops = images.reshape((b * t, v.patches_per_crop(), v.patch_dim()))?;
        Ok(self.vit.stem(&crops)?)
    }

    /// ViT block `i` over `x` [N, 577, E].
    pub fn vit_block(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        let block = self.vit.blocks.get(i).ok_or_else(|| ModelError::Shape {
            what: "ViT block index",
            found: vec![i],
            expected: format!("below {}", self.vit.blocks.len()),
        })?;
        Ok(block.forward(x)?)
    }

    /// The blocks whose outputs make the features, in concatenation order (blocks after the
    /// largest never run).
    pub fn vit_selected(&self) -> &[usize] {
        &self.vit.selected
    }

    /// [`Self::vit_features`] from the selected blocks' outputs (in [`Self::vit_selected`]
    /// order, each [B*T, 577, E]) of `b` x `t` crops.
    pub fn vit_concat(&self, outputs: &[Tensor], b: usize, t: usize) -> Result<Tensor> {
        let v = &self.cfg;
        Ok(Tensor::cat(outputs, 2)?.reshape((b, t, v.image_num_pos, v.feature_dim()))?)
    }

    /// Patch features with the class token dropped, all-(-1) crops zeroed and `pad_embed` added
    /// by the masks (row k of the masks goes with crop k, as the processor pairs them).
    pub fn padded_features(&self, images: &Tensor, masks: Option<&Tensor>) -> Result<Tensor> {
        let vit = self.vit_features(images)?;
        self.padded_from_vit(&vit, images, masks)
    }

    /// [`Self::padded_features`] from ViT features already computed for `images`.
    pub fn padded_from_vit(
        &self,
        vit: &Tensor,
        images: &Tensor,
        masks: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.check_images(images, masks)?;
        let np = self.cfg.patches_per_crop();
        let feats = vit.narrow(2, 1, np)?;
        let dtype = feats.dtype();
        // Crops made only of -1 (batch padding) contribute nothing.
        let all_minus_one = images
            .eq(-1f64)?
            .to_dtype(DType::F32)?
            .mean_keepdim(3)?
            .mean_keepdim(2)?;
        let keep = all_minus_one.lt(1f64)?.to_dtype(dtype)?; // [B, T, 1, 1]
        let mut feats = feats.broadcast_mul(&keep)?;
        if let Some(m) = masks {
            let m = m.to_dtype(DType::F32)?;
            let all_pad = m.eq(0f64)?.to_dtype(DType::F32)?;
            let partial =
                (m.lt(1f64)?.to_dtype(DType::F32)? * m.ne(0f64)?.to_dtype(DType::F32)?)?;
            let pe = self.pad_embed.to_dtype(DType::F32)?;
            let add = all_pad
                .unsqueeze(3)?
                .broadcast_mul(&pe.i(0)?)?
                .broadcast_add(&partial.unsqueeze(3)?.broadcast_mul(&pe.i(1)?)?)?;
            feats = (feats.to_dtype(DType::F32)? + add)?.to_dtype(dtype)?;
        }
        Ok(feats)
    }

    /// 2x2 attention pooling with the window mean as query: [B, T, 576, C] -> [B, T, 144, E].
    pub fn pool(&self, feats: &Tensor) -> Result<Tensor> {
        let (b, t, _, c) = feats.dims4()?;
        let g = self.cfg.grid();
        let (ph, pw) = (self.cfg.image_pooling_h, self.cfg.image_pooling_w);
        let (gh, gw) = (g.div_ceil(ph) * ph, g.div_ceil(pw) * pw);
        let mut x = feats.reshape((b * t, g, g, c))?;
        if gh != g || gw != g {
            x = x
                .pad_with_zeros(1, 0, gh - g)?
                .pad_with_zeros(2, 0, gw - g)?;
        }
        let (rh, rw) = (gh / ph, gw / pw);
        let windows = x
            .reshape((b * t, rh, ph, rw, pw, c))?
            .permute((0, 1, 3, 2, 4, 5))?
            .reshape((b * t * rh * rw, ph * pw, c))?;
        let query = windows.mean_keepdim(1)?;
        let pooled = self.pooling.forward(&query, &windows)?;
        Ok(pooled.reshape((b, t, rh * rw, self.cfg.image_emb_dim))?)
    }

    /// SwiGLU projector `w2(silu(w1 x) * w3 x)` to the decoder width.
    pub fn project(&self, pooled: &Tensor) -> Result<Tensor> {
        let act = crate::ops::silu_mul(&self.w1.forward(pooled)?, &self.w3.forward(pooled)?)?;
        Ok(self.w2.forward(&act)?)
    }
}

// ------------------------------------------------------------------------------------------------
// Decoder
// ------------------------------------------------------------------------------------------------

/// Molmo's RMSNorm: normalise in f32, cast back, then scale by the weight.
#[derive(Debug, Clone)]
struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    fn new(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(size, "weight")?,
            eps,
        })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        if dtype == DType::F32 {
            if differentiable() {
                return candle_nn::ops::rms_norm_slow(x, &self.weight, self.eps as f32);
            }
            return candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps as f32);
        }
        if let Some(y) = bf16_ops::rms_norm(x, &self.weight, self.eps)? {
            return Ok(y);
        }
        let xf = x.to_dtype(DType::F32)?;
        let ms = xf.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = xf
            .broadcast_div(&(ms + self.eps)?.sqrt()?)?
            .to_dtype(dtype)?;
        normed.broadcast_mul(&self.weight)
    }
}

/// Rotate-half rotary tables (`cos`, `sin` of shape [max_pos, head_dim / 2]), computed in f32.
#[derive(Debug, Clone)]
struct Rotary {
    cos: Tensor,
    sin: Tensor,
}

impl Rotary {
    fn new(cfg: &Config, device: &Device) -> candle_core::Result<Self> {
        let d = cfg.head_dim();
        let theta = cfg.rope_theta as f32;
        let inv: Vec<f32> = (0..d / 2)
            .map(|i| 1.0 / theta.powf((2 * i) as f32 / d as f32))
            .collect();
        let n = cfg.max_position_embeddings;
        let mut freqs = Vec::with_capacity(n * d / 2);
        for p in 0..n {
            for f in &inv {
                freqs.push(p as f32 * f);
            }
        }
        let freqs = Tensor::from_vec(freqs, (n, d / 2), device)?;
        Ok(Self {
            cos: freqs.cos()?,
            sin: freqs.sin()?,
        })
    }

    /// Rotates `x` [B, H, L, D] at positions `start..start + L` in f32.
    fn apply(&self, x: &Tensor, start: usize) -> candle_core::Result<Tensor> {
        let l = x.dim(2)?;
        let cos = self.cos.narrow(0, start, l)?;
        let sin = self.sin.narrow(0, start, l)?;
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?.contiguous()?;
        if differentiable() {
            return candle_nn::rotary_emb::rope_slow(&xf, &cos, &sin)?.to_dtype(dtype);
        }
        candle_nn::rotary_emb::rope(&xf, &cos, &sin)?.to_dtype(dtype)
    }
}

#[derive(Debug, Clone)]
struct DecoderBlock {
    attn_norm: RmsNorm,
    att_proj: Proj,
    attn_out: Proj,
    ff_norm: RmsNorm,
    ff_proj: Proj,
    ff_out: Proj,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    mlp_hidden: usize,
}

impl DecoderBlock {
    fn new(cfg: &Config, vb: VarBuilder, w: &DecoderWeights) -> candle_core::Result<Self> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        let qkv = (cfg.num_attention_heads + 2 * cfg.num_key_value_heads) * hd;
        Ok(Self {
            attn_norm: RmsNorm::new(h, cfg.layer_norm_eps, vb.pp("attn_norm"))?,
            att_proj: Proj::new(h, qkv, cfg.qkv_bias, vb.pp("att_proj"), w, false)?,
            attn_out: Proj::new(h, h, false, vb.pp("attn_out"), w, false)?,
            ff_norm: RmsNorm::new(h, cfg.layer_norm_eps, vb.pp("ff_norm"))?,
            ff_proj: Proj::new(h, cfg.intermediate_size, false, vb.pp("ff_proj"), w, false)?,
            ff_out: Proj::new(cfg.mlp_hidden(), h, false, vb.pp("ff_out"), w, false)?,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
            mlp_hidden: cfg.mlp_hidden(),
        })
    }

    /// One block over `x` [B, L, H] whose first token sits at position `start`.
    fn forward(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        start: usize,
        cache: &mut Option<(Tensor, Tensor)>,
    ) -> candle_core::Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let (hd, nh, nkv) = (self.head_dim, self.heads, self.kv_heads);
        let h = self.attn_norm.forward(x)?;
        let qkv = self.att_proj.forward(&h)?;
        let heads = |off: usize, n: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(2, off * hd, n * hd)?
                .reshape((b, l, n, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = rotary.apply(&heads(0, nh)?, start)?;
        let k = rotary.apply(&heads(nh, nkv)?, start)?;
        let v = heads(nh + nkv, nkv)?;
        let (k, v) = match cache.take() {
            Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
            None => (k, v),
        };
        *cache = Some((k.clone(), v.clone()));
        let rep = nh / nkv;
        // GQA without copying K/V: the `rep` query heads of a group attend as one longer query.
        let q = q.reshape((b, nkv, rep * l, hd))?;
        let scale = 1.0 / (hd as f64).sqrt();
        let causal = (l > 1).then_some(Causal { start, len: l });
        let out = attention(&q, &k, &v, scale, causal, false)?;
        let out = out
            .reshape((b, nh, l, hd))?
            .transpose(1, 2)?
            .reshape((b, l, nh * hd))?;
        let x = crate::ops::residual_add(x, &self.attn_out.forward(&out)?)?;
        let h = self.ff_norm.forward(&x)?;
        let u = self.ff_proj.forward(&h)?;
        let act = crate::ops::swiglu(&u, self.mlp_hidden)?;
        crate::ops::residual_add(&x, &self.ff_out.forward(&act)?)
    }
}

/// Per-layer keys and values (post-RoPE, before the GQA expansion) and the cached length.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
    len: usize,
}

impl KvCache {
    pub fn new(num_layers: usize) -> Self {
        Self {
            layers: vec![None; num_layers],
            len: 0,
        }
    }
    /// Positions already in the cache (the position of the next token).
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

// ------------------------------------------------------------------------------------------------
// The whole model
// ------------------------------------------------------------------------------------------------

/// Molmo for causal LM: vision backbone plus decoder (weights under `model.`).
#[derive(Debug)]
pub struct Molmo {
    vision: VisionBackbone,
    embedding: Tensor,
    new_embedding: Tensor,
    blocks: Vec<DecoderBlock>,
    ln_f: RmsNorm,
    lm_head: Proj,
    rotary: Rotary,
    cfg: Config,
    device: Device,
    dtype: DType,
    quantization: Option<Quantization>,
    vision_encodings: AtomicUsize,
}

impl Molmo {
    /// Builds the module tree, asking `vb` for every weight under the Hugging Face names.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::new_with(cfg, vb, &DecoderWeights::Dense)
    }

    /// [`Molmo::new`] with the decoder's matrices (blocks and LM head) taken from `w`.
    pub fn new_with(cfg: &Config, vb: VarBuilder, w: &DecoderWeights) -> Result<Self> {
        let vb = vb.pp("model");
        let t = vb.pp("transformer");
        let h = cfg.hidden_size;
        let blocks = (0..cfg.num_hidden_layers)
            .map(|i| DecoderBlock::new(cfg, t.pp("blocks").pp(i), w))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            vision: VisionBackbone::new(cfg, vb.pp("vision_backbone"))?,
            embedding: t.pp("wte").get((cfg.embedding_size, h), "embedding")?,
            new_embedding: t
                .pp("wte")
                .get((cfg.additional_vocab_size, h), "new_embedding")?,
            blocks,
            ln_f: RmsNorm::new(h, cfg.layer_norm_eps, t.pp("ln_f"))?,
            lm_head: Proj::new(h, cfg.vocab_size, false, t.pp("ff_out"), w, true)?,
            rotary: Rotary::new(cfg, vb.device())?,
            cfg: cfg.clone(),
            device: vb.device().clone(),
            dtype: vb.dtype(),
            quantization: w.quantization(),
            vision_encodings: AtomicUsize::new(0),
        })
    }

    /// The decoder's weight-only quantization, if any.
    pub fn quantization(&self) -> Option<Quantization> {
        self.quantization
    }

    /// The weight format: the dtype of the dense tensors and the decoder's quantization.
    pub fn weight_format(&self) -> WeightFormat {
        WeightFormat {
            dtype: self.dtype,
            quantization: self.quantization,
        }
    }

    /// The decoder's projections that a quantization may hold in blocks (each block's four,
    /// then the LM head).
    pub(crate) fn projections(&self) -> impl Iterator<Item = &Proj> {
        self.blocks
            .iter()
            .flat_map(|b| [&b.att_proj, &b.attn_out, &b.ff_proj, &b.ff_out])
            .chain([&self.lm_head])
    }

    /// Every block-quantized matrix with its full tensor name (blocks, then the LM head).
    pub fn quantized_tensors(
        &self,
    ) -> Vec<(String, std::sync::Arc<candle_core::quantized::QTensor>)> {
        self.projections()
            .filter_map(|p| p.qtensor())
            .map(|(name, q)| (name.to_string(), q.clone()))
            .collect()
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn vision(&self) -> &VisionBackbone {
        &self.vision
    }
    /// How many times [`Molmo::encode_image`] has run (lets callers check that one frame is
    /// encoded once for several prompts).
    pub fn vision_encodings(&self) -> usize {
        self.vision_encodings.load(Ordering::Relaxed)
    }
    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.cfg.num_hidden_layers)
    }

    fn check_index(&self, inputs: &ImageInputs) -> Result<usize> {
        let (b, t) = (inputs.images.dim(0)?, inputs.images.dim(1)?);
        let per = self.cfg.vision.pooled_per_crop();
        if inputs.image_input_idx.len() != b
            || inputs.image_input_idx.iter().any(|r| r.len() != t * per)
        {
            return Err(ModelError::Shape {
                what: "image_input_idx",
                found: vec![
                    inputs.image_input_idx.len(),
                    inputs.image_input_idx.first().map_or(0, |r| r.len()),
                ],
                expected: format!("[{b}, {t} x {per}] (batch, crops x pooled cells)"),
            });
        }
        Ok(b)
    }

    /// Pooled (pre-projector) features of every cell: [B, T, 144, E].
    pub fn pooled_features(&self, inputs: &ImageInputs) -> Result<Tensor> {
        self.pooled_from(inputs, None)
    }

    /// The images as the vision tower takes them (in the model's dtype).
    pub fn vision_input(&self, inputs: &ImageInputs) -> Result<Tensor> {
        Ok(inputs.images.to_dtype(self.dtype)?)
    }

    /// Pooled features, from `vit` ([`VisionBackbone::vit_features`] of [`Self::vision_input`])
    /// when given.
    fn pooled_from(&self, inputs: &ImageInputs, vit: Option<&Tensor>) -> Result<Tensor> {
        let images = self.vision_input(inputs)?;
        let masks = inputs.image_masks.as_ref();
        let feats = match vit {
            Some(vit) => self.vision.padded_from_vit(vit, &images, masks)?,
            None => self.vision.padded_features(&images, masks)?,
        };
        self.vision.pool(&feats)
    }

    /// Projected features of every cell, including those that are never injected: [B, T*144, hidden].
    pub fn image_features(&self, inputs: &ImageInputs) -> Result<Tensor> {
        let pooled = self.pooled_features(inputs)?;
        let (b, t, p, e) = pooled.dims4()?;
        self.vision.project(&pooled.reshape((b, t * p, e))?)
    }

    /// Encodes the image once for generation: runs the tower and projects only the cells whose
    /// `image_input_idx` is non-negative (the overlap margins are never used by the decoder).
    pub fn encode_image(&self, inputs: &ImageInputs) -> Result<EncodedImage> {
        self.encode_image_with(inputs, None)
    }

    /// [`Self::encode_image`], from ViT features already computed (training computes them one
    /// block at a time) when given.
    pub fn encode_image_with(
        &self,
        inputs: &ImageInputs,
        vit: Option<&Tensor>,
    ) -> Result<EncodedImage> {
        let b = self.check_index(inputs)?;
        self.vision_encodings.fetch_add(1, Ordering::Relaxed);
        let pooled = self.pooled_from(inputs, vit)?;
        let (_, t, p, e) = pooled.dims4()?;
        let pooled = pooled.reshape((b, t * p, e))?;
        let mut rows = Vec::with_capacity(b);
        let mut positions = Vec::with_capacity(b);
        let mut kept = None;
        for (bi, idx) in inputs.image_input_idx.iter().enumerate() {
            let cells: Vec<u32> = (0..idx.len())
                .filter(|&k| idx[k] >= 0)
                .map(|k| k as u32)
                .collect();
            if let Some(n) = kept {
                if n != cells.len() {
                    return Err(ModelError::Shape {
                        what: "image_input_idx",
                        found: vec![n, cells.len()],
                        expected: "the same number of valid cells in every batch row".into(),
                    });
                }
            }
            kept = Some(cells.len());
            let sel = Tensor::from_vec(cells.clone(), cells.len(), &self.device)?;
            rows.push(pooled.i(bi)?.index_select(&sel, 0)?);
            let mut seen = std::collections::HashSet::new();
            let mut pos = Vec::with_capacity(cells.len());
            for &k in &cells {
                let v = idx[k as usize];
                if !seen.insert(v) {
                    return Err(ModelError::ImageIndexDuplicate { value: v });
                }
                pos.push(
                    u32::try_from(v).map_err(|_| ModelError::ImageIndexOutOfRange {
                        entry: k as usize,
                        value: v,
                        seq_len: u32::MAX as usize,
                    })?,
                );
            }
            positions.push(pos);
        }
        let features = self.vision.project(&Tensor::stack(&rows, 0)?)?;
        Ok(EncodedImage {
            features,
            positions,
        })
    }

    /// Token embeddings [B, L, hidden] from the concatenated table (`embedding` + `new_embedding`).
    pub fn embed(&self, input_ids: &[Vec<u32>]) -> Result<Tensor> {
        let b = input_ids.len();
        let l = input_ids.first().map_or(0, |r| r.len());
        if l == 0 {
            return Err(ModelError::EmptyPrompt);
        }
        let base = self.cfg.embedding_size as u32;
        let rows = self.cfg.total_vocab();
        let mut lo = Vec::with_capacity(b * l);
        let mut hi = Vec::with_capacity(b * l);
        let mut is_hi = Vec::with_capacity(b * l);
        for row in input_ids {
            if row.len() != l {
                return Err(ModelError::Shape {
                    what: "input_ids",
                    found: vec![b, row.len()],
                    expected: format!("rows of equal length {l}"),
                });
            }
            for (p, &id) in row.iter().enumerate() {
                if id as usize >= rows {
                    return Err(ModelError::TokenOutOfRange {
                        id,
                        position: p,
                        rows,
                    });
                }
                lo.push(id.min(base - 1));
                hi.push(id.saturating_sub(base));
                is_hi.push(u8::from(id >= base));
            }
        }
        let dev = &self.device;
        let lo = self
            .embedding
            .index_select(&Tensor::from_vec(lo, b * l, dev)?, 0)?;
        let hi = self
            .new_embedding
            .index_select(&Tensor::from_vec(hi, b * l, dev)?, 0)?;
        let mask = Tensor::from_vec(is_hi, (b * l, 1), dev)?.broadcast_as(lo.shape())?;
        Ok(mask
            .where_cond(&hi, &lo)?
            .reshape((b, l, self.cfg.hidden_size))?)
    }

    /// Adds the encoded image features onto the embeddings at their positions.
    pub fn inject(&self, embeds: &Tensor, image: &EncodedImage) -> Result<Tensor> {
        let (b, l, h) = embeds.dims3()?;
        if image.positions.len() != b {
            return Err(ModelError::Shape {
                what: "image features",
                found: vec![image.positions.len()],
                expected: format!("one row per batch row ({b})"),
            });
        }
        let mut flat = Vec::new();
        for (bi, pos) in image.positions.iter().enumerate() {
            for (k, &p) in pos.iter().enumerate() {
                if p as usize >= l {
                    return Err(ModelError::ImageIndexOutOfRange {
                        entry: k,
                        value: p as i64,
                        seq_len: l,
                    });
                }
                flat.push(bi as u32 * l as u32 + p);
            }
        }
        let n = flat.len();
        let idx = Tensor::from_vec(flat, n, &self.device)?;
        let src = image.features.to_dtype(embeds.dtype())?.reshape((n, h))?;
        Ok(embeds
            .reshape((b * l, h))?
            .index_add(&idx, &src, 0)?
            .reshape((b, l, h))?)
    }

    /// Runs the decoder over `x` [B, L, hidden] continuing `cache`; returns the hidden states after
    /// `ln_f` and, when asked, the input of every block.
    pub fn decode_hidden(
        &self,
        x: Tensor,
        cache: &mut KvCache,
        keep_block_inputs: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let l = x.dim(1)?;
        let start = cache.len;
        if start + l > self.cfg.max_position_embeddings {
            return Err(ModelError::TooLong {
                len: start + l,
                max: self.cfg.max_position_embeddings,
            });
        }
        if cache.layers.len() != self.blocks.len() {
            *cache = self.new_cache();
        }
        let mut inputs = Vec::new();
        let mut x = x;
        for (block, slot) in self.blocks.iter().zip(cache.layers.iter_mut()) {
            if keep_block_inputs {
                inputs.push(x.clone());
            }
            x = block.forward(&x, &self.rotary, start, slot)?;
        }
        cache.len = start + l;
        Ok((self.ln_f.forward(&x)?, inputs))
    }

    /// Decoder blocks.
    pub fn num_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Decoder block `i` over a whole sequence `x` [B, L, hidden] from position 0 without a
    /// cache (training recomputes blocks in backward): what [`Self::decode_hidden`] runs.
    pub fn decoder_block(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        let block = self.blocks.get(i).ok_or_else(|| ModelError::Shape {
            what: "decoder block index",
            found: vec![i],
            expected: format!("below {}", self.blocks.len()),
        })?;
        Ok(block.forward(x, &self.rotary, 0, &mut None)?)
    }

    /// The final norm `ln_f` (after the last block).
    pub fn final_norm(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.ln_f.forward(x)?)
    }

    /// The output head's weight [vocab, hidden] (the trainer differentiates the head itself);
    /// an error for a quantized head, which cannot be trained.
    pub fn lm_head_weight(&self) -> Result<&Tensor> {
        match &self.lm_head {
            Proj::Dense { dense, .. } => Ok(dense.weight()),
            Proj::Quantized { .. } => Err(ModelError::Unsupported {
                field: "lm_head",
                value: self.weight_format().name(),
                why: "a quantized output head cannot be trained; load the dense checkpoint",
            }),
        }
    }

    /// Output-head logits of hidden states [B, L, hidden] -> [B, L, vocab] (f32).
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(self.lm_head.forward(hidden)?.to_dtype(DType::F32)?)
    }

    /// One forward step: embeds `input_ids`, adds the image features (prefill only), runs the
    /// decoder continuing `cache`, and returns last-position logits [B, vocab] in f32.
    pub fn forward(
        &self,
        input_ids: &[Vec<u32>],
        image: Option<&EncodedImage>,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let mut x = self.embed(input_ids)?;
        if let Some(img) = image {
            x = self.inject(&x, img)?;
        }
        let l = x.dim(1)?;
        let (hidden, _) = self.decode_hidden(x, cache, false)?;
        self.logits(&hidden.narrow(1, l - 1, 1)?.squeeze(1)?)
    }
}
