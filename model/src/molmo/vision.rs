//! Molmo's vision side, as specified in `docs/design/molmo-model.md`: the CLIP ViT-L/14-336 tower (23
//! blocks, two layer outputs concatenated), pad embeddings, 2x2 attention pooling with the mean
//! query and the SwiGLU projector (`VisionBackbone`), and the image inputs it encodes.

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::VarBuilder;

use crate::attention::attention;
use crate::dense::{dense, dense_no_bias, Dense};

use super::config::*;
use crate::autograd::differentiable;
use crate::ops::quick_gelu;
use crate::{ModelError, Result};

/// LayerNorm with weight and bias, computed in f32 whatever the activation dtype.
#[derive(Debug, Clone)]
pub(super) struct LayerNorm {
    pub(super) weight: Tensor,
    pub(super) bias: Tensor,
    pub(super) eps: f32,
}

pub(super) fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<LayerNorm> {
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
pub(super) fn repeat_kv(x: Tensor, n: usize) -> candle_core::Result<Tensor> {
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
pub(super) struct VitAttention {
    pub(super) wq: Dense,
    pub(super) wk: Dense,
    pub(super) wv: Dense,
    pub(super) wo: Dense,
    pub(super) heads: usize,
    pub(super) kv_heads: usize,
    pub(super) head_dim: usize,
}

impl VitAttention {
    pub(super) fn new(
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
    pub(super) fn forward(&self, q_in: &Tensor, kv_in: &Tensor) -> candle_core::Result<Tensor> {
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
pub(super) struct VitBlock {
    pub(super) attention_norm: LayerNorm,
    pub(super) attention: VitAttention,
    pub(super) ffn_norm: LayerNorm,
    pub(super) w1: Dense,
    pub(super) w2: Dense,
}

impl VitBlock {
    pub(super) fn new(v: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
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

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.attention_norm.forward(x)?;
        let x = crate::ops::residual_add(x, &self.attention.forward(&h, &h)?)?;
        let h = self.ffn_norm.forward(&x)?;
        crate::ops::residual_add(&x, &self.w2.forward(&quick_gelu(&self.w1.forward(&h)?)?)?)
    }
}

/// The CLIP ViT as Molmo uses it: no post-LN, only the blocks up to the deepest selected one run.
#[derive(Debug, Clone)]
pub(super) struct VisionTransformer {
    pub(super) patch_embedding: Dense,
    pub(super) class_embedding: Tensor,
    pub(super) positional_embedding: Tensor,
    pub(super) pre_ln: LayerNorm,
    pub(super) blocks: Vec<VitBlock>,
    pub(super) selected: Vec<usize>,
}

impl VisionTransformer {
    pub(super) fn new(v: &VisionConfig, vb: VarBuilder) -> Result<Self> {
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
    pub(super) fn forward(&self, crops: &Tensor) -> candle_core::Result<Tensor> {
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
    pub(super) fn last_block(&self) -> usize {
        self.selected.iter().copied().max().unwrap_or(0)
    }

    /// Patch embedding, class token, positions and `pre_ln`: the input of block 0, [N, 577, E].
    pub(super) fn stem(&self, crops: &Tensor) -> candle_core::Result<Tensor> {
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
    pub(super) vit: VisionTransformer,
    pub(super) pad_embed: Tensor,
    pub(super) pooling: VitAttention,
    pub(super) w1: Dense,
    pub(super) w2: Dense,
    pub(super) w3: Dense,
    pub(super) cfg: VisionConfig,
}

impl VisionBackbone {
    pub(super) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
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

    pub(super) fn check_images(
        &self,
        images: &Tensor,
        masks: Option<&Tensor>,
    ) -> Result<(usize, usize)> {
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
