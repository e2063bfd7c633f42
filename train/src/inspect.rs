//! `graspmolmo-train inspect`: the first examples of a run's mixture in sampling order (the same
//! sampler and seed as training), without loading a model: source, prompt, target, image size
//! and the sha256 of the decoded RGB bytes, to check what a run will see; optionally each
//! example's image with its target's points drawn on it, to look at.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::config::RunConfig;
use crate::data::MixtureSampler;
use crate::run::build_sources;
use crate::Result;

/// One drawn example.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InspectRow {
    /// Position in the sampling order (0-based).
    pub draw: usize,
    pub source: String,
    /// Index of the example within its source.
    pub index: usize,
    pub prompt: String,
    pub target: String,
    pub width: usize,
    pub height: usize,
    /// sha256 of the decoded RGB bytes (row-major, 3 bytes a pixel).
    pub rgb_sha256: String,
    /// Why the example could not be loaded (training skips it), if it could not.
    pub error: Option<String>,
    /// The picture written for it (`inspect --images`): the image with the target's points.
    pub picture: Option<PathBuf>,
}

/// The first `count` examples the run's sampler draws; with `pictures`, each loaded example's
/// image is also written there as `NNNN-<source>.png` with its target's points drawn on it (a
/// green disc ringed in black each), atomically, the folder created if needed.
pub fn inspect(cfg: &RunConfig, count: usize, pictures: Option<&Path>) -> Result<Vec<InspectRow>> {
    if let Some(dir) = pictures {
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    }
    let sources = build_sources(cfg)?;
    let lens: Vec<usize> = sources.iter().map(|s| s.len()).collect();
    let weights = crate::data::mixture_weights(&cfg.data, &lens)?;
    let mut sampler = MixtureSampler::new(&weights, &lens, cfg.data.seed)?;
    let mut rng = crate::data::SplitMix64(cfg.data.seed ^ 0x0057_171E);
    let mut out = Vec::with_capacity(count);
    for draw in 0..count {
        let (s, i) = sampler.draw();
        let src = &sources[s];
        let loaded = src
            .get_with(i, &mut rng)
            .and_then(|e| Ok((e.image.load()?, e)));
        out.push(match loaded {
            Ok((img, e)) => {
                let m = e.messages.first();
                let picture = match (pictures, m) {
                    (Some(dir), Some(m)) => {
                        let path = dir.join(format!("{draw:04}-{}.png", file_safe(src.name())));
                        write_picture(&img, &m.target, &path)?;
                        Some(path)
                    }
                    _ => None,
                };
                InspectRow {
                    draw,
                    source: src.name().to_string(),
                    index: i,
                    prompt: m.map(|m| m.prompt.clone()).unwrap_or_default(),
                    target: m.map(|m| m.target.clone()).unwrap_or_default(),
                    width: img.width,
                    height: img.height,
                    rgb_sha256: graspmolmo_data::hash::sha256_hex(&img.data),
                    error: None,
                    picture,
                }
            }
            Err(e) => InspectRow {
                draw,
                source: src.name().to_string(),
                index: i,
                prompt: String::new(),
                target: String::new(),
                width: 0,
                height: 0,
                rgb_sha256: String::new(),
                error: Some(e.to_string()),
                picture: None,
            },
        });
    }
    Ok(out)
}

fn io_error(path: &Path, source: std::io::Error) -> crate::TrainError {
    crate::TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A source name as a file name part (letters, digits, `-`, `_`; anything else `_`).
fn file_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `img` with the points of `target` drawn on it, as a PNG at `path`.
fn write_picture(img: &graspmolmo_data::RgbImage, target: &str, path: &Path) -> Result<()> {
    let mut pic = img.clone();
    let r = (img.width.min(img.height) as f64 / 40.0).max(2.0);
    for p in graspmolmo_data::points::parse_points(target) {
        let (x, y) = p.to_pixels(img.width, img.height);
        graspmolmo_data::raster::disc(&mut pic, x, y, r + 1.0, 0.0, [0, 0, 0]);
        graspmolmo_data::raster::disc(&mut pic, x, y, r, 0.0, [0, 230, 0]);
    }
    let png = pic.encode_png()?;
    graspmolmo_data::fsutil::write_atomic(path, &png).map_err(|e| io_error(path, e))?;
    Ok(())
}

/// One source's configured and realised share of a run's mixture.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ShareRow {
    pub source: String,
    pub group: Option<String>,
    pub examples: usize,
    /// The sampler's normalised weight.
    pub configured: f64,
    /// The fraction of `draws` that came from it.
    pub realised: f64,
}

/// The realised share of each source over the sampler's first `draws` draws (no example is
/// loaded), beside the configured one.
pub fn shares(cfg: &RunConfig, draws: usize) -> Result<Vec<ShareRow>> {
    let sources = build_sources(cfg)?;
    let lens: Vec<usize> = sources.iter().map(|s| s.len()).collect();
    let weights = crate::data::mixture_weights(&cfg.data, &lens)?;
    let mut sampler = MixtureSampler::new(&weights, &lens, cfg.data.seed)?;
    let mut counts = vec![0usize; sources.len()];
    for _ in 0..draws {
        counts[sampler.draw().0] += 1;
    }
    let norm = sampler.weights().to_vec();
    Ok(cfg
        .data
        .sources
        .iter()
        .enumerate()
        .map(|(i, s)| ShareRow {
            source: s.name.clone(),
            group: s.group.clone(),
            examples: lens[i],
            configured: norm[i],
            realised: counts[i] as f64 / draws.max(1) as f64,
        })
        .collect())
}
