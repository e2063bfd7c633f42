//! Molmo with its processor: load a model directory once, then answer prompts about images.

use std::path::Path;
use std::time::Duration;

use candle_core::Device;
use graspmolmo_core::points::parse_points;
use graspmolmo_core::{MolmoInputs, Processor, RgbImage};
use graspmolmo_model::{EncodedImage, GenerationConfig, Molmo, Prefix, WeightFormat};

use crate::{inputs, Result};

/// A point of the answer, in Molmo's 0-100 coordinates and, with an image, in its pixels.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointOut {
    pub x: f64,
    pub y: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pixel: Option<[f64; 2]>,
}

/// What `generate` returns: the new token ids (a final stop token included), the decoded text
/// (special tokens skipped) and the points it contains; `prefill` and `decode` are the model's
/// times (not serialized).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GenerateOutput {
    pub token_ids: Vec<u32>,
    pub text: String,
    pub points: Vec<PointOut>,
    #[serde(skip)]
    pub prefill: Duration,
    #[serde(skip)]
    pub decode: Duration,
    /// The logits each token was chosen from, with `GenerationConfig::record_logits`
    /// (see `graspmolmo_model::Generation::logits`; not serialized).
    #[serde(skip)]
    pub logits: Vec<Vec<f32>>,
}

/// A loaded model and the tokenizer/processor of its directory.
#[derive(Debug)]
pub struct MolmoRunner {
    pub model: Molmo,
    pub processor: Processor,
}

impl MolmoRunner {
    /// Loads `dir` (config.json, safetensors, tokenizer.json, preprocessor_config.json).
    pub fn from_dir(dir: &Path, format: impl Into<WeightFormat>, device: &Device) -> Result<Self> {
        graspmolmo_weights::hub::check_model_dir(dir)?;
        let processor = Processor::from_dir(dir)?;
        let model = Molmo::from_dir(dir, format, device)?;
        Ok(Self { model, processor })
    }

    /// Preprocesses and encodes an image once, for any number of prompts.
    pub fn encode(&self, image: &RgbImage) -> Result<(MolmoInputs, EncodedImage)> {
        let prepared = self.processor.process_image(image)?;
        let encoded = self
            .model
            .encode_image(&inputs::image_inputs(&prepared, self.model.device())?)?;
        Ok((prepared, encoded))
    }

    /// Answers `prompt` (the user message) about `image`, or text-only without one.
    pub fn generate(
        &self,
        image: Option<&RgbImage>,
        prompt: &str,
        cfg: &GenerationConfig,
    ) -> Result<GenerateOutput> {
        match image {
            Some(img) => {
                let (prepared, encoded) = self.encode(img)?;
                Ok(self
                    .generate_many(&prepared, &encoded, &[prompt], cfg)?
                    .remove(0))
            }
            None => {
                let ids = self.processor.text_ids(prompt)?;
                let gen = self.model.generate(&ids, None, cfg)?;
                self.output(gen, None)
            }
        }
    }

    /// Several prompts about one encoded image.
    pub fn generate_many(
        &self,
        prepared: &MolmoInputs,
        encoded: &EncodedImage,
        prompts: &[&str],
        cfg: &GenerationConfig,
    ) -> Result<Vec<GenerateOutput>> {
        self.generate_many_until(prepared, encoded, prompts, cfg, &|| false)
    }

    /// [`generate_many`](Self::generate_many), stopping with `ModelError::Cancelled` once
    /// `cancelled` answers true (checked before every forward pass).
    pub fn generate_many_until(
        &self,
        prepared: &MolmoInputs,
        encoded: &EncodedImage,
        prompts: &[&str],
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Vec<GenerateOutput>> {
        let ids = prompts
            .iter()
            .map(|p| self.processor.with_prompt(prepared, p))
            .collect::<graspmolmo_core::Result<Vec<_>>>()?;
        let gens = self
            .model
            .generate_many_until(&ids, Some(encoded), cfg, cancelled)?;
        gens.into_iter()
            .map(|g| self.output(g, Some(prepared.image_size)))
            .collect()
    }

    /// The decoder's run over BOS and the image block of `prepared`, with which every prompt
    /// about this image starts: answer prompts from it with [`Self::generate_after_until`].
    pub fn image_prefix(&self, prepared: &MolmoInputs, encoded: &EncodedImage) -> Result<Prefix> {
        let n = prepared.image_prefix_len(&self.processor.tokenizer.special());
        Ok(self.model.prefix(&prepared.input_ids[..n], Some(encoded))?)
    }

    /// Prompts about the image of `prefix` (of `image_size` pixels), each answered from a fork
    /// of its cache (their common text run once more): what [`Self::generate_many_until`] answers.
    pub fn generate_after_until(
        &self,
        prefix: &Prefix,
        image_size: (usize, usize),
        prompts: &[&str],
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Vec<GenerateOutput>> {
        let suffixes = prompts
            .iter()
            .map(|p| self.processor.user_turn(p))
            .collect::<graspmolmo_core::Result<Vec<_>>>()?;
        let gens = self
            .model
            .generate_many_after(prefix, &suffixes, cfg, cancelled)?;
        gens.into_iter()
            .map(|g| self.output(g, Some(image_size)))
            .collect()
    }

    fn output(
        &self,
        gen: graspmolmo_model::Generation,
        image_size: Option<(usize, usize)>,
    ) -> Result<GenerateOutput> {
        let token_ids = gen.tokens;
        let text = self.processor.tokenizer.decode(&token_ids, true)?;
        let points = parse_points(&text)
            .into_iter()
            .map(|p| PointOut {
                x: p.x,
                y: p.y,
                pixel: image_size.map(|(w, h)| {
                    let (u, v) = p.to_pixels(w, h);
                    [u, v]
                }),
            })
            .collect();
        Ok(GenerateOutput {
            token_ids,
            text,
            points,
            prefill: gen.prefill,
            decode: gen.decode,
            logits: gen.logits,
        })
    }
}
