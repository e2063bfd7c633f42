//! `graspmolmo bench ...`: benchmarks printed as tables (or JSON). The model benchmark lives
//! here; the matcher, proposer and robot benchmarks sit beside their subcommands.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use graspmolmo_data::Processor;
use graspmolmo_infer::{bench, InferError};
use graspmolmo_model::Config;

use super::{open_image, DtypeArg};

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// FR3: IK solves per second and planning one grasp against a scene cloud.
    Robot {
        #[arg(long, default_value_t = 300_000)]
        cloud_points: usize,
        #[arg(long, default_value_t = 2000)]
        ik_solves: usize,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
    /// Contact-GraspNet on a tabletop cloud (the sample scene): FPS, ball query, network, total.
    Propose {
        #[arg(long, default_value_t = 20_000)]
        points: usize,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[command(flatten)]
        proposer: super::propose::ProposerArgs,
        #[arg(long)]
        json: bool,
    },
    /// Vision encoding, prefill and decoding on a synthetic model (default: the mid-size config).
    Model {
        /// Tokenizer and preprocessor folder.
        #[arg(long)]
        tokenizer: PathBuf,
        #[arg(long)]
        image: PathBuf,
        #[arg(
            long,
            default_value = "Point to the grasp that would accomplish the following task: pour me some tea"
        )]
        prompt: String,
        /// A config.json to use instead of the built-in mid-size one.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 32)]
        new_tokens: usize,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
        #[arg(long)]
        json: bool,
    },
    /// Matcher: index build and matching on a synthetic depth frame for several candidate counts.
    Match {
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 480)]
        height: usize,
        #[arg(long, value_delimiter = ',', default_value = "100,1000,10000")]
        candidates: Vec<usize>,
        /// Candidates of the two worst cases (the cloud in millimetres, the cloud 100 m away); 0 skips them.
        #[arg(long, default_value_t = 300)]
        far_candidates: usize,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
    /// Write a model folder with synthetic weights (default: the mid-size config) to time predict/demo on it.
    WriteModel {
        /// Tokenizer and preprocessor folder to copy.
        #[arg(long)]
        tokenizer: PathBuf,
        /// A config.json to use instead of the built-in mid-size one.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Preprocessing throughput (images/s) of each image, on the current thread.
    Preprocess {
        #[arg(long)]
        tokenizer: PathBuf,
        #[arg(long, required = true)]
        image: Vec<PathBuf>,
        #[arg(
            long,
            default_value = "Point to the grasp that would accomplish the following task: pour me some tea"
        )]
        prompt: String,
        #[arg(long, default_value_t = 20)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
}

impl BenchCommand {
    pub fn run(self) -> anyhow::Result<u8> {
        match self {
            BenchCommand::Robot {
                cloud_points,
                ik_solves,
                runs,
                json,
            } => super::robot::run_bench(cloud_points, ik_solves, runs, json),
            BenchCommand::Propose {
                points,
                runs,
                proposer,
                json,
            } => super::propose::run_bench_propose(&proposer, points, runs, json),
            BenchCommand::Match {
                width,
                height,
                candidates,
                far_candidates,
                runs,
                json,
            } => super::matching::run_bench_match(
                width,
                height,
                &candidates,
                far_candidates,
                runs,
                json,
            ),
            BenchCommand::Model {
                tokenizer,
                image,
                prompt,
                config,
                new_tokens,
                runs,
                dtype,
                json,
            } => bench_model(
                &tokenizer,
                &image,
                &prompt,
                config.as_deref(),
                new_tokens,
                runs,
                dtype,
                json,
            ),
            BenchCommand::WriteModel {
                tokenizer,
                config,
                out,
            } => write_model(&tokenizer, config.as_deref(), &out),
            BenchCommand::Preprocess {
                tokenizer,
                image,
                prompt,
                runs,
                json,
            } => preprocess(&tokenizer, &image, &prompt, runs, json),
        }
    }
}

/// `bench model`: each stage alone, as the README's side-by-side table puts them.
#[allow(clippy::too_many_arguments)]
fn bench_model(
    tokenizer: &Path,
    image: &Path,
    prompt: &str,
    config: Option<&Path>,
    new_tokens: usize,
    runs: usize,
    dtype: DtypeArg,
    json: bool,
) -> anyhow::Result<u8> {
    let processor = Processor::from_dir(tokenizer).map_err(InferError::from)?;
    let img = open_image(image)?;
    let cfg = match config {
        Some(p) => Config::from_file(p).map_err(InferError::from)?,
        None => Config::from_json(bench::MID_CONFIG).map_err(InferError::from)?,
    };
    let device = graspmolmo_model::default_device();
    let t = Instant::now();
    let model = bench::synthetic_model(&cfg, dtype.into(), &device)?;
    let load_s = t.elapsed().as_secs_f64();
    let r = bench::bench_model(
        &model,
        &processor,
        &img,
        prompt,
        new_tokens,
        runs.max(1),
        load_s,
    )?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        let threads = candle_core::utils::get_num_threads();
        println!("model: hidden {} x {} layers, vision {} x {} layers; input {} tokens, {} crops; {threads} threads; {} runs", cfg.hidden_size, cfg.num_hidden_layers, cfg.vision.image_emb_dim, cfg.vision.image_num_layers, r.seq_len, r.crops, runs);
        println!("| stage | median | runs |");
        println!("|---|---|---|");
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.3}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!("| synthetic weights build | {:.2} s | 1 |", r.load_s);
        for (stage, v) in [
            ("preprocess (resize, crops, tokens)", &r.preprocess_s),
            ("vision encoding", &r.vision_s),
            (
                "decoder over the prompt (prefill, image features given)",
                &r.prefill_s,
            ),
            (
                "image to first token (preprocess + vision + prefill)",
                &r.first_token_s,
            ),
        ] {
            println!("| {stage} | {:.3} s | {} |", bench::median(v), fmt(v));
        }
        println!(
            "| decode ({} tokens) | {:.2} tokens/s ({:.1} ms/token) | {} |",
            r.new_tokens,
            bench::median(&r.decode_tokens_per_s),
            1000.0 / bench::median(&r.decode_tokens_per_s),
            fmt(&r.decode_tokens_per_s)
        );
        if let Some(b) = r.peak_rss_bytes {
            println!("| peak RSS | {:.2} GiB | |", b as f64 / (1u64 << 30) as f64);
        }
    }
    Ok(0)
}

/// `bench write-model`.
fn write_model(tokenizer: &Path, config: Option<&Path>, out: &Path) -> anyhow::Result<u8> {
    let cfg = match config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => bench::MID_CONFIG.to_string(),
    };
    bench::write_synthetic_model(&cfg, tokenizer, out)?;
    eprintln!("wrote a synthetic model to {}", out.display());
    Ok(0)
}

/// `bench preprocess`.
fn preprocess(
    tokenizer: &Path,
    image: &[PathBuf],
    prompt: &str,
    runs: usize,
    json: bool,
) -> anyhow::Result<u8> {
    let processor = Processor::from_dir(tokenizer).map_err(InferError::from)?;
    let mut rows = Vec::new();
    for path in image {
        let img = open_image(path)?;
        let secs = bench::bench_preprocess(&processor, &img, prompt, runs.max(1))?;
        rows.push((
            path.display().to_string(),
            img.width,
            img.height,
            bench::median(&secs),
        ));
    }
    if json {
        let v: Vec<_> = rows
            .iter()
            .map(|(p, w, h, s)| serde_json::json!({"image": p, "width": w, "height": h, "median_s": s, "images_per_s": 1.0 / s}))
            .collect();
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!("| image | size | median | images/s |");
        println!("|---|---|---|---|");
        for (p, w, h, s) in rows {
            println!("| {p} | {w}x{h} | {:.2} ms | {:.1} |", s * 1e3, 1.0 / s);
        }
    }
    Ok(0)
}
