//! The Molmo image processor, reproduced exactly (`docs/design/molmo-model.md` §8): TF antialiased
//! bilinear resize in f32, letterbox padding with 0 before CLIP normalisation, tiling selection,
//! overlapping 336x336 tiles plus a global crop, (dy, dx, c) patches, the off-by-one `image_masks`,
//! the image token block and the closed-form `image_input_idx`.

use std::path::Path;

use crate::prompt::encode_user_turn;
use crate::{DataError, MolmoTokenizer, Result, RgbImage, SpecialTokens};

/// `preprocessor_config.json` of a Molmo checkpoint (the fields the processor reads).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(default)]
pub struct ProcessorConfig {
    pub base_image_input_size: [usize; 2],
    pub image_patch_size: usize,
    pub image_token_length_w: usize,
    pub image_token_length_h: usize,
    pub max_crops: usize,
    pub overlap_margins: [usize; 2],
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
}

impl Default for ProcessorConfig {
    #[allow(clippy::excessive_precision)] // the CLIP constants exactly as preprocessor_config.json
    fn default() -> Self {
        Self {
            base_image_input_size: [336, 336],
            image_patch_size: 14,
            image_token_length_w: 12,
            image_token_length_h: 12,
            max_crops: 12,
            overlap_margins: [4, 4],
            image_mean: [0.48145466, 0.4578275, 0.40821073],
            image_std: [0.26862954, 0.26130258, 0.27577711],
        }
    }
}

impl ProcessorConfig {
    /// Reads `preprocessor_config.json`, checking that its geometry is one this processor handles.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let err = |reason: String| DataError::ProcessorConfig {
            path: path.into(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let cfg: Self = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        cfg.check().map_err(err)?;
        Ok(cfg)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let [h, w] = self.base_image_input_size;
        let p = self.image_patch_size;
        let ok = h == w
            && p > 0
            && h % p == 0
            && (h / p).is_multiple_of(2)
            && self.image_token_length_h == h / p / 2
            && self.image_token_length_w == w / p / 2
            && self.overlap_margins.iter().all(|m| m % 2 == 0)
            && self.overlap_margins[0] + self.overlap_margins[1] < h / p
            && self.max_crops >= 1
            && self.image_std.iter().all(|s| *s > 0.0);
        if ok {
            Ok(())
        } else {
            Err(format!("unsupported geometry {self:?}: square crops of an even patch grid, 2x2 pooling, even margins"))
        }
    }

    fn crop(&self) -> usize {
        self.base_image_input_size[0]
    }
    fn patches(&self) -> usize {
        self.crop() / self.image_patch_size
    }
    fn margin_patches(&self) -> usize {
        self.overlap_margins[0] + self.overlap_margins[1]
    }
    /// Stride between tiles in pixels (224).
    fn window_px(&self) -> usize {
        (self.patches() - self.margin_patches()) * self.image_patch_size
    }
    /// Margin total in pixels (112).
    fn margin_px(&self) -> usize {
        self.margin_patches() * self.image_patch_size
    }
    /// Pooled cells per crop side (12).
    fn pooled(&self) -> usize {
        self.patches() / 2
    }
}

/// The four processor outputs for one image and prompt, unbatched, as flat row-major arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct MolmoInputs {
    /// [L]: BOS, the image block, the user turn.
    pub input_ids: Vec<u32>,
    /// [n_crops, patches, patch_dim]: the global crop then the tiles, normalised pixels.
    pub images: Vec<f32>,
    /// [n_crops, pooled cells]: position in `input_ids` per pooled cell, -100 for margins.
    pub image_input_idx: Vec<i32>,
    /// [n_crops, patches]: fraction of real pixels per patch, rows shifted as the processor does.
    pub image_masks: Vec<f32>,
    pub n_crops: usize,
    pub patches_per_crop: usize,
    pub patch_dim: usize,
    pub pooled_per_crop: usize,
    /// Tiling chosen (rows, cols).
    pub tiling: (usize, usize),
    /// The image the inputs were made from (width, height): points are relative to it.
    pub image_size: (usize, usize),
}

impl MolmoInputs {
    /// Number of tokens before the user turn (BOS + image block).
    pub fn image_prefix_len(&self, special: &SpecialTokens) -> usize {
        self.input_ids
            .iter()
            .rposition(|&t| t == special.im_end)
            .map_or(1, |p| p + 1)
    }
}

// ------------------------------------------------------------------------------------------------
// Resize (TensorFlow ScaleAndTranslate, triangle kernel, antialias)
// ------------------------------------------------------------------------------------------------

/// Taps of one output sample: first input index and normalised weights.
struct Span {
    start: usize,
    weights: Vec<f32>,
}

fn spans(n: usize, m: usize) -> Vec<Span> {
    let scale = m as f32 / n as f32;
    let inv = (1.0f64 / scale as f64) as f32;
    let ks = inv.max(1.0);
    let inv_ks = 1.0f32 / ks;
    let last = n as i64 - 1;
    (0..m)
        .map(|x| {
            let s = (x as f32 + 0.5) * inv;
            let start = ((s - ks - 0.5).ceil() as i64).clamp(0, last);
            let end = ((s + ks - 0.5).floor() as i64).clamp(0, last);
            let mut weights: Vec<f32> = (start..=end)
                .map(|j| {
                    let a = ((j as f32 + 0.5 - s) * inv_ks).abs();
                    if a < 1.0 {
                        1.0 - a
                    } else {
                        0.0
                    }
                })
                .collect();
            let mut sum = 0.0f32;
            for w in &weights {
                sum += *w;
            }
            if sum.abs() >= 1000.0 * f32::MIN_POSITIVE {
                let r = 1.0f32 / sum;
                for w in &mut weights {
                    *w *= r;
                }
            }
            Span {
                start: start as usize,
                weights,
            }
        })
        .collect()
}

/// `tf.image.resize(x, [out_h, out_w], bilinear, antialias=True)` of an HWC f32 image with `ch`
/// channels: rows first, then columns, f32 accumulation in ascending tap order; clipped to [0, 1].
pub fn resize_tf_antialias(
    src: &[f32],
    h: usize,
    w: usize,
    ch: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    let row = w * ch;
    let mut mid = vec![0f32; out_h * row];
    for (y, span) in spans(h, out_h).iter().enumerate() {
        let out = &mut mid[y * row..(y + 1) * row];
        for (k, &wt) in span.weights.iter().enumerate() {
            let inp = &src[(span.start + k) * row..(span.start + k + 1) * row];
            for (o, i) in out.iter_mut().zip(inp) {
                *o += wt * i;
            }
        }
    }
    let col_spans = spans(w, out_w);
    let mut out = vec![0f32; out_h * out_w * ch];
    for y in 0..out_h {
        let inp = &mid[y * row..(y + 1) * row];
        let o_row = &mut out[y * out_w * ch..(y + 1) * out_w * ch];
        for (x, span) in col_spans.iter().enumerate() {
            for c in 0..ch {
                let mut acc = 0f32;
                for (k, &wt) in span.weights.iter().enumerate() {
                    acc += wt * inp[(span.start + k) * ch + c];
                }
                o_row[x * ch + c] = acc;
            }
        }
    }
    for v in &mut out {
        *v = v.clamp(0.0, 1.0);
    }
    out
}

/// Letterbox of `image` into `dh` x `dw`: aspect-preserving TF resize (sizes truncated from f32),
/// centred zero padding, then CLIP normalisation of every pixel. Returns (HWC f32, validity mask).
pub fn resize_and_pad(
    image: &RgbImage,
    dh: usize,
    dw: usize,
    cfg: &ProcessorConfig,
) -> (Vec<f32>, Vec<bool>) {
    let (h, w) = (image.height, image.width);
    let s = (dh as f32 / h as f32).min(dw as f32 / w as f32);
    // A side that would vanish keeps one pixel (the reference cannot resize to zero).
    let sh = ((h as f32 * s) as usize).clamp(1, dh);
    let sw = ((w as f32 * s) as usize).clamp(1, dw);
    let k = 1.0f32 / 255.0;
    let src: Vec<f32> = image.data.iter().map(|&v| v as f32 * k).collect();
    let resized = resize_tf_antialias(&src, h, w, 3, sh, sw);
    let top = (dh - sh) / 2;
    let left = (dw - sw) / 2;
    let mut out = vec![0f32; dh * dw * 3];
    let mut mask = vec![false; dh * dw];
    for y in 0..sh {
        let dst = ((top + y) * dw + left) * 3;
        out[dst..dst + sw * 3].copy_from_slice(&resized[y * sw * 3..(y + 1) * sw * 3]);
        mask[(top + y) * dw + left..(top + y) * dw + left + sw].fill(true);
    }
    for px in out.chunks_exact_mut(3) {
        for ((v, mean), std) in px.iter_mut().zip(cfg.image_mean).zip(cfg.image_std) {
            *v = (*v - mean) / std;
        }
    }
    (out, mask)
}

// ------------------------------------------------------------------------------------------------
// Tiling
// ------------------------------------------------------------------------------------------------

/// `select_tiling`: the (rows, cols) with rows * cols <= max_crops that needs the least upscaling,
/// or, when every tiling downsizes, the least downscaling; ties to fewer crops, then fewer rows.
pub fn select_tiling(h: usize, w: usize, cfg: &ProcessorConfig) -> (usize, usize) {
    let patch = cfg.window_px() as f32;
    let hh = h as f32 - cfg.margin_px() as f32;
    let ww = w as f32 - cfg.margin_px() as f32;
    let mut cands: Vec<(usize, usize)> = Vec::new();
    for i in 1..=cfg.max_crops {
        for j in 1..=cfg.max_crops {
            if i * j <= cfg.max_crops {
                cands.push((i, j));
            }
        }
    }
    cands.sort_by_key(|&(i, j)| (i * j, i));
    let req: Vec<f32> = cands
        .iter()
        .map(|&(i, j)| ((i as f32 * patch) / hh).min((j as f32 * patch) / ww))
        .collect();
    let first_best = |vals: &[f32], better: fn(f32, f32) -> bool| {
        let mut best = 0;
        for k in 1..vals.len() {
            if better(vals[k], vals[best]) {
                best = k;
            }
        }
        best
    };
    let pick = if req.iter().all(|&r| r < 1.0) {
        first_best(&req, |a, b| a > b)
    } else {
        let adj: Vec<f32> = req
            .iter()
            .map(|&r| if r < 1.0 { 1e10 } else { r })
            .collect();
        first_best(&adj, |a, b| a < b)
    };
    cands[pick]
}

// ------------------------------------------------------------------------------------------------
// The processor
// ------------------------------------------------------------------------------------------------

/// The token side of one image: tiling, the image block after BOS, and `image_input_idx`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageLayout {
    pub tiling: (usize, usize),
    /// [BOS] + `<im_start>` ... `<im_end>` `<im_start>` ... `<im_end>`.
    pub input_ids: Vec<u32>,
    /// [n_crops * pooled cells], -100 for dropped margin cells.
    pub image_input_idx: Vec<i32>,
}

/// Image + prompt to model inputs, with the tokenizer and processor settings of one checkpoint.
#[derive(Debug, Clone)]
pub struct Processor {
    pub tokenizer: MolmoTokenizer,
    pub config: ProcessorConfig,
}

/// Copies the patches of the 336x336 window at (y0, x0) of an HWC canvas of width `cw` into
/// `out` ([patches, patch_dim], (dy, dx, c) order).
fn patchify(
    canvas: &[f32],
    cw: usize,
    y0: usize,
    x0: usize,
    cfg: &ProcessorConfig,
    out: &mut Vec<f32>,
) {
    let (n, p) = (cfg.patches(), cfg.image_patch_size);
    for py in 0..n {
        for px in 0..n {
            for dy in 0..p {
                let start = ((y0 + py * p + dy) * cw + x0 + px * p) * 3;
                out.extend_from_slice(&canvas[start..start + p * 3]);
            }
        }
    }
}

/// Fraction of real pixels in each patch of the window at (y0, x0) of a mask of width `cw`.
fn patch_fractions(
    mask: &[bool],
    cw: usize,
    y0: usize,
    x0: usize,
    cfg: &ProcessorConfig,
    out: &mut Vec<f32>,
) {
    let (n, p) = (cfg.patches(), cfg.image_patch_size);
    for py in 0..n {
        for px in 0..n {
            let mut k = 0usize;
            for dy in 0..p {
                let start = (y0 + py * p + dy) * cw + x0 + px * p;
                k += mask[start..start + p].iter().filter(|&&b| b).count();
            }
            out.push(k as f32 / (p * p) as f32);
        }
    }
}

/// Kept pooled range of a tile at position `i` of `n` along an axis (overlap margins dropped).
fn kept_range(i: usize, n: usize, pooled: usize, lm: usize, rm: usize) -> std::ops::Range<usize> {
    let lo = if i == 0 { 0 } else { lm };
    let hi = if i + 1 == n { pooled } else { pooled - rm };
    lo..hi
}

impl Processor {
    /// Loads `tokenizer.json` and `preprocessor_config.json` (defaults when absent) of a model dir.
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let tokenizer = MolmoTokenizer::from_dir(dir)?;
        let pc = dir.join("preprocessor_config.json");
        let config = if pc.is_file() {
            ProcessorConfig::from_file(pc)?
        } else {
            ProcessorConfig::default()
        };
        Ok(Self { tokenizer, config })
    }

    /// Text-only inputs: [BOS] + the user turn.
    pub fn text_ids(&self, message: &str) -> Result<Vec<u32>> {
        let mut ids = vec![self.tokenizer.special().bos()];
        ids.extend(encode_user_turn(&self.tokenizer, message)?);
        Ok(ids)
    }

    /// The user turn of `message` alone (what follows BOS and the image block).
    pub fn user_turn(&self, message: &str) -> Result<Vec<u32>> {
        encode_user_turn(&self.tokenizer, message)
    }

    /// The user turn of `message` appended to the image prefix of `inputs` (same image, new prompt).
    pub fn with_prompt(&self, inputs: &MolmoInputs, message: &str) -> Result<Vec<u32>> {
        let n = inputs.image_prefix_len(&self.tokenizer.special());
        let mut ids = inputs.input_ids[..n].to_vec();
        ids.extend(encode_user_turn(&self.tokenizer, message)?);
        Ok(ids)
    }

    /// The image token block ([BOS] + tokens) and `image_input_idx` for an image of this size,
    /// without touching pixels.
    pub fn layout(&self, width: usize, height: usize) -> ImageLayout {
        let cfg = &self.config;
        let sp = self.tokenizer.special();
        let (rows, cols) = select_tiling(height, width, cfg);
        let (win, p) = (cfg.window_px(), cfg.image_patch_size);
        let n_crops = 1 + rows * cols;
        // Token block: [BOS] <im_start> global rows <im_end> <im_start> tile rows <im_end>.
        let pooled = cfg.pooled();
        let (lm, rm) = (cfg.overlap_margins[0] / 2, cfg.overlap_margins[1] / 2);
        let win_pooled = win / p / 2;
        let hp = rows * win_pooled + (pooled - win_pooled);
        let wp = cols * win_pooled + (pooled - win_pooled);
        let mut ids = vec![sp.bos(), sp.im_start];
        for _ in 0..pooled {
            ids.extend(std::iter::repeat_n(sp.im_patch, pooled));
            ids.push(sp.im_col);
        }
        ids.push(sp.im_end);
        let s2 = ids.len();
        ids.push(sp.im_start);
        for _ in 0..hp {
            ids.extend(std::iter::repeat_n(sp.im_patch, wp));
            ids.push(sp.im_col);
        }
        ids.push(sp.im_end);

        let cells = pooled * pooled;
        let mut idx = Vec::with_capacity(n_crops * cells);
        for r in 0..pooled {
            for c in 0..pooled {
                idx.push((2 + (pooled + 1) * r + c) as i32);
            }
        }
        for i in 0..rows {
            let kr = kept_range(i, rows, pooled, lm, rm);
            for j in 0..cols {
                let kc = kept_range(j, cols, pooled, lm, rm);
                for r in 0..pooled {
                    for c in 0..pooled {
                        idx.push(if kr.contains(&r) && kc.contains(&c) {
                            (s2 + 1 + (win_pooled * i + r) * (wp + 1) + win_pooled * j + c) as i32
                        } else {
                            -100
                        });
                    }
                }
            }
        }

        ImageLayout {
            tiling: (rows, cols),
            input_ids: ids,
            image_input_idx: idx,
        }
    }

    /// The processor's `process(text=message, images=[image])`.
    pub fn process(&self, image: &RgbImage, message: &str) -> Result<MolmoInputs> {
        let text = encode_user_turn(&self.tokenizer, message)?;
        let mut inputs = self.process_image(image)?;
        inputs.input_ids.extend(text);
        Ok(inputs)
    }

    /// Crops, masks, the image token block (after BOS) and `image_input_idx`, without text.
    pub fn process_image(&self, image: &RgbImage) -> Result<MolmoInputs> {
        let cfg = &self.config;
        if image.width == 0
            || image.height == 0
            || image.data.len() != image.width * image.height * 3
        {
            return Err(DataError::EmptyImage {
                width: image.width,
                height: image.height,
            });
        }
        let layout = self.layout(image.width, image.height);
        let (rows, cols) = layout.tiling;
        let (crop, win, margin) = (cfg.crop(), cfg.window_px(), cfg.margin_px());
        let (n, p) = (cfg.patches(), cfg.image_patch_size);
        let patch_dim = p * p * 3;
        let n_crops = 1 + rows * cols;

        let (th, tw) = (rows * win + margin, cols * win + margin);
        let (tiles, tile_mask) = resize_and_pad(image, th, tw, cfg);
        let (global, _) = resize_and_pad(image, crop, crop, cfg);

        let mut images = Vec::with_capacity(n_crops * n * n * patch_dim);
        patchify(&global, crop, 0, 0, cfg, &mut images);
        let mut masks = Vec::with_capacity(n_crops * n * n);
        for i in 0..rows {
            for j in 0..cols {
                patchify(&tiles, tw, i * win, j * win, cfg, &mut images);
                patch_fractions(&tile_mask, tw, i * win, j * win, cfg, &mut masks);
            }
        }
        // The processor has no mask row for the global crop: it appends a row of -1 instead.
        masks.resize(n_crops * n * n, -1.0);

        Ok(MolmoInputs {
            input_ids: layout.input_ids,
            images,
            image_input_idx: layout.image_input_idx,
            image_masks: masks,
            n_crops,
            patches_per_crop: n * n,
            patch_dim,
            pooled_per_crop: cfg.pooled() * cfg.pooled(),
            tiling: (rows, cols),
            image_size: (image.width, image.height),
        })
    }
}
