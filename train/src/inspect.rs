//! `graspmolmo-train inspect`: the first examples of a run's mixture in sampling order (the same
//! sampler and seed as training), without loading a model: source, prompt, target, image size
//! and the sha256 of the decoded RGB bytes, to check what a run will see.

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
}

/// The first `count` examples the run's sampler draws.
pub fn inspect(cfg: &RunConfig, count: usize) -> Result<Vec<InspectRow>> {
    use sha2::Digest;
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
                InspectRow {
                    draw,
                    source: src.name().to_string(),
                    index: i,
                    prompt: m.map(|m| m.prompt.clone()).unwrap_or_default(),
                    target: m.map(|m| m.target.clone()).unwrap_or_default(),
                    width: img.width,
                    height: img.height,
                    rgb_sha256: sha2::Sha256::digest(&img.data)
                        .iter()
                        .map(|b| format!("{b:02x}"))
                        .collect(),
                    error: None,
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
            },
        });
    }
    Ok(out)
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
