//! `graspmolmo generate`: Molmo's answer to a prompt, about an image or text-only.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use graspmolmo_infer::{GenerateOutput, MolmoRunner};
use graspmolmo_model::{GenerationConfig, Sampling};

use super::{open_image, DtypeArg};

#[derive(clap::Args)]
pub struct GenerateCmd {
    /// Model directory (config.json, model.safetensors[.index.json], tokenizer.json).
    #[arg(long)]
    model: PathBuf,
    /// RGB image (PNG or JPEG; grayscale/RGBA are converted).
    #[arg(long)]
    image: Option<PathBuf>,
    /// The user message, e.g. "Point to the grasp that would accomplish the following task: pour me some tea".
    #[arg(long)]
    prompt: String,
    #[arg(long, default_value_t = 256)]
    max_new_tokens: usize,
    #[arg(long, value_enum, default_value = "auto")]
    dtype: DtypeArg,
    /// Sample at this temperature instead of greedy decoding.
    #[arg(long)]
    temperature: Option<f64>,
    /// Nucleus mass kept when sampling.
    #[arg(long, default_value_t = 1.0)]
    top_p: f64,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object {"token_ids", "text", "points"}.
    #[arg(long)]
    json: bool,
    /// Also write the logits each new token was chosen from to this safetensors file:
    /// `logits` (f32, [new tokens, vocabulary]; row 0 is the prompt's last position, row i the
    /// position after new token i - 1) and `token_ids` (u32, [new tokens]), for comparing with
    /// another implementation. Written atomically; 0.6 MB per token for Molmo's vocabulary.
    #[arg(long, value_name = "FILE")]
    logits: Option<PathBuf>,
}

impl GenerateCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let image = self.image.as_deref().map(open_image).transpose()?;
        let device = graspmolmo_model::default_device();
        let runner = MolmoRunner::from_dir(&self.model, self.dtype, &device)?;
        let sampling = match self.temperature {
            Some(t) => Sampling::TopP {
                temperature: t,
                top_p: self.top_p,
                seed: self.seed,
            },
            None => Sampling::Greedy,
        };
        let cfg = GenerationConfig {
            max_new_tokens: self.max_new_tokens,
            sampling,
            record_logits: self.logits.is_some(),
            ..Default::default()
        };
        let out = runner.generate(image.as_ref(), &self.prompt, &cfg)?;
        if let Some(path) = &self.logits {
            write_logits(path, &out)?;
        }
        if self.json {
            println!("{}", serde_json::to_string(&out)?);
        } else {
            println!("{}", out.text);
        }
        Ok(0)
    }
}

/// `out`'s recorded logits and token ids as safetensors at `path` (atomically).
fn write_logits(path: &Path, out: &GenerateOutput) -> anyhow::Result<()> {
    let rows = out.logits.len();
    let vocab = out.logits.first().map_or(0, Vec::len);
    let flat: Vec<f32> = out.logits.concat();
    let logits = Tensor::from_vec(flat, (rows, vocab), &Device::Cpu)?;
    let ids = Tensor::from_slice(&out.token_ids, out.token_ids.len(), &Device::Cpu)?;
    let bytes = safetensors::serialize([("logits", &logits), ("token_ids", &ids)], None)
        .with_context(|| format!("serializing the logits for {}", path.display()))?;
    graspmolmo_weights::fsutil::write_atomic(path, &bytes)
        .with_context(|| format!("writing the logits to {}", path.display()))?;
    Ok(())
}
