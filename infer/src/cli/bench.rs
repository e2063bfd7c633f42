//! `graspmolmo bench ...`: benchmarks printed as tables (or JSON). The model benchmark lives
//! here; the matcher, proposer and robot benchmarks sit beside their subcommands.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use graspmolmo_data::Processor;
use graspmolmo_infer::{bench, InferError};
use graspmolmo_model::{Config, WeightFormat};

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
        /// A second task on the same frame, answered from the first one's prefix (BOS and the
        /// image block): its time to first token beside the first task's.
        #[arg(
            long,
            default_value = "Point to the grasp that would accomplish the following task: open the bottle"
        )]
        next_prompt: String,
        /// A config.json to use instead of the built-in mid-size one.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 32)]
        new_tokens: usize,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long, value_enum, default_value = "auto")]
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
    /// The evaluation data path without a model (read the scene from its tar, decode the view,
    /// cloud, candidates, matching at the label's point) on synthetic PRISM sets it writes
    /// itself (640x480, 10 views, 20 obs per view, gzip): samples/s and peak RSS per size, each
    /// size measured in a fresh process.
    Data {
        /// Scenes of each set (one measurement per size).
        #[arg(long, value_delimiter = ',', default_value = "4,16")]
        scenes: Vec<usize>,
        #[arg(long, default_value_t = 10)]
        views: usize,
        #[arg(long, default_value_t = 20)]
        obs: usize,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 480)]
        height: usize,
        /// Where to write the sets (default: a temporary folder, removed afterwards).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Measure an existing PRISM folder in this process (what each size runs).
        #[arg(long, hide = true)]
        read: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Greedy decoding with and without n-gram speculative drafts on a model folder: tokens/s,
    /// the drafts' acceptance, and a check that both give the same tokens (exit 1 if not).
    Speculative {
        /// Model directory (a trained model, or the pointer fixture).
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        image: PathBuf,
        /// One or more prompts (repeat the flag); each is answered in turn.
        #[arg(
            long,
            default_value = "Point to the grasp that would accomplish the following task: pour me some tea"
        )]
        prompt: Vec<String>,
        /// A text file of earlier answers or descriptions, one per line, drafts are looked up in
        /// (beside the prompt and the answer so far).
        #[arg(long)]
        draft_corpus: Option<PathBuf>,
        /// Answers of each run added to the corpus for the next (as a service's earlier answers).
        #[arg(long)]
        learn: bool,
        #[arg(long, default_value_t = 8)]
        max_draft: usize,
        /// The shortest n-gram looked up (1 also drafts after single tokens).
        #[arg(long, default_value_t = 2)]
        min_ngram: usize,
        #[arg(long, default_value_t = 256)]
        max_new_tokens: usize,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long, value_enum, default_value = "auto")]
        dtype: DtypeArg,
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
        /// Storage dtype of the weights (f32, bf16 or f16; quantize the folder afterwards for
        /// q8/q4). The file is written one tensor at a time, so a 7B model fits in memory.
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
        #[arg(long)]
        out: PathBuf,
    },
    /// `graspmolmo serve`'s overhead: in-process predict on the sample scene against the same
    /// request through a server on 127.0.0.1 (median of --requests), then requests/s at
    /// saturation with --clients concurrent clients.
    Serve {
        /// Model folder or repo id (tests/fixtures/molmo-tiny-pointer works offline).
        #[arg(long)]
        model: String,
        #[arg(long, default_value_t = 50)]
        requests: usize,
        #[arg(long, default_value_t = 8)]
        clients: usize,
        #[arg(long, default_value_t = 4)]
        max_queue: usize,
        #[arg(long)]
        json: bool,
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
            BenchCommand::Serve {
                model,
                requests,
                clients,
                max_queue,
                json,
            } => super::serve::run_bench(&model, requests, clients, max_queue, json),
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
                next_prompt,
                config,
                new_tokens,
                runs,
                dtype,
                json,
            } => bench_model(
                &tokenizer,
                &image,
                &prompt,
                &next_prompt,
                config.as_deref(),
                new_tokens,
                runs,
                dtype,
                json,
            ),
            BenchCommand::WriteModel {
                tokenizer,
                config,
                dtype,
                out,
            } => write_model(&tokenizer, config.as_deref(), dtype, &out),
            BenchCommand::Speculative {
                model,
                image,
                prompt,
                draft_corpus,
                learn,
                max_draft,
                min_ngram,
                max_new_tokens,
                runs,
                dtype,
                json,
            } => bench_speculative(&SpeculativeArgs {
                model,
                image,
                prompts: prompt,
                draft_corpus,
                learn,
                max_draft,
                min_ngram,
                max_new_tokens,
                runs: runs.max(1),
                dtype,
                json,
            }),
            BenchCommand::Data {
                scenes,
                views,
                obs,
                width,
                height,
                dir,
                read,
                json,
            } => match read {
                Some(root) => measure_data(&root),
                None => {
                    let set = graspmolmo_data::datasets::synthetic::SyntheticPrism {
                        views,
                        obs_per_view: obs,
                        width,
                        height,
                        ..Default::default()
                    };
                    bench_data(&scenes, set, dir.as_deref(), json)
                }
            },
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

/// `bench model`: each stage alone, as the side-by-side table of docs/benchmarks.md puts them.
#[allow(clippy::too_many_arguments)]
fn bench_model(
    tokenizer: &Path,
    image: &Path,
    prompt: &str,
    next_prompt: &str,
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
        None => Config::from_json(graspmolmo_model::MID_CONFIG).map_err(InferError::from)?,
    };
    let device = graspmolmo_model::default_device();
    // The roofline first, before the model takes the memory (512 MiB, far above any cache).
    let bandwidth = bench::read_bandwidth(512 << 20, candle_core::utils::get_num_threads(), 5);
    let t = Instant::now();
    let model = bench::synthetic_model(&cfg, dtype, &device)?;
    let load_s = t.elapsed().as_secs_f64();
    let r = bench::bench_model(
        &model,
        &processor,
        &img,
        prompt,
        next_prompt,
        new_tokens,
        runs.max(1),
        load_s,
    )?
    .with_bandwidth(bandwidth);
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        let threads = candle_core::utils::get_num_threads();
        println!("model: hidden {} x {} layers, vision {} x {} layers; input {} tokens, {} crops; {threads} threads; {} runs; bf16 products: {:?}", cfg.hidden_size, cfg.num_hidden_layers, cfg.vision.image_emb_dim, cfg.vision.image_num_layers, r.seq_len, r.crops, runs, r.bf16_kernels);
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
            (
                "decoder over BOS and the image block (the frame's prefix)",
                &r.prefix_s,
            ),
            (
                "next task on the frame to first token (prefix reused)",
                &r.next_task_first_token_s,
            ),
        ] {
            println!("| {stage} | {:.3} s | {} |", bench::median(v), fmt(v));
        }
        println!(
            "| next task / first task, to first token | {:.1}% | |",
            100.0 * bench::median(&r.next_task_first_token_s) / bench::median(&r.first_token_s)
        );
        println!(
            "| decode ({} tokens) | {:.2} tokens/s ({:.1} ms/token) | {} |",
            r.new_tokens,
            bench::median(&r.decode_tokens_per_s),
            1000.0 / bench::median(&r.decode_tokens_per_s),
            fmt(&r.decode_tokens_per_s)
        );
        if let Some(f) = r.decode_roofline_fraction {
            let gb = |b: f64| b / 1e9;
            let tokens_per_s = bench::median(&r.decode_tokens_per_s);
            println!(
                "| decode against the memory roofline | {:.0}% ({:.2} GB/token x {:.2} tokens/s = {:.1} GB/s of {:.1} GB/s measured) | |",
                100.0 * f,
                gb(r.decode_bytes_per_token as f64),
                tokens_per_s,
                gb(r.decode_bytes_per_token as f64 * tokens_per_s),
                gb(r.bandwidth_bytes_per_s.unwrap_or(0.0)),
            );
        }
        if let Some(b) = r.peak_rss_bytes {
            println!("| peak RSS | {:.2} GiB | |", b as f64 / (1u64 << 30) as f64);
        }
    }
    Ok(0)
}

struct SpeculativeArgs {
    model: PathBuf,
    image: PathBuf,
    prompts: Vec<String>,
    draft_corpus: Option<PathBuf>,
    learn: bool,
    max_draft: usize,
    min_ngram: usize,
    max_new_tokens: usize,
    runs: usize,
    dtype: DtypeArg,
    json: bool,
}

/// `bench speculative`: each prompt answered plainly and with drafts, `runs` times each
/// (decode time only: the image is encoded and the prompt run once per answer either way).
fn bench_speculative(a: &SpeculativeArgs) -> anyhow::Result<u8> {
    use graspmolmo_model::{GenerationConfig, NgramDraft};
    let device = graspmolmo_model::default_device();
    let runner = graspmolmo_infer::MolmoRunner::from_dir(&a.model, a.dtype, &device)?;
    let img = open_image(&a.image)?;
    let (prepared, encoded) = runner.encode(&img)?;
    let tokenize =
        |text: &str| -> anyhow::Result<Vec<u32>> { Ok(runner.processor.tokenizer.encode(text)?) };
    let mut corpus: Vec<Vec<u32>> = match &a.draft_corpus {
        Some(p) => std::fs::read_to_string(p)
            .with_context(|| format!("reading the draft corpus {}", p.display()))?
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(tokenize)
            .collect::<anyhow::Result<_>>()?,
        None => Vec::new(),
    };
    let plain = GenerationConfig {
        max_new_tokens: a.max_new_tokens,
        ..Default::default()
    };
    let (mut plain_s, mut draft_s, mut tokens) = (0f64, 0f64, 0usize);
    let (mut drafted, mut accepted, mut passes, mut plain_passes) =
        (0usize, 0usize, 0usize, 0usize);
    let mut rows = Vec::new();
    for run in 0..a.runs {
        for prompt in &a.prompts {
            let ids = runner.processor.with_prompt(&prepared, prompt)?;
            let p = runner.model.generate(&ids, Some(&encoded), &plain)?;
            let cfg = GenerationConfig {
                draft: Some(NgramDraft {
                    max_draft: a.max_draft,
                    min_ngram: a.min_ngram,
                    corpus: std::sync::Arc::new(corpus.clone()),
                    ..Default::default()
                }),
                ..plain.clone()
            };
            let d = runner.model.generate(&ids, Some(&encoded), &cfg)?;
            if d.tokens != p.tokens {
                anyhow::bail!(
                    "speculative decoding changed the answer to {prompt:?} (run {run}): {:?} against {:?}",
                    d.tokens,
                    p.tokens
                );
            }
            let stats = d.draft.unwrap_or_default();
            plain_s += p.decode.as_secs_f64();
            draft_s += d.decode.as_secs_f64();
            tokens += p.tokens.len();
            drafted += stats.drafted;
            accepted += stats.accepted;
            passes += stats.passes;
            plain_passes += p.tokens.len().saturating_sub(1);
            rows.push(serde_json::json!({
                "run": run, "prompt": prompt, "tokens": p.tokens.len(),
                "plain_decode_s": p.decode.as_secs_f64(), "speculative_decode_s": d.decode.as_secs_f64(),
                "drafted": stats.drafted, "accepted": stats.accepted, "passes": stats.passes,
            }));
            if a.learn {
                corpus.push(p.tokens.clone());
            }
        }
    }
    // Tokens after the first, which the prompt's pass gives either way.
    let decoded = tokens.saturating_sub(a.runs * a.prompts.len()) as f64;
    let summary = serde_json::json!({
        "answers": rows.len(),
        "tokens": tokens,
        "plain_tokens_per_s": decoded / plain_s,
        "speculative_tokens_per_s": decoded / draft_s,
        "speedup": plain_s / draft_s,
        "drafted": drafted,
        "accepted": accepted,
        "acceptance": accepted as f64 / drafted.max(1) as f64,
        "passes": passes,
        "plain_passes": plain_passes,
        "identical_tokens": true,
        "rows": rows,
    });
    if a.json {
        println!("{summary}");
    } else {
        let threads = candle_core::utils::get_num_threads();
        println!("model {}; {} answers, {tokens} tokens; {threads} threads; tokens identical with and without drafts", a.model.display(), rows.len());
        println!("| | plain greedy | speculative (n-gram drafts) |");
        println!("|---|---|---|");
        println!(
            "| decode tokens/s | {:.1} | {:.1} ({:.2}x) |",
            decoded / plain_s,
            decoded / draft_s,
            plain_s / draft_s
        );
        println!("| forward passes after the prompt | {plain_passes} | {passes} |");
        println!(
            "| drafted / accepted | | {drafted} / {accepted} ({:.0}%) |",
            100.0 * accepted as f64 / drafted.max(1) as f64
        );
    }
    Ok(0)
}

/// `bench write-model`.
fn write_model(
    tokenizer: &Path,
    config: Option<&Path>,
    dtype: DtypeArg,
    out: &Path,
) -> anyhow::Result<u8> {
    let format = WeightFormat::from(dtype);
    if let Some(q) = format.quantization {
        return Err(InferError::Argument {
            what: "dtype",
            why: format!("write the weights as f32 or bf16, then `graspmolmo quantize --to {q}`"),
        }
        .into());
    }
    let cfg = match config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => graspmolmo_model::MID_CONFIG.to_string(),
    };
    bench::write_synthetic_model(&cfg, tokenizer, out, format.dtype)?;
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

/// What one size's measurement prints (one JSON line).
#[derive(serde::Serialize, serde::Deserialize)]
struct DataBench {
    scenes: usize,
    samples: usize,
    seconds: f64,
    samples_per_s: f64,
    peak_rss_bytes: Option<u64>,
    correct: usize,
}

/// `bench data --read DIR`: the oracle evaluation of a PRISM folder, timed, in this process.
fn measure_data(root: &Path) -> anyhow::Result<u8> {
    use graspmolmo_data::datasets::prism::{Prism, Split};
    use graspmolmo_infer::eval::{run_prism, Chooser, RunOptions};
    let out = tempfile_dir()?;
    let t = Instant::now();
    let data = Prism::open(root).map_err(InferError::from)?;
    let opts = RunOptions {
        out: out.clone(),
        resume: false,
        limit: None,
    };
    let s = run_prism(
        &data,
        Split::Test,
        &Chooser::Oracle,
        &opts,
        &mut |_, _, _| {},
    )?;
    let seconds = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&out);
    let r = DataBench {
        scenes: data.index.len(),
        samples: s.samples,
        seconds,
        samples_per_s: s.samples as f64 / seconds,
        peak_rss_bytes: graspmolmo_model::peak_rss_bytes(),
        correct: s.correct,
    };
    println!("{}", serde_json::to_string(&r)?);
    Ok(0)
}

/// A fresh folder under the system's temporary folder.
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let p = std::env::temp_dir().join(format!(
        "graspmolmo-bench-{}-{}",
        std::process::id(),
        Instant::now().elapsed().as_nanos()
    ));
    std::fs::create_dir_all(&p).with_context(|| format!("cannot create {}", p.display()))?;
    Ok(p)
}

/// `bench data`: writes each set, then measures it in a child process (peak RSS of the read
/// path alone, so it can be compared across sizes).
fn bench_data(
    sizes: &[usize],
    set: graspmolmo_data::datasets::synthetic::SyntheticPrism,
    dir: Option<&Path>,
    json: bool,
) -> anyhow::Result<u8> {
    let root = match dir {
        Some(d) => d.to_path_buf(),
        None => tempfile_dir()?,
    };
    let exe = std::env::current_exe().context("cannot find this binary to measure in a child")?;
    let mut results = Vec::new();
    for &n in sizes {
        let path = root.join(format!("prism-{n}"));
        if !path.join("test.csv").is_file() {
            let t = Instant::now();
            let rows = graspmolmo_data::datasets::synthetic::SyntheticPrism { scenes: n, ..set }
                .write(&path)
                .map_err(InferError::from)?;
            eprintln!(
                "wrote {n} scenes ({rows} samples) to {} in {:.1} s",
                path.display(),
                t.elapsed().as_secs_f64()
            );
        }
        let out = std::process::Command::new(&exe)
            .args(["bench", "data", "--read"])
            .arg(&path)
            .output()
            .context("cannot run the measurement")?;
        if !out.status.success() {
            anyhow::bail!(
                "measuring {}: {}",
                path.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let mut r: DataBench = serde_json::from_slice(&out.stdout)?;
        r.scenes = n;
        results.push(r);
    }
    if dir.is_none() {
        let _ = std::fs::remove_dir_all(&root);
    }
    if json {
        println!("{}", serde_json::to_string(&results)?);
    } else {
        println!(
            "PRISM data path (scene from tar, view decode, cloud, candidates, matching, results line; no model), one process per size"
        );
        println!("| scenes | samples | time | samples/s | peak RSS |");
        println!("|---|---|---|---|---|");
        for r in &results {
            println!(
                "| {} | {} | {:.2} s | {:.0} | {} |",
                r.scenes,
                r.samples,
                r.seconds,
                r.samples_per_s,
                r.peak_rss_bytes.map_or("-".into(), |b| format!(
                    "{:.0} MiB",
                    b as f64 / (1u64 << 20) as f64
                ))
            );
        }
    }
    Ok(0)
}
