//! Training step time (forward + backward + clipping + AdamW) and tokens/s on CPU for the tiny
//! config (`tests/fixtures/molmo-tiny`) and the mid-size config of `graspmolmo bench model`
//! (decoder 896 x 24 layers, full ViT-L/14-336), one GraspMolmo-style example of a 640x480 image
//! (7 crops; the mid-size step needs more than 24 GiB there) or, with `small`, of a 64x48 one.
//! `recompute` recomputes the ViT's and the decoder's blocks in backward (activation
//! checkpointing); `grads` times the gradients only (no clipping, no AdamW and its moments), so
//! that peak RSS shows the weights, the gradients and the activations.
//!   cargo run --release -p graspmolmo-train --example bench_step -- [tiny|mid|both] [runs] [small] [recompute] [grads] [purge]

use std::time::Instant;

use graspmolmo_data::{Processor, RgbImage};
use graspmolmo_train::batch::tokenize_with;
use graspmolmo_train::data::{Example, ImageSource, Message};
use graspmolmo_train::dist::parallel::train_step;
use graspmolmo_train::optim::Optimizer;
use graspmolmo_train::trainer::{batch_gradients, FreezeSpec, TrainModel};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    // `purge`: freed memory goes back to the OS at once, so that peak RSS is the peak of live
    // memory (by default mimalloc keeps it for reuse, which is faster but adds fragmentation).
    if args.iter().skip(3).any(|s| s == "purge") {
        graspmolmo_model::purge_freed_memory_after(0);
    } else {
        graspmolmo_model::keep_freed_memory();
    }
    let which = args.get(1).map_or("both", String::as_str);
    let runs: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let tiny = root.join("tests/fixtures/molmo-tiny");
    let processor = Processor::from_dir(&tiny)?;
    // The GraspMolmo-sized 640x480 image (7 crops) or, with `small`, a 64x48 one (2 crops).
    let small = args.iter().skip(3).any(|s| s == "small");
    let recompute = args.iter().skip(3).any(|s| s == "recompute");
    let grads_only = args.iter().skip(3).any(|s| s == "grads");
    let image_name = if small {
        "img_64x48.png"
    } else {
        "img_640x480.png"
    };
    let image = RgbImage::open(root.join("tests/fixtures/preprocess").join(image_name))?;
    let example = Example {
        image: ImageSource::Decoded(image),
        messages: vec![Message {
            prompt: "Point to the grasp that would accomplish the following task: pour me some tea".into(),
            target: "In order to accomplish the task \"pour me some tea\", the optimal grasp is described as follows: \"The grasp is on the handle of the teapot, with the fingers closing around the handle from the side\".\n\n<point x=\"65.9\" y=\"39.0\" alt=\"Where to grasp the object\">Where to grasp the object</point>".into(),
        }],
        style: Some("pointing".into()),
    };
    let device = graspmolmo_model::default_device();
    let ex = tokenize_with(&processor, &example, 0, false, &device)?;
    let mid_dir = tempfile::tempdir()?;
    let mid_cfg = mid_dir.path().join("config.json");
    std::fs::write(&mid_cfg, graspmolmo_model::MID_CONFIG)?;
    let mut configs = vec![];
    if which != "mid" {
        configs.push(("tiny", tiny.join("config.json")));
    }
    if which != "tiny" {
        configs.push(("mid-size", mid_cfg));
    }
    println!(
        "| config | params trained | tokens | step (median of {runs}) | tokens/s | peak RSS |"
    );
    println!("|---|---|---|---|---|---|");
    for (name, cfg) in configs {
        let mut model = TrainModel::random(&cfg, 0, &FreezeSpec::default(), &device)?;
        if recompute {
            model.recompute = graspmolmo_train::recompute::Recompute::all();
        }
        if let Some(b) = graspmolmo_model::peak_rss_bytes() {
            eprintln!(
                "{name}: peak RSS after building the model {:.2} GiB",
                b as f64 / (1u64 << 30) as f64
            );
        }
        let n_params: usize = model
            .trained
            .iter()
            .map(|(_, v)| v.as_tensor().elem_count())
            .sum();
        let defaults = graspmolmo_train::config::OptimConfig::default();
        let schedule = graspmolmo_train::optim::Schedule {
            warmup_steps: 200,
            warmup_min_lr: 0.0,
            alpha_f: 0.1,
            max_steps: 1000,
        };
        let mut opt = Optimizer::new(model.trained.clone(), defaults.groups(), schedule)?;
        let mut times = vec![];
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            if grads_only {
                let (g, _) = batch_gradients(&model, std::slice::from_ref(&ex), 1e-4)?;
                let bytes: usize = g
                    .get_ids()
                    .filter_map(|id| g.get_id(*id))
                    .map(graspmolmo_model::tensor_bytes)
                    .sum();
                eprintln!(
                    "{name}: gradients held {:.2} GiB in {} tensors",
                    bytes as f64 / (1u64 << 30) as f64,
                    g.get_ids().count()
                );
            } else {
                train_step(&model, &mut opt, std::slice::from_ref(&ex), 1e-4)?;
            }
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let med = times[times.len() / 2];
        let rss = graspmolmo_model::peak_rss_bytes().map_or("-".into(), |b| {
            format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
        });
        println!(
            "| {name}{}{} | {:.1} M | {} | {med:.2} s | {:.0} | {rss} |",
            if recompute { ", recompute" } else { "" },
            if grads_only { ", gradients only" } else { "" },
            n_params as f64 / 1e6,
            ex.input_ids.len(),
            ex.input_ids.len() as f64 / med
        );
    }
    Ok(())
}
