//! `graspmolmo datagen`: PRISM data generation. So far its first stage, `datagen assets`: the
//! built-in procedural assets as a processed asset library (meshes, ACRONYM grasp files with
//! grasp points, annotations), the input that scene generation reads.

use std::path::PathBuf;

use graspmolmo_data::datagen::{acronym, antipodal::AntipodalConfig, assets};
use graspmolmo_infer::InferError;

#[derive(clap::Subcommand)]
pub enum DatagenCommand {
    /// Write the built-in procedural assets (mug, teapot, knife, spatula, bottle, pan, scissors,
    /// hammer) as a processed asset library: meshes/<Category>/<id>.obj, grasps/<stem>.h5 in
    /// ACRONYM's layout (antipodal grasps checked against the Franka hand, grasp points,
    /// sampled_idxs) and annotations/synthetic__*.json. The same seed gives the same files.
    Assets(AssetsCmd),
}

#[derive(clap::Args)]
pub struct AssetsCmd {
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Seed of the grasp sampler (each object's seed is derived from it and its index).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Grasps kept per object at most.
    #[arg(long, default_value_t = 200)]
    grasps: usize,
    /// Candidate contact pairs drawn per object.
    #[arg(long, default_value_t = 4000)]
    candidates: usize,
    /// One JSON line per object instead of the table.
    #[arg(long)]
    json: bool,
}

impl DatagenCommand {
    pub fn run(self) -> anyhow::Result<u8> {
        match self {
            DatagenCommand::Assets(c) => c.run(),
        }
    }
}

impl AssetsCmd {
    fn run(self) -> anyhow::Result<u8> {
        std::fs::create_dir_all(&self.out).map_err(|e| InferError::Argument {
            what: "out",
            why: format!("cannot create {}: {e}", self.out.display()),
        })?;
        let cfg = AntipodalConfig {
            candidates: self.candidates,
            max_grasps: self.grasps,
            ..AntipodalConfig::default()
        };
        let assets = assets::builtin_assets();
        let library = acronym::write_library(&self.out, &assets, &cfg, self.seed)
            .map_err(InferError::from)?;
        if !self.json {
            println!("| object | parts | grasps | grasp points by ray | annotated |");
            println!("|---|---|---|---|---|");
        }
        for (asset, obj) in assets.iter().zip(&library) {
            let by_ray = obj.points.iter().filter(|(_, hit)| *hit).count();
            if self.json {
                let row = serde_json::json!({
                    "category": obj.category,
                    "object_id": obj.object_id,
                    "parts": asset.mesh.parts,
                    "grasps": obj.grasps.len(),
                    "grasp_points_by_ray": by_ray,
                    "sampled_idxs": obj.sampled,
                    "h5": obj.h5,
                });
                println!("{row}");
            } else {
                println!(
                    "| {} | {} | {} | {by_ray} | {} |",
                    obj.category,
                    asset.mesh.parts.join(", "),
                    obj.grasps.len(),
                    obj.sampled.len()
                );
            }
        }
        eprintln!("wrote {} objects to {}", library.len(), self.out.display());
        Ok(0)
    }
}
