//! `GraspPredictor`: GraspMolmo's `pred_grasp` as a library. Load once; then for an RGB frame,
//! its camera-frame cloud and intrinsics, one or several tasks and candidate grasps, generate the
//! answer, parse the grasp description and point, and match the point to a candidate. Several
//! tasks about one frame share one vision encoding.

use candle_core::{DType, Device};
use graspmolmo_data::points::grasp_description;
use graspmolmo_data::{
    parse_point, CameraFromGrasp, Intrinsics, PointCloud, PointParse, PromptTemplate, RgbImage,
};
use graspmolmo_model::GenerationConfig;
use graspmolmo_weights::hub::{resolve, ModelSource};

use crate::matcher::{
    check_candidates, match_indexed, CandidateMatch, CloudIndex, MatchOptions, MatchWarning,
};
use crate::{InferError, MolmoRunner, PointOut, Result};

/// Longest task accepted, in characters; longer tasks are rejected (not truncated), because a
/// silently shortened instruction could ask for a different grasp.
pub const MAX_TASK_CHARS: usize = 2000;

/// Settings of a predictor; the defaults are GraspMolmo's.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictOptions {
    pub template: PromptTemplate,
    pub generation: GenerationConfig,
    pub matching: MatchOptions,
}

impl Default for PredictOptions {
    fn default() -> Self {
        Self {
            template: PromptTemplate::GraspMolmo,
            generation: GenerationConfig::default(),
            matching: MatchOptions::default(),
        }
    }
}

/// What the matcher made of the answer.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Outcome {
    /// A candidate was chosen: its index, its camera-frame pose (4x4 row-major), the ranking,
    /// and the matcher's warnings about implausible inputs (empty when the inputs look right).
    Chosen {
        index: usize,
        pose: [[f64; 4]; 4],
        ranking: Vec<CandidateMatch>,
        warnings: Vec<MatchWarning>,
    },
    /// The answer holds no usable point (`reason` says why); nothing was chosen.
    NoPoint { raw_text: String, reason: String },
}

/// One task's prediction.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Prediction {
    pub task: String,
    pub prompt: String,
    pub text: String,
    pub token_ids: Vec<u32>,
    /// The grasp description of a GraspMolmo answer, when it has one.
    pub description: Option<String>,
    /// The predicted point (0-100 and pixels of the RGB image).
    pub point: Option<PointOut>,
    pub outcome: Outcome,
}

impl Prediction {
    pub fn chosen(&self) -> Option<usize> {
        match &self.outcome {
            Outcome::Chosen { index, .. } => Some(*index),
            Outcome::NoPoint { .. } => None,
        }
    }
}

/// A loaded GraspMolmo model with its processor and the prediction settings.
#[derive(Debug)]
pub struct GraspPredictor {
    pub runner: MolmoRunner,
    pub options: PredictOptions,
}

/// One frame: colour, its camera-frame cloud and the intrinsics of both.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    pub rgb: &'a RgbImage,
    pub cloud: &'a PointCloud,
    pub intrinsics: &'a Intrinsics,
}

fn check_task(task: &str) -> Result<()> {
    if task.trim().is_empty() {
        return Err(InferError::Argument {
            what: "task",
            why: "the task is empty".into(),
        });
    }
    let n = task.chars().count();
    if n > MAX_TASK_CHARS {
        return Err(InferError::Argument {
            what: "task",
            why: format!("the task has {n} characters; at most {MAX_TASK_CHARS} are accepted"),
        });
    }
    Ok(())
}

impl GraspPredictor {
    /// Resolves the model (hub id or folder) and loads it.
    pub fn load(
        source: &ModelSource,
        dtype: DType,
        device: &Device,
        options: PredictOptions,
    ) -> Result<Self> {
        let dir = resolve(source)?;
        Ok(Self {
            runner: MolmoRunner::from_dir(&dir, dtype, device)?,
            options,
        })
    }

    /// One task about one frame.
    pub fn predict(
        &self,
        frame: FrameRef<'_>,
        task: &str,
        candidates: &[CameraFromGrasp],
    ) -> Result<Prediction> {
        Ok(self.predict_many(frame, &[task], &[candidates])?.remove(0))
    }

    /// Several tasks about one frame, with one vision encoding. `candidates` holds one set shared
    /// by every task, or one set per task (for example one per arm).
    pub fn predict_many(
        &self,
        frame: FrameRef<'_>,
        tasks: &[&str],
        candidates: &[&[CameraFromGrasp]],
    ) -> Result<Vec<Prediction>> {
        if tasks.is_empty() {
            return Err(InferError::Argument {
                what: "task",
                why: "no task given".into(),
            });
        }
        if candidates.len() != 1 && candidates.len() != tasks.len() {
            return Err(InferError::Argument {
                what: "candidates",
                why: format!(
                    "{} candidate sets for {} tasks: give one set, or one per task",
                    candidates.len(),
                    tasks.len()
                ),
            });
        }
        for t in tasks {
            check_task(t)?;
        }
        for set in candidates {
            check_candidates(set)?;
        }
        // Everything that can fail on the inputs fails before the model runs.
        let index = CloudIndex::build(frame.cloud)?;
        let (prepared, encoded) = self.runner.encode(frame.rgb)?;
        let prompts: Vec<String> = tasks
            .iter()
            .map(|t| self.options.template.render(t))
            .collect();
        let prompt_refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
        let outputs = self.runner.generate_many(
            &prepared,
            &encoded,
            &prompt_refs,
            &self.options.generation,
        )?;
        let (w, h) = (frame.rgb.width, frame.rgb.height);
        tasks
            .iter()
            .zip(prompts)
            .zip(outputs)
            .enumerate()
            .map(|(i, ((task, prompt), out))| {
                let set = candidates[if candidates.len() == 1 { 0 } else { i }];
                let parsed = parse_point(&out.text);
                let (point, outcome) = match &parsed {
                    PointParse::Found { point, .. } => {
                        let (u, v) = point.to_pixels(w, h);
                        let m = match_indexed(
                            &index,
                            frame.intrinsics,
                            set,
                            [u, v],
                            &self.options.matching,
                        )?;
                        let pose = set[m.chosen].m;
                        (
                            Some(PointOut {
                                x: point.x,
                                y: point.y,
                                pixel: Some([u, v]),
                            }),
                            Outcome::Chosen {
                                index: m.chosen,
                                pose,
                                ranking: m.ranking,
                                warnings: m.warnings,
                            },
                        )
                    }
                    other => (
                        None,
                        Outcome::NoPoint {
                            raw_text: out.text.clone(),
                            reason: no_point_reason(other),
                        },
                    ),
                };
                Ok(Prediction {
                    task: task.to_string(),
                    prompt,
                    description: grasp_description(&out.text),
                    text: out.text,
                    token_ids: out.token_ids,
                    point,
                    outcome,
                })
            })
            .collect()
    }
}

fn no_point_reason(p: &PointParse) -> String {
    match p {
        PointParse::NoPoint => "no <point> or <points> element in the answer".into(),
        PointParse::Malformed { reason } => format!("the point element is malformed: {reason}"),
        PointParse::MissingCoordinate { attribute } => {
            format!("the point element has no {attribute} attribute")
        }
        PointParse::BadNumber { attribute, value } => {
            format!("{attribute} = {value:?} is not a number")
        }
        PointParse::Found { .. } => String::new(),
    }
}
