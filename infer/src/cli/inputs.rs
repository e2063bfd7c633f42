//! `graspmolmo inputs`: the model inputs of an image and prompt, written to safetensors.

use std::path::PathBuf;

use graspmolmo_data::Processor;
use graspmolmo_infer::{inputs, InferError};

use super::open_image;

#[derive(clap::Args)]
pub struct InputsCmd {
    #[arg(long)]
    image: PathBuf,
    #[arg(long)]
    prompt: String,
    #[arg(long)]
    out: PathBuf,
    /// Folder with tokenizer.json and preprocessor_config.json (a model directory).
    #[arg(long)]
    model: PathBuf,
}

impl InputsCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let img = open_image(&self.image)?;
        let processor = Processor::from_dir(&self.model).map_err(InferError::from)?;
        let prepared = processor
            .process(&img, &self.prompt)
            .map_err(InferError::from)?;
        inputs::write_safetensors(&prepared, &self.out)?;
        eprintln!(
            "wrote {} ({} tokens, {} crops, tiling {}x{})",
            self.out.display(),
            prepared.input_ids.len(),
            prepared.n_crops,
            prepared.tiling.0,
            prepared.tiling.1
        );
        Ok(0)
    }
}
