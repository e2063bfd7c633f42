//! Does the image path carry information through training? Trains the run config's model on
//! one-shape scenes that all ask "point to the red circle", so only the image says where the
//! circle is, for `STEPS` steps over `N` scenes (the first source's image size and shape radius
//! are used, its eval section is ignored). With a working
//! image path a small set (N = 16) is memorised: the loss falls far below the text-only plateau
//! (~0.43 per token on the 112-px example model) within a few hundred steps. With `--anonymous`
//! every scene asks "point to the shape" instead, so the colour and kind must be read from the
//! image too.
//!
//!   cargo run --release -p graspmolmo-train --example same_prompt -- CONFIG N STEPS [--anonymous]

use anyhow::Context;
use candle_core::Device;
use graspmolmo_train::config::{RunConfig, SourceKind};
use graspmolmo_train::data::synthetic::SyntheticPointing;
use graspmolmo_train::data::{Dataset, Example};
use graspmolmo_train::run::Run;

/// The chosen scenes of a one-shape set.
struct SamePrompt {
    inner: SyntheticPointing,
    indices: Vec<usize>,
}

impl Dataset for SamePrompt {
    fn name(&self) -> &str {
        "same-prompt"
    }
    fn len(&self) -> usize {
        self.indices.len()
    }
    fn get(&self, i: usize) -> graspmolmo_train::Result<Example> {
        self.inner.get(self.indices[i])
    }
}

fn main() -> anyhow::Result<()> {
    let usage = "usage: same_prompt CONFIG N STEPS [--anonymous]";
    let mut args = std::env::args().skip(1);
    let cfg_path = args.next().context(usage)?;
    let n: usize = args.next().context(usage)?.parse().context("N")?;
    let steps: u64 = args.next().context(usage)?.parse().context("STEPS")?;
    let anonymous = args.next().as_deref() == Some("--anonymous");
    let mut cfg = RunConfig::from_file(std::path::Path::new(&cfg_path))?;
    cfg.run.max_steps = steps;
    cfg.run.checkpoint_every = steps;
    cfg.eval = None;
    cfg.data.sources.truncate(1);
    let SourceKind::SyntheticPointing(c) = &mut cfg.data.sources[0].kind else {
        anyhow::bail!("the config's first source is not synthetic-pointing");
    };
    c.count = n;
    let (w, h) = c.image_size.unwrap_or((64, 48));
    let (rmin, rmax) = c
        .shape_radius
        .unwrap_or(graspmolmo_train::data::synthetic::DEFAULT_RADIUS);
    let inner = SyntheticPointing::new("same-prompt", 1, usize::MAX, w, h)
        .with_shapes(1, 1)
        .with_radius(rmin, rmax)
        .with_background(c.background)
        .with_anonymous(anonymous);
    let indices: Vec<usize> = if anonymous {
        (0..n).collect()
    } else {
        (0..)
            .filter(|&i| inner.scene(i).shapes[0].name() == "red circle")
            .take(n)
            .collect()
    };
    let mut run = Run::new(cfg, None, &Device::Cpu)?;
    run.sources = vec![Box::new(SamePrompt { inner, indices })];
    let summary = run.train(None, true)?;
    println!(
        "{} steps, final loss {:?}; metrics in {}",
        summary.steps,
        summary.final_loss,
        run.cfg.run.out.join("metrics.jsonl").display()
    );
    Ok(())
}
