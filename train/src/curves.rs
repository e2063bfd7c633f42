//! Training curves: a run's `metrics.jsonl` (one [`crate::run::MetricsLine`] per step) read back
//! and drawn as a PNG (`graspmolmo-train plot RUN`): the loss against steps (each step's, and
//! its running mean), and the accuracy (the step's next-token accuracy on its loss tokens, and the
//! held-out evaluation's point accuracy at each eval, and the held-out PRISM top-1 of the
//! checkpoints evaluated into `RUN/evals/step-NNNNNN/` by `graspmolmo eval prism --out`, beside
//! its random baseline). Drawn with `graspmolmo_data::chart`.

use std::path::{Path, PathBuf};

use graspmolmo_data::chart::{self, Panel, Series};
use graspmolmo_data::RgbImage;
use serde::{Deserialize, Serialize};

use crate::{Result, TrainError};

/// The fields of a metrics line that the curves show (JSON writes a non-finite number as `null`:
/// read back as NaN, and left out of the curves).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct StepMetrics {
    pub step: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub ce_loss: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub total_loss: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub accuracy: f64,
    #[serde(default)]
    pub eval_point_accuracy: Option<f64>,
}

fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// What was drawn, for the command's output.
#[derive(Debug, Clone, Serialize)]
pub struct CurvesSummary {
    pub metrics: PathBuf,
    pub png: PathBuf,
    pub steps: usize,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    /// (step, held-out point accuracy) of every eval.
    pub evals: Vec<(u64, f64)>,
    /// The PRISM evaluations of the run's checkpoints (`RUN/evals/step-NNNNNN/summary.json`).
    pub prism_evals: Vec<PrismEval>,
}

/// One `graspmolmo eval prism` of a checkpoint: its top-1 and the random baseline's expectation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrismEval {
    pub step: u64,
    pub samples: u64,
    pub top1: f64,
    pub random_expected: f64,
}

/// The folder a run's checkpoint evaluations go in: `RUN/evals/step-NNNNNN` holds the output of
/// `graspmolmo eval prism --model RUN/checkpoints/step-NNNNNN --out RUN/evals/step-NNNNNN`.
pub const EVALS_DIR: &str = "evals";

/// The evaluations in `run/evals/step-*/summary.json`, by step; none when the folder is absent.
/// A summary that does not parse is an error naming it.
pub fn read_prism_evals(run: &Path) -> Result<Vec<PrismEval>> {
    let dir = run.join(EVALS_DIR);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(step) = crate::checkpoint::parse_step_dir_name(&name) else {
            continue;
        };
        let path = e.path().join("summary.json");
        if !path.is_file() {
            continue;
        }
        let bad = |reason: String| TrainError::Data {
            source_name: path.display().to_string(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        #[derive(Deserialize)]
        struct Summary {
            samples: u64,
            top1: f64,
            random_expected: f64,
        }
        let s: Summary =
            serde_json::from_str(&text).map_err(|e| bad(format!("not an eval summary: {e}")))?;
        out.push(PrismEval {
            step,
            samples: s.samples,
            top1: s.top1,
            random_expected: s.random_expected,
        });
    }
    out.sort_by_key(|e| e.step);
    Ok(out)
}

/// `metrics.jsonl` of a run folder, or the file itself.
pub fn metrics_path(run: &Path) -> PathBuf {
    if run.is_dir() {
        run.join("metrics.jsonl")
    } else {
        run.to_path_buf()
    }
}

/// Reads a metrics file in step order (a step logged twice keeps its last line). A last line cut
/// short (a run killed while writing it) is left out; any other line that does not parse is an
/// error naming the file and the line.
pub fn read_metrics(path: &Path) -> Result<Vec<StepMetrics>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::Data {
        source_name: path.display().to_string(),
        reason: format!("cannot read the metrics: {e}"),
    })?;
    let lines: Vec<&str> = text.lines().collect();
    let complete = text.ends_with('\n');
    let mut by_step = std::collections::BTreeMap::new();
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<StepMetrics>(l) {
            Ok(m) => {
                by_step.insert(m.step, m);
            }
            Err(_) if i + 1 == lines.len() && !complete => {
                tracing::warn!("{}: last line cut short; left out", path.display());
            }
            Err(e) => {
                return Err(TrainError::Data {
                    source_name: path.display().to_string(),
                    reason: format!("line {}: not a metrics line: {e}", i + 1),
                })
            }
        }
    }
    Ok(by_step.into_values().collect())
}

/// The running mean of `v` over the last `window` values.
fn running_mean(v: &[[f64; 2]], window: usize) -> Vec<[f64; 2]> {
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(v.len());
    for (i, p) in v.iter().enumerate() {
        sum += p[1];
        if i >= window {
            sum -= v[i - window][1];
        }
        out.push([p[0], sum / (i + 1).min(window) as f64]);
    }
    out
}

/// The two panels (loss; accuracy) of `metrics` and `prism` (checkpoint evaluations), titled
/// `title`.
pub fn curves_chart(title: &str, metrics: &[StepMetrics], prism: &[PrismEval]) -> RgbImage {
    let loss: Vec<[f64; 2]> = metrics
        .iter()
        .filter(|m| m.ce_loss.is_finite())
        .map(|m| [m.step as f64, m.ce_loss])
        .collect();
    let window = (loss.len() / 25).clamp(1, 200);
    let acc: Vec<[f64; 2]> = metrics
        .iter()
        .filter(|m| m.accuracy.is_finite())
        .map(|m| [m.step as f64, m.accuracy])
        .collect();
    let evals: Vec<[f64; 2]> = metrics
        .iter()
        .filter_map(|m| m.eval_point_accuracy.map(|a| [m.step as f64, a]))
        .collect();
    let series = |label: String, points, color, width, marks| Series {
        label,
        points,
        color,
        width,
        marks,
    };
    let mean_label = format!("mean of {window} steps");
    let panels = [
        Panel {
            title: "cross-entropy loss per target token".into(),
            series: vec![
                series(
                    "per step".into(),
                    loss.clone(),
                    chart::LIGHT_BLUE,
                    1.0,
                    false,
                ),
                series(
                    mean_label.clone(),
                    running_mean(&loss, window),
                    chart::BLUE,
                    2.0,
                    false,
                ),
            ],
            y_range: None,
            percent: false,
        },
        Panel {
            title: "accuracy".into(),
            // The eval's series only when the run evaluated (no empty legend entry).
            series: std::iter::once(series(
                format!("next-token, {mean_label}"),
                running_mean(&acc, window),
                chart::ORANGE,
                2.0,
                false,
            ))
            .chain((!evals.is_empty()).then(|| {
                series(
                    "held-out eval (points)".into(),
                    evals,
                    chart::GREEN,
                    2.0,
                    true,
                )
            }))
            .chain((!prism.is_empty()).then(|| {
                series(
                    "PRISM top-1".into(),
                    prism.iter().map(|e| [e.step as f64, e.top1]).collect(),
                    chart::PURPLE,
                    2.0,
                    true,
                )
            }))
            .chain((!prism.is_empty()).then(|| {
                series(
                    "random".into(),
                    prism
                        .iter()
                        .map(|e| [e.step as f64, e.random_expected])
                        .collect(),
                    chart::GREY,
                    1.0,
                    false,
                )
            }))
            .collect(),
            y_range: Some([0.0, 1.0]),
            percent: true,
        },
    ];
    chart::line_chart(title, "step", &panels)
}

/// Draws the curves of `run` (a run folder or its metrics file) into `out` (default
/// `curves.png` beside the metrics), written atomically.
pub fn write_curves(run: &Path, out: Option<&Path>) -> Result<CurvesSummary> {
    let metrics_file = metrics_path(run);
    let metrics = read_metrics(&metrics_file)?;
    let png_path = match out {
        Some(p) => p.to_path_buf(),
        None => metrics_file
            .parent()
            .unwrap_or(Path::new("."))
            .join("curves.png"),
    };
    let name = metrics_file
        .parent()
        .and_then(|p| p.file_name())
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let title = format!("training run {name}: {} steps", metrics.len());
    let prism = match metrics_file.parent() {
        Some(run) => read_prism_evals(run)?,
        None => Vec::new(),
    };
    let png = curves_chart(&title, &metrics, &prism).encode_png()?;
    graspmolmo_weights::fsutil::write_atomic(&png_path, &png)?;
    Ok(CurvesSummary {
        metrics: metrics_file,
        png: png_path,
        steps: metrics.len(),
        first_loss: metrics.first().map(|m| m.ce_loss),
        last_loss: metrics.last().map(|m| m.ce_loss),
        evals: metrics
            .iter()
            .filter_map(|m| m.eval_point_accuracy.map(|a| (m.step, a)))
            .collect(),
        prism_evals: prism,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(step: u64, loss: f64, eval: Option<f64>) -> String {
        let mut v = serde_json::json!({
            "step": step, "ce_loss": loss, "z_loss": 0.0, "total_loss": loss,
            "n_loss_tokens": 4.0, "accuracy": 0.5, "per_source_ce": {}, "lrs": {},
            "source_names": ["a"], "tokens": 10, "tokens_per_s": 1.0, "step_s": 1.0,
            "skipped_examples": 0,
        });
        if let Some(e) = eval {
            v["eval_point_accuracy"] = e.into();
        }
        v.to_string()
    }

    #[test]
    fn metrics_read_in_step_order_a_cut_last_line_is_left_out_a_bad_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let text = format!(
            "{}\n{}\n{}\n{}",
            line(2, 3.0, None),
            line(1, 4.0, None),
            line(2, 2.5, Some(0.25)),
            &line(3, 1.0, None)[..20]
        );
        std::fs::write(&p, text).unwrap();
        let m = read_metrics(&p).unwrap();
        assert_eq!(m.iter().map(|m| m.step).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(m[1].ce_loss, 2.5);
        assert_eq!(m[1].eval_point_accuracy, Some(0.25));

        std::fs::write(
            &p,
            format!("{}\nnot json\n{}\n", line(1, 4.0, None), line(2, 3.0, None)),
        )
        .unwrap();
        let e = read_metrics(&p).unwrap_err().to_string();
        assert!(e.contains("metrics.jsonl") && e.contains("line 2"), "{e}");
        let e = read_metrics(&dir.path().join("none.jsonl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.jsonl"), "{e}");
    }

    #[test]
    fn the_running_mean_averages_the_last_window_values() {
        let v = [[0.0, 4.0], [1.0, 2.0], [2.0, 0.0], [3.0, 6.0]];
        let m: Vec<f64> = running_mean(&v, 2).iter().map(|p| p[1]).collect();
        assert_eq!(m, [4.0, 3.0, 1.0, 3.0]);
    }

    #[test]
    fn write_curves_writes_a_png_beside_the_metrics() {
        let dir = tempfile::tempdir().unwrap();
        let lines: Vec<String> = (1..=40)
            .map(|s| line(s, 10.0 / s as f64, (s % 10 == 0).then_some(s as f64 / 40.0)))
            .collect();
        std::fs::write(dir.path().join("metrics.jsonl"), lines.join("\n") + "\n").unwrap();
        let s = write_curves(dir.path(), None).unwrap();
        assert_eq!(s.steps, 40);
        assert_eq!(s.evals, vec![(10, 0.25), (20, 0.5), (30, 0.75), (40, 1.0)]);
        let img = RgbImage::open(dir.path().join("curves.png")).unwrap();
        assert_eq!(img.width, 760);
        let green = img.data.chunks(3).filter(|p| *p == chart::GREEN).count();
        assert!(
            green > 13 * 7 + 4 * 20,
            "the eval points and their line: {green}"
        );
        let purple = |img: &RgbImage| img.data.chunks(3).filter(|p| *p == chart::PURPLE).count();
        assert_eq!(purple(&img), 0);
        assert!(s.prism_evals.is_empty());

        // Checkpoint evaluations in evals/step-*/summary.json join the accuracy panel.
        for (step, top1) in [(20u64, 0.3), (40, 0.6)] {
            let d = dir.path().join(format!("evals/step-{step:06}"));
            std::fs::create_dir_all(&d).unwrap();
            let summary = serde_json::json!({
                "benchmark": "prism", "samples": 100, "correct": (top1 * 100.0) as u64,
                "top1": top1, "random_expected": 0.2, "groups": {},
            });
            std::fs::write(d.join("summary.json"), summary.to_string()).unwrap();
        }
        std::fs::create_dir_all(dir.path().join("evals/notes")).unwrap();
        let s = write_curves(dir.path(), None).unwrap();
        assert_eq!(
            s.prism_evals
                .iter()
                .map(|e| (e.step, e.top1))
                .collect::<Vec<_>>(),
            [(20, 0.3), (40, 0.6)]
        );
        let img = RgbImage::open(dir.path().join("curves.png")).unwrap();
        assert!(purple(&img) > 2 * 20, "the PRISM evals: {}", purple(&img));
        std::fs::write(dir.path().join("evals/step-000040/summary.json"), "{").unwrap();
        let e = write_curves(dir.path(), None).unwrap_err().to_string();
        assert!(
            e.contains("step-000040") && e.contains("summary.json"),
            "{e}"
        );
    }
}
