//! `graspmolmo generate`: Molmo's answer to a prompt, about an image or text-only.

use std::path::PathBuf;

use graspmolmo_infer::MolmoRunner;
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
    #[arg(long, value_enum, default_value = "f32")]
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
            ..Default::default()
        };
        let out = runner.generate(image.as_ref(), &self.prompt, &cfg)?;
        if self.json {
            println!("{}", serde_json::to_string(&out)?);
        } else {
            println!("{}", out.text);
        }
        Ok(0)
    }
}
