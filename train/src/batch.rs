//! From an [`Example`] to model inputs (olmo's `MultiModalPreprocessor` for training): the image
//! block of the processor, then each user turn (no loss) and target + EOS (loss); and the
//! collation of several examples into padded batch tensors as olmo's `MMCollator` does (-1
//! everywhere, crops padded with -1 to the batch maximum).

use candle_core::{DType, Device, Tensor};
use graspmolmo_data::prompt::training_tokens_multi;
use graspmolmo_data::Processor;
use graspmolmo_model::ImageInputs;

use crate::data::{Example, SplitMix64};
use crate::{Result, TrainError};

/// Probability that a `pointing` example's prompt gets the `pointing:` style prefix
/// (olmo `DataFormatter.get_system_prompt`, `rng.random() <= 0.1`).
pub const STYLE_PREFIX_PROBABILITY: f64 = 0.1;

/// One tokenized training example, unpadded.
#[derive(Debug, Clone)]
pub struct TrainExample {
    /// Index of the data source it came from.
    pub source: usize,
    pub input_ids: Vec<u32>,
    /// `labels[t]` is predicted by the logit at t.
    pub labels: Vec<u32>,
    /// 1.0 on target tokens and their EOS.
    pub loss_mask: Vec<f32>,
    /// [crops, 576, 588] normalised patches.
    pub images: Tensor,
    /// [crops, 576] (the processor's rows, off-by-one included).
    pub image_masks: Tensor,
    /// [crops * 144] positions in `input_ids`, negative for dropped cells.
    pub image_input_idx: Vec<i64>,
    pub n_crops: usize,
}

impl TrainExample {
    pub fn n_loss_tokens(&self) -> usize {
        self.loss_mask.iter().filter(|&&w| w > 0.0).count()
    }

    /// The example's crops, masks and token positions as the model's image input.
    pub fn image_inputs(&self) -> Result<ImageInputs> {
        Ok(ImageInputs::single(
            self.images.clone(),
            Some(self.image_masks.clone()),
            &self.image_input_idx,
        )?)
    }

    /// Sum of the loss weights (the example's share of the batch divisor).
    pub fn loss_weight(&self) -> f64 {
        self.loss_mask
            .iter()
            .filter(|&&v| v > 0.0)
            .map(|&v| v as f64)
            .sum()
    }
}

/// The prompt text of a message, with the style prefix when `prefixed`.
pub fn styled_prompt(prompt: &str, style: Option<&str>, prefixed: bool) -> String {
    match style {
        Some(s) if prefixed => format!("{s}: {prompt}"),
        _ => prompt.to_string(),
    }
}

/// Tokenizes `example` with the processor; `rng` decides the style prefix.
pub fn tokenize(
    processor: &Processor,
    example: &Example,
    source: usize,
    rng: &mut SplitMix64,
    device: &Device,
) -> Result<TrainExample> {
    let prefixed = rng.next_f64() <= STYLE_PREFIX_PROBABILITY;
    tokenize_with(processor, example, source, prefixed, device)
}

/// Tokenizes `example`, with the style prefix when `prefixed`.
pub fn tokenize_with(
    processor: &Processor,
    example: &Example,
    source: usize,
    prefixed: bool,
    device: &Device,
) -> Result<TrainExample> {
    let image = example.image.load()?;
    let inputs = processor.process_image(&image)?;
    // process_image gives [BOS] + image block; training sequences carry the block as labels.
    let prefix = &inputs.input_ids[1..];
    let prompts: Vec<String> = example
        .messages
        .iter()
        .map(|m| styled_prompt(&m.prompt, example.style.as_deref(), prefixed))
        .collect();
    let turns: Vec<(&str, &str)> = prompts
        .iter()
        .zip(&example.messages)
        .map(|(p, m)| (p.as_str(), m.target.as_str()))
        .collect();
    let tokens = training_tokens_multi(&processor.tokenizer, prefix, &turns)?;
    let n = inputs.n_crops;
    Ok(TrainExample {
        source,
        loss_mask: tokens.loss_mask.iter().map(|&m| m as f32).collect(),
        input_ids: tokens.input_ids,
        labels: tokens.labels,
        images: Tensor::from_vec(
            inputs.images,
            (n, inputs.patches_per_crop, inputs.patch_dim),
            device,
        )?,
        image_masks: Tensor::from_vec(inputs.image_masks, (n, inputs.patches_per_crop), device)?,
        image_input_idx: inputs.image_input_idx.iter().map(|&v| v as i64).collect(),
        n_crops: n,
    })
}

/// Padded batch tensors (olmo `MMCollator`: -1 padding, batch dimension first).
#[derive(Debug, Clone)]
pub struct Batch {
    pub input_ids: Tensor,
    pub labels: Tensor,
    pub loss_masks: Tensor,
    pub position_ids: Tensor,
    pub image_input_idx: Tensor,
    pub image_masks: Tensor,
    pub images: Tensor,
}

/// Pads every example to the longest sequence and the most crops with -1.
pub fn collate(examples: &[TrainExample], device: &Device) -> Result<Batch> {
    if examples.is_empty() {
        return Err(TrainError::Config("cannot collate an empty batch".into()));
    }
    let b = examples.len();
    let l = examples
        .iter()
        .map(|e| e.input_ids.len())
        .max()
        .unwrap_or(0);
    let t = examples.iter().map(|e| e.n_crops).max().unwrap_or(0);
    let pooled = examples[0].image_input_idx.len() / examples[0].n_crops.max(1);
    let (patches, pdim) = {
        let d = examples[0].images.dims();
        (d[1], d[2])
    };
    let pad_i = |v: &mut Vec<i64>, n: usize| v.resize(n, -1);
    let (mut ids, mut labels, mut pos, mut idx) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut masks_f = Vec::new();
    let mut img_rows = Vec::new();
    let mut mask_rows = Vec::new();
    for e in examples {
        let n = e.input_ids.len();
        let mut r: Vec<i64> = e.input_ids.iter().map(|&v| v as i64).collect();
        pad_i(&mut r, l);
        ids.extend(r);
        let mut r: Vec<i64> = e.labels.iter().map(|&v| v as i64).collect();
        pad_i(&mut r, l);
        labels.extend(r);
        let mut r: Vec<i64> = (0..n as i64).collect();
        pad_i(&mut r, l);
        pos.extend(r);
        let mut m = e.loss_mask.clone();
        m.resize(l, -1.0);
        masks_f.extend(m);
        let mut r = e.image_input_idx.clone();
        pad_i(&mut r, t * pooled);
        idx.extend(r.into_iter().map(|v| v as i32));
        let extra = t - e.n_crops;
        if extra > 0 {
            img_rows.push(Tensor::cat(
                &[
                    &e.images,
                    &Tensor::full(-1f32, (extra, patches, pdim), device)?,
                ],
                0,
            )?);
            mask_rows.push(Tensor::cat(
                &[
                    &e.image_masks,
                    &Tensor::full(-1f32, (extra, patches), device)?,
                ],
                0,
            )?);
        } else {
            img_rows.push(e.images.clone());
            mask_rows.push(e.image_masks.clone());
        }
    }
    Ok(Batch {
        input_ids: Tensor::from_vec(ids, (b, l), device)?,
        labels: Tensor::from_vec(labels, (b, l), device)?,
        loss_masks: Tensor::from_vec(masks_f, (b, l), device)?.to_dtype(DType::F32)?,
        position_ids: Tensor::from_vec(pos, (b, l), device)?,
        image_input_idx: Tensor::from_vec(idx, (b, t, pooled), device)?,
        image_masks: Tensor::stack(&mask_rows, 0)?,
        images: Tensor::stack(&img_rows, 0)?,
    })
}
