//! `graspmolmo-train`: fine-tune Molmo from a TOML run config, resumable.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use graspmolmo_train::config::RunConfig;
use graspmolmo_train::run::Run;
use graspmolmo_train::TrainError;

/// The step's large intermediates are allocated and freed over and over; mimalloc with purging
/// off reuses their pages instead of faulting in fresh zeroed ones (as `graspmolmo` does).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "graspmolmo-train",
    version,
    about = "Fine-tune Molmo / GraspMolmo on a weighted data mixture (loss, groups, AdamW and schedule of the original).",
    after_help = "Writes <run.out>/checkpoints/step-NNNNNN/ (Hugging Face layout: loads in `graspmolmo predict --model`), <run.out>/metrics.jsonl (one JSON object per step; `graspmolmo-train plot <run.out>` draws it) and <run.out>/config.toml.\nExit codes: 0 done, 1 failure, 2 bad config or input, 4 non-finite loss (the last good checkpoint is kept)."
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Sub>,
    /// Run config (TOML); see train/examples/*.toml.
    #[arg(long, required = true)]
    config: Option<PathBuf>,
    /// Continue from a checkpoint folder, or from the newest complete checkpoint of a run folder.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Stop after this step (the schedule still spans run.max_steps).
    #[arg(long)]
    max_steps: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Print the run summary as JSON.
    #[arg(long)]
    json: bool,
    /// Log more (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count)]
    verbose: u8,
}

#[derive(clap::Subcommand)]
enum Sub {
    /// Merge a LoRA checkpoint's adapters (PEFT layout) into its base: a model folder that
    /// `graspmolmo predict --model` loads as is.
    MergeLora {
        /// The base model folder the adapters were trained on.
        #[arg(long)]
        base: PathBuf,
        /// A checkpoint folder with adapter_model.safetensors and adapter_config.json.
        #[arg(long)]
        adapter: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Per-GPU memory of the run's model under plain data parallelism (ddp), ZeRO-1 and LoRA,
    /// from the model config and freeze settings, and which fits.
    Plan {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        gpus: usize,
        /// Memory of one GPU, GiB.
        #[arg(long)]
        gpu_memory: f64,
        /// Tokens of one example (760: a 640x480 frame and the GraspMolmo prompt).
        #[arg(long, default_value_t = 760)]
        tokens: usize,
        /// Crops of one example's image (7 for 640x480).
        #[arg(long, default_value_t = 7)]
        crops: usize,
        #[arg(long, default_value_t = 16)]
        lora_rank: usize,
        #[arg(long)]
        json: bool,
    },
    /// Draw a run's training curves from its metrics.jsonl as a PNG: the loss per target token
    /// against steps (each step's and a running mean) and the accuracy (next-token, the
    /// held-out eval's points at each eval, and the held-out PRISM top-1 of every checkpoint
    /// evaluated with `graspmolmo eval prism --model RUN/checkpoints/step-N --out
    /// RUN/evals/step-N`, beside its random baseline). Works on a run in progress.
    Plot {
        /// The run folder (`run.out`), or its metrics.jsonl.
        run: PathBuf,
        /// The PNG to write (default: curves.png beside metrics.jsonl).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print what was drawn as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print the first examples of the run's mixture in sampling order (no model is loaded):
    /// source, prompt, target, image size and the sha256 of the decoded RGB bytes.
    Inspect {
        #[arg(long)]
        config: PathBuf,
        #[arg(long, default_value_t = 10)]
        count: usize,
        /// Instead: draw this many (source, index) pairs without loading them and print each
        /// source's configured and realised share of the mixture.
        #[arg(long)]
        shares: Option<usize>,
        /// One JSON object per line.
        #[arg(long)]
        json: bool,
        /// Also write each example's image with its target's points drawn on it (green discs)
        /// to this folder, as NNNN-<source>.png, to look at what the run trains on.
        #[arg(long, value_name = "DIR")]
        images: Option<PathBuf>,
    },
    /// Download every image a parquet set references (`image_url`, checked against
    /// `image_sha256` when the set has it) into a content-addressed cache: parallel, with
    /// retries and back-off, resumable (cached images are not fetched again), atomic writes.
    /// Writes <cache>/fetch-report.json with the URLs that failed and why. Exit 0 when every image
    /// is cached, 3 when some could not be (training skips and counts their examples).
    FetchImages {
        /// The dataset folder (data/*.parquet, as on the Hugging Face hub).
        #[arg(long)]
        data: PathBuf,
        /// The cache folder (default: <data>/images); give it to the source as `images`.
        #[arg(long)]
        cache: Option<PathBuf>,
        /// Only the files of this split (train-*.parquet).
        #[arg(long)]
        split: Option<String>,
        /// Downloads at a time.
        #[arg(long, default_value_t = 8)]
        jobs: usize,
        /// Tries per image.
        #[arg(long, default_value_t = 3)]
        tries: usize,
        /// Seconds to wait for one server's answer.
        #[arg(long, default_value_t = 60)]
        timeout: u64,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Exit code of `fetch-images` when some images could not be cached.
const EXIT_SOME_IMAGES_FAILED: u8 = 3;

fn fetch_images(cli: &Sub) -> anyhow::Result<u8> {
    let Sub::FetchImages {
        data,
        cache,
        split,
        jobs,
        tries,
        timeout,
        quiet,
        json,
    } = cli
    else {
        return Ok(0);
    };
    let cache = cache.clone().unwrap_or_else(|| data.join("images"));
    let images = graspmolmo_train::data::images::images_of(data, split.as_deref())?;
    let opts = graspmolmo_train::data::images::FetchOptions {
        jobs: *jobs,
        tries: *tries,
        timeout: std::time::Duration::from_secs(*timeout),
        progress: !*quiet,
    };
    let report = graspmolmo_train::data::images::fetch(&cache, &images, &opts)?;
    let text = serde_json::to_vec_pretty(&report)?;
    graspmolmo_weights::fsutil::write_atomic(&cache.join("fetch-report.json"), &text)?;
    if *json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} images: {} already cached, {} downloaded, {} failed ({} with another sha256) -> {}",
            report.images,
            report.already_cached,
            report.downloaded,
            report.failed.len(),
            report.hash_mismatch.len(),
            cache.display()
        );
        for (url, why) in report.failed.iter().take(20) {
            println!("  {url}: {why}");
        }
        if report.failed.len() > 20 {
            println!(
                "  ... {} more in {}",
                report.failed.len() - 20,
                cache.join("fetch-report.json").display()
            );
        }
    }
    Ok(if report.failed.is_empty() {
        0
    } else {
        EXIT_SOME_IMAGES_FAILED
    })
}

fn shares(config: &std::path::Path, draws: usize, json: bool) -> anyhow::Result<()> {
    let cfg = RunConfig::from_file(config)?;
    let rows = graspmolmo_train::inspect::shares(&cfg, draws)?;
    if json {
        for r in &rows {
            println!("{}", serde_json::to_string(r)?);
        }
        return Ok(());
    }
    println!("mixture over {draws} draws (seed {})", cfg.data.seed);
    println!("| source | group | examples | configured | realised |");
    println!("|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.2}% | {:.2}% |",
            r.source,
            r.group.as_deref().unwrap_or("-"),
            r.examples,
            r.configured * 100.0,
            r.realised * 100.0
        );
    }
    Ok(())
}

fn inspect(
    config: &std::path::Path,
    count: usize,
    images: Option<&std::path::Path>,
    json: bool,
) -> anyhow::Result<()> {
    let cfg = RunConfig::from_file(config)?;
    for row in graspmolmo_train::inspect::inspect(&cfg, count, images)? {
        if json {
            println!("{}", serde_json::to_string(&row)?);
            continue;
        }
        println!("#{} {}[{}]", row.draw, row.source, row.index);
        match &row.error {
            Some(e) => println!("  error: {e}"),
            None => {
                println!(
                    "  image {}x{} sha256 {}",
                    row.width, row.height, row.rgb_sha256
                );
                println!("  prompt: {}", row.prompt);
                println!("  target: {}", row.target.replace('\n', "\\n"));
                if let Some(p) = &row.picture {
                    println!("  picture: {}", p.display());
                }
            }
        }
    }
    Ok(())
}

fn plan(cli: &Sub) -> anyhow::Result<()> {
    let Sub::Plan {
        config,
        gpus,
        gpu_memory,
        tokens,
        crops,
        lora_rank,
        json,
    } = cli
    else {
        return Ok(());
    };
    let cfg = RunConfig::from_file(config)?;
    let inputs = graspmolmo_train::plan::PlanInputs {
        gpus: *gpus,
        gpu_memory_gib: *gpu_memory,
        tokens: *tokens,
        crops: *crops,
        lora_rank: *lora_rank,
        ..Default::default()
    };
    let p = graspmolmo_train::plan::plan(&cfg, inputs)?;
    if *json {
        println!("{}", serde_json::to_string(&p)?);
        return Ok(());
    }
    let g = |b: f64| format!("{:.1}", b / (1u64 << 30) as f64);
    println!(
        "{} parameters ({} trained, {} in rank-{lora_rank} LoRA adapters); {} GPUs of {} GiB; one example of {} tokens, {} crops at a time",
        p.parameters, p.trained_parameters, p.lora_parameters, p.gpus, p.gpu_memory_gib, p.tokens_per_example, p.crops_per_example
    );
    let recomputed: Vec<String> = p
        .activation_checkpointing
        .iter()
        .map(|c| format!("{c:?}").to_lowercase())
        .collect();
    println!(
        "activation checkpointing: {}",
        if recomputed.is_empty() {
            "none (set [run] activation_checkpointing = [\"vit\", \"decoder\"])".into()
        } else {
            recomputed.join(", ")
        }
    );
    println!("| scheme | weights | gradients | master weights | moments | activations | total GiB | fits |");
    println!("|---|---|---|---|---|---|---|---|");
    for s in &p.schemes {
        let t = &s.terms;
        println!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {} |",
            s.scheme,
            g(t.weights),
            g(t.gradients),
            g(t.master_weights),
            g(t.moments),
            g(t.activations),
            s.total_gib,
            if s.fits { "yes" } else { "no" }
        );
    }
    Ok(())
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    if let Some(Sub::MergeLora { base, adapter, out }) = &cli.command {
        let dir = graspmolmo_train::checkpoint::merge_lora(base, adapter, out)?;
        println!("{}", dir.display());
        return Ok(());
    }
    if let Some(sub @ Sub::Plan { .. }) = &cli.command {
        return plan(sub);
    }
    if let Some(Sub::Plot { run, out, json }) = &cli.command {
        let s = graspmolmo_train::curves::write_curves(run, out.as_deref())?;
        if *json {
            println!("{}", serde_json::to_string(&s)?);
        } else {
            let loss = |l: Option<f64>| l.map_or("-".into(), |l| format!("{l:.4}"));
            println!(
                "{}: {} steps, loss {} -> {}{}",
                s.png.display(),
                s.steps,
                loss(s.first_loss),
                loss(s.last_loss),
                s.evals.last().map_or(String::new(), |(step, a)| format!(
                    "; {} evals, the last (step {step}) {:.1}%",
                    s.evals.len(),
                    100.0 * a
                ))
            );
            for e in &s.prism_evals {
                println!(
                    "  eval prism at step {}: top-1 {:.1}% of {} (random {:.1}%)",
                    e.step,
                    100.0 * e.top1,
                    e.samples,
                    100.0 * e.random_expected
                );
            }
        }
        return Ok(());
    }
    if let Some(Sub::Inspect {
        config,
        count,
        shares: draws,
        json,
        images,
    }) = &cli.command
    {
        return match draws {
            Some(n) => shares(config, *n, *json),
            None => inspect(config, *count, images.as_deref(), *json),
        };
    }
    let Some(config) = &cli.config else {
        anyhow::bail!("--config is required");
    };
    let cfg = RunConfig::from_file(config)?;
    let launch = graspmolmo_train::dist::detect(|k| std::env::var(k).ok())?;
    // Each rank takes the GPU of its local rank (the CPU in a CPU build).
    let device = graspmolmo_model::device_at(launch.local_rank);
    let comm = graspmolmo_train::dist::connect(&launch, &device)?;
    let comm = watch(comm, &cfg.run.out)?;
    let lead = comm.rank() == 0;
    if lead || launch.world_size > 1 {
        eprintln!(
            "graspmolmo-train: {launch}; collectives: {}; device {:?}{}",
            comm.backend(),
            device,
            match (
                cfg.run.zero1,
                cfg.run.precision.compute_dtype(&device) != candle_core::DType::F32
                    && cfg.lora.is_none(),
            ) {
                (true, true) => "; ZeRO-1 (bf16 weights on every rank; f32 master weights and Adam moments sharded)",
                (true, false) => "; ZeRO-1 (Adam moments sharded)",
                _ => "",
            }
        );
    }
    let mut run = Run::distributed(cfg, cli.resume.as_deref(), &device, comm)?;
    let summary = run.train(cli.max_steps, !cli.quiet)?;
    if !lead {
        return Ok(());
    }
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "trained to step {} (loss {}); last checkpoint {}; {} examples skipped",
            summary.steps,
            summary.final_loss.map_or("-".into(), |l| format!("{l:.4}")),
            summary
                .last_checkpoint
                .as_ref()
                .map_or("-".into(), |p| p.display().to_string()),
            summary.skipped_examples
        );
        for (step, acc) in &summary.eval_point_accuracy {
            println!(
                "  eval at step {step}: {:.1}% of points inside the target",
                100.0 * acc
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    graspmolmo_model::keep_freed_memory();
    let cli = Cli::parse();
    graspmolmo_data::logging::init_logging(cli.verbose);
    if let Some(sub @ Sub::FetchImages { .. }) = &cli.command {
        return match fetch_images(sub) {
            Ok(code) => ExitCode::from(code),
            Err(e) => {
                eprintln!("error: {}", e.root_cause());
                ExitCode::from(2)
            }
        };
    }
    match run(&cli).context("graspmolmo-train failed") {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", e.root_cause());
            let code = match e.chain().find_map(|c| c.downcast_ref::<TrainError>()) {
                Some(TrainError::NonFinite(_)) => 4,
                Some(
                    TrainError::Config(_)
                    | TrainError::Data { .. }
                    | TrainError::Example { .. }
                    | TrainError::DataPipeline(_)
                    | TrainError::Weights(_)
                    | TrainError::Checkpoint { .. }
                    | TrainError::Lock(_)
                    | TrainError::Distributed(_),
                ) => 2,
                _ => 1,
            };
            ExitCode::from(code)
        }
    }
}

/// A job of several ranks under the watchdog (`GRASPMOLMO_DIST_TIMEOUT`): a frozen or lost rank
/// ends this process with `EXIT_RANK_LOST`, and the launcher ends the job.
fn watch(
    comm: Box<dyn graspmolmo_train::dist::Collective>,
    run_dir: &std::path::Path,
) -> anyhow::Result<Box<dyn graspmolmo_train::dist::Collective>> {
    use graspmolmo_train::dist::watchdog::{self, Watched};
    if comm.world_size() == 1 {
        return Ok(comm);
    }
    let Some(timeout) = watchdog::timeout_from_env(|k| std::env::var(k).ok())? else {
        return Ok(comm);
    };
    let watched = Watched::new(comm, run_dir, timeout, |lost| {
        eprintln!("graspmolmo-train: {}", lost.message);
        std::process::exit(watchdog::EXIT_RANK_LOST);
    })?;
    Ok(Box::new(watched))
}
