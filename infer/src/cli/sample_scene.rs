//! `graspmolmo sample-scene`: regenerates the procedural sample scene's files.

use std::path::PathBuf;

use anyhow::Context;
use graspmolmo_infer::InferError;

#[derive(clap::Args)]
pub struct SampleSceneCmd {
    #[arg(long)]
    out: PathBuf,
}

impl SampleSceneCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let out = &self.out;
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let scene = graspmolmo_data::sample_scene::generate();
        for (name, bytes) in
            graspmolmo_data::sample_scene::files(&scene).map_err(InferError::from)?
        {
            graspmolmo_weights::fsutil::write_atomic(&out.join(name), &bytes)
                .map_err(InferError::from)?;
        }
        eprintln!(
            "wrote the sample scene ({} candidate grasps) to {}",
            scene.grasps.len(),
            out.display()
        );
        Ok(0)
    }
}
