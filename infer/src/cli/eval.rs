//! `graspmolmo eval prism|taskgrasp-image`: the paper's benchmarks as one command each, with a
//! model or the random baseline; results appended per sample, resumable, a summary table, JSON and
//! a chart.

use std::path::{Path, PathBuf};

use graspmolmo_data::datasets::prism::{Prism, Split};
use graspmolmo_data::datasets::taskgrasp::TaskGraspImage;
use graspmolmo_infer::eval::{self, Chooser, RunOptions, Summary};
use graspmolmo_infer::{GraspPredictor, InferError, PredictOptions};
use graspmolmo_model::GenerationConfig;

use super::{bad_arg, DtypeArg};

#[derive(clap::Subcommand)]
pub enum EvalCommand {
    /// PRISM-Test (§4.1): per CSV row the view's RGB, its cloud (0 < z < 1.1 m), the view's obs
    /// grasps as candidates; correct iff the chosen grasp is the row's obs.
    Prism {
        /// The allenai/PRISM repository root (train.csv, test.csv, PRISM-train/, PRISM-test/).
        #[arg(long)]
        data: PathBuf,
        /// Which CSV: test (the benchmark) or train.
        #[arg(long, default_value = "test")]
        split: String,
        #[command(flatten)]
        common: EvalArgs,
    },
    /// TaskGrasp-Image (§4.2): per (object, view, task) of the held-out tasks the colour image,
    /// the corrected depth's cloud and every registered grasp; correct iff the chosen grasp is a
    /// positive. Reports the micro top-1 and the mean over task verbs.
    TaskgraspImage {
        /// The TaskGrasp-Image folder (scans/, task1_results.txt, task2_results.txt, splits_final/).
        #[arg(long)]
        data: PathBuf,
        /// Split mode: t (held-out tasks, the paper's), o or i.
        #[arg(long, default_value = "t")]
        split: String,
        #[arg(long, default_value_t = 0)]
        fold: u32,
        #[command(flatten)]
        common: EvalArgs,
    },
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Hugging Face repo id or model folder to evaluate.
    #[arg(
        long,
        conflicts_with = "baseline",
        required_unless_present = "baseline"
    )]
    model: Option<String>,
    #[arg(long)]
    revision: Option<String>,
    /// Prompt template: graspmolmo or molmo-point (the paper's Molmo baseline).
    #[arg(long, default_value = "graspmolmo")]
    template: String,
    #[arg(long, value_enum, default_value = "auto")]
    dtype: DtypeArg,
    #[arg(long, default_value_t = 256)]
    max_new_tokens: usize,
    /// Evaluate a baseline instead of a model: random (a uniformly drawn candidate) or oracle
    /// (pointing at the label's own grasp point: what perfect pointing reaches).
    #[arg(long)]
    baseline: Option<String>,
    /// Seed of the random baseline.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Only the first N samples.
    #[arg(long)]
    limit: Option<usize>,
    /// Folder for results.jsonl, summary.json and chart.png (default: graspmolmo-eval/<benchmark>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in --out: samples already in results.jsonl are skipped.
    #[arg(long)]
    resume: bool,
    /// Print summary.json to stdout instead of the table.
    #[arg(long)]
    json: bool,
}

impl EvalCommand {
    pub fn run(self) -> anyhow::Result<u8> {
        let (benchmark, common) = match &self {
            EvalCommand::Prism { common, .. } => ("prism", common),
            EvalCommand::TaskgraspImage { common, .. } => ("taskgrasp-image", common),
        };
        let out = common
            .out
            .clone()
            .unwrap_or_else(|| Path::new("graspmolmo-eval").join(benchmark));
        if common.resume && !out.join("results.jsonl").is_file() {
            eprintln!(
                "note: nothing to resume in {} (no results.jsonl); starting a new run",
                out.display()
            );
        }
        let predictor = match &common.model {
            Some(m) => Some(load_model(m, common)?),
            None => None,
        };
        let chooser = match (&predictor, common.baseline.as_deref()) {
            (Some(p), _) => Chooser::Model {
                predictor: p,
                name: common.model.clone().unwrap_or_default(),
            },
            (None, Some("random")) => Chooser::Random { seed: common.seed },
            (None, Some("oracle")) => Chooser::Oracle,
            (None, other) => {
                return Err(bad_arg(
                    "baseline",
                    format!("{other:?} is not a baseline (random, oracle)"),
                ))
            }
        };
        let opts = RunOptions {
            out: out.clone(),
            resume: common.resume,
            limit: common.limit,
        };
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} {bar:30} {pos}/{len} {msg} ({elapsed} elapsed, ETA {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_prefix(benchmark.to_string());
        let mut progress = |done: usize, total: usize, correct: usize| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            bar.set_message(format!(
                "top-1 {:.1}%",
                100.0 * correct as f64 / done.max(1) as f64
            ));
        };
        let summary = match &self {
            EvalCommand::Prism { data, split, .. } => {
                let split = Split::parse(split)
                    .ok_or_else(|| bad_arg("split", format!("{split:?} is not test or train")))?;
                let data = Prism::open(data).map_err(InferError::from)?;
                eval::run_prism(&data, split, &chooser, &opts, &mut progress)?
            }
            EvalCommand::TaskgraspImage {
                data, split, fold, ..
            } => {
                let data = TaskGraspImage::open(data).map_err(InferError::from)?;
                eval::run_taskgrasp(&data, split, *fold, &chooser, &opts, &mut progress)?
            }
        };
        bar.finish_and_clear();
        write_chart(&out, &summary)?;
        if common.json {
            println!("{}", serde_json::to_string(&summary)?);
        } else {
            print_table(&summary);
            eprintln!(
                "wrote {}, {} and {}",
                out.join("results.jsonl").display(),
                out.join("summary.json").display(),
                out.join("chart.png").display()
            );
        }
        Ok(0)
    }
}

fn load_model(model: &str, a: &EvalArgs) -> anyhow::Result<GraspPredictor> {
    use graspmolmo_data::PromptTemplate;
    use graspmolmo_weights::hub::ModelSource;
    let template = PromptTemplate::parse(&a.template).ok_or_else(|| {
        bad_arg(
            "template",
            format!("{:?} is not graspmolmo or molmo-point", a.template),
        )
    })?;
    let options = PredictOptions {
        template,
        generation: GenerationConfig {
            max_new_tokens: a.max_new_tokens,
            ..Default::default()
        },
        ..Default::default()
    };
    Ok(GraspPredictor::load(
        &ModelSource::parse(model, a.revision.as_deref()),
        a.dtype,
        &graspmolmo_model::default_device(),
        options,
    )?)
}

fn write_chart(out: &Path, s: &Summary) -> anyhow::Result<()> {
    let groups: Vec<(String, f64, f64)> = s
        .groups
        .iter()
        .map(|(k, t)| (k.clone(), t.top1, t.random_expected))
        .chain(std::iter::once((
            "all".to_string(),
            s.top1,
            s.random_expected,
        )))
        .collect();
    let title = format!("{} {} top-1 by {}", s.benchmark, s.split, s.group_by);
    let png = graspmolmo_data::chart::accuracy_chart(&title, &groups)
        .encode_png()
        .map_err(InferError::from)?;
    graspmolmo_weights::fsutil::write_atomic(&out.join("chart.png"), &png)
        .map_err(InferError::from)?;
    Ok(())
}

fn print_table(s: &Summary) {
    let pct = |v: f64| format!("{:.1}%", 100.0 * v);
    println!(
        "{} ({}), {}: {} samples, {} correct",
        s.benchmark, s.split, s.chooser, s.samples, s.correct
    );
    println!(
        "| {} | samples | correct | top-1 | random (expected) |",
        s.group_by
    );
    println!("|---|---|---|---|---|");
    for (k, t) in &s.groups {
        println!(
            "| {k} | {} | {} | {} | {} |",
            t.samples,
            t.correct,
            pct(t.top1),
            pct(t.random_expected)
        );
    }
    println!(
        "| all | {} | {} | {} | {} |",
        s.samples,
        s.correct,
        pct(s.top1),
        pct(s.random_expected)
    );
    if let (Some(m), Some(r)) = (s.top1_task_mean, s.random_expected_task_mean) {
        println!("mean over task verbs: top-1 {}, random {}", pct(m), pct(r));
    }
    if !s.failures.is_empty() {
        let f: Vec<String> = s.failures.iter().map(|(k, n)| format!("{k} {n}")).collect();
        println!("failures (counted incorrect): {}", f.join(", "));
        for f in s.failed_samples.iter().take(10) {
            println!("  {}: {}", f.sample, f.error);
        }
    }
}
