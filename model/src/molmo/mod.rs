//! Molmo-7B-D (allenai/Molmo-7B-D-0924, the base of allenai/GraspMolmo) as specified in
//! `docs/design/molmo-model.md`: CLIP ViT-L/14-336 tower (23 blocks, two layer outputs concatenated),
//! pad embeddings, 2x2 attention pooling with the mean query, SwiGLU projector, and a Qwen2-shaped
//! decoder whose `<im_patch>` embeddings receive the projected image features by addition.
//!
//! A folder as candle-transformers keeps multi-part models: `config` (the HF `config.json`),
//! `vision` (tower, pooling, projector), `decoder` (blocks, KV cache) and here the whole model.

mod config;
mod decoder;
mod vision;

pub use config::{Config, VisionConfig, VisionOverride, MID_CONFIG};
pub use decoder::KvCache;
pub use vision::{EncodedImage, ImageInputs, VisionBackbone};

use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::VarBuilder;

use crate::quantized::{DecoderWeights, Proj, Quantization, WeightFormat};
use crate::{ModelError, Result};
use decoder::*;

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
    /// The linear layers' matrices are bf16 under f32 activations (`WeightFormat::BF16_F32`).
    pub(crate) bf16_weights: bool,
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
            bf16_weights: false,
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
            bf16_weights: self.bf16_weights,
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

    /// Bytes of weights one decode step reads: every block's four projections and the LM head
    /// in their stored form (the norms and the one embedding row are left out, well under 0.1%
    /// of them; the KV cache is counted by the caller, it grows with the sequence).
    pub fn decode_weight_bytes(&self) -> usize {
        self.projections().map(Proj::weight_bytes).sum()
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
        self.logits(&self.forward_last(input_ids, image, cache)?)
    }

    /// The logits of every position of `input_ids` (one sequence, continuing `cache`), one row
    /// of f32 per token: what verifying a speculative draft needs.
    pub fn forward_rows(&self, input_ids: &[u32], cache: &mut KvCache) -> Result<Vec<Vec<f32>>> {
        let x = self.embed(&[input_ids.to_vec()])?;
        let (hidden, _) = self.decode_hidden(x, cache, false)?;
        Ok(self.logits(&hidden)?.squeeze(0)?.to_vec2()?)
    }

    /// [`Self::forward`] up to the last position's final hidden state [B, hidden] (before the
    /// output head).
    pub fn forward_last(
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
        Ok(hidden.narrow(1, l - 1, 1)?.squeeze(1)?)
    }
}
