//! `GraspPredictor`: GraspMolmo's `pred_grasp` as a library. Load once; then for an RGB frame,
//! its camera-frame cloud and intrinsics, one or several tasks and candidate grasps, generate the
//! answer, parse the grasp description and point, and match the point to a candidate. Several
//! tasks about one frame share one vision encoding and one decoder run over BOS and the image
//! block (a prefix); a frame asked about again finds both in the prefix cache (`prefix_cache`).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::Device;
use graspmolmo_core::points::grasp_description;
use graspmolmo_core::{
    parse_point, CameraFromGrasp, Intrinsics, PointCloud, PointParse, PromptTemplate, RgbImage,
    WorldFromCamera,
};
use graspmolmo_model::{GenerationConfig, WeightFormat};
use graspmolmo_weights::hub::{resolve, ModelSource};

use crate::matcher::{
    check_candidates, match_indexed, CandidateMatch, CloudIndex, MatchOptions, MatchWarning,
};
use crate::prefix_cache::{FramePrefix, PrefixCache};
use crate::proposer::{ContactGraspNetProposer, ProposalRun, ProposeOptions, ProposerScene};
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

impl PredictOptions {
    /// The defaults with a request's (or a command line's) choices: the template, at most
    /// `max_new_tokens` new tokens (default 256) and the matcher's `max_fallback_distance`.
    pub fn with(
        template: PromptTemplate,
        max_new_tokens: Option<usize>,
        max_fallback_distance: Option<f64>,
    ) -> Self {
        let mut options = Self {
            template,
            ..Self::default()
        };
        if let Some(n) = max_new_tokens {
            options.generation.max_new_tokens = n;
        }
        options.matching.max_fallback_distance = max_fallback_distance;
        options
    }
}

/// Where a prediction's candidate grasps come from.
#[derive(Debug, Clone)]
pub enum CandidateSource {
    /// Camera-frame sets: one for every task, or one per task.
    Given(Vec<Vec<CameraFromGrasp>>),
    /// Contact-GraspNet on the frame's cloud, with these options (`pose`: world-from-camera,
    /// estimated from the cloud when absent).
    Propose {
        options: ProposeOptions,
        pose: Option<WorldFromCamera>,
    },
}

/// The candidate sets of `source` on a frame's `cloud`: the given sets, or the one set
/// `proposer` proposes with `source`'s options, with its run (for drawing and timing). An empty
/// proposal is refused (nothing to choose from), the error ending with `empty_hint`, what the
/// caller's user can change (a flag, a request field).
pub fn candidate_sets(
    source: &CandidateSource,
    proposer: Option<&mut ContactGraspNetProposer>,
    cloud: &PointCloud,
    empty_hint: &str,
) -> Result<(Vec<Vec<CameraFromGrasp>>, Option<ProposalRun>)> {
    let (options, pose) = match source {
        CandidateSource::Given(sets) => return Ok((sets.clone(), None)),
        CandidateSource::Propose { options, pose } => (options, pose),
    };
    let proposer = proposer.ok_or_else(|| InferError::Argument {
        what: "propose",
        why: "no proposer is loaded: give candidates instead".into(),
    })?;
    proposer.options = options.clone();
    let run = proposer.run(&ProposerScene {
        cloud,
        world_from_camera: pose.as_ref(),
        mask: None,
    })?;
    if run.proposals.is_empty() {
        return Err(InferError::Argument {
            what: "candidates",
            why: format!(
                "Contact-GraspNet proposed no grasp above confidence {} ({empty_hint})",
                options.threshold
            ),
        });
    }
    let set = run.proposals.iter().map(|p| p.pose).collect();
    Ok((vec![set], Some(run)))
}

/// What the matcher made of the answer.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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

/// Where a prediction's time went, in milliseconds. `vision_ms` is the one image encoding that
/// every task of a frame shares (the same value in each); `queue_ms` is the wait in a server's
/// queue (absent in-process).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Timings {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queue_ms: Option<f64>,
    /// Contact-GraspNet's time when a server proposed the candidates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub propose_ms: Option<f64>,
    pub vision_ms: f64,
    /// The decoder over BOS and the image block, which every task of a frame shares (the same
    /// value in each); 0 with `vision_ms` when the frame's prefix came from the cache.
    #[serde(default)]
    pub prefix_ms: f64,
    /// Whether the frame's vision encoding and prefix came from the predictor's prefix cache.
    #[serde(default)]
    pub prefix_cached: bool,
    /// The decoder over this task's own prompt text, after the prefix.
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub match_ms: f64,
}

/// One task's prediction. Equality compares the answer, not its measured `timings`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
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
    /// Measured, so never part of an answer's equality.
    #[serde(default)]
    pub timings: Timings,
}

impl PartialEq for Prediction {
    fn eq(&self, o: &Self) -> bool {
        (
            &self.task,
            &self.prompt,
            &self.text,
            &self.token_ids,
            &self.description,
            &self.point,
            &self.outcome,
        ) == (
            &o.task,
            &o.prompt,
            &o.text,
            &o.token_ids,
            &o.description,
            &o.point,
            &o.outcome,
        )
    }
}

impl Prediction {
    pub fn chosen(&self) -> Option<usize> {
        match &self.outcome {
            Outcome::Chosen { index, .. } => Some(*index),
            Outcome::NoPoint { .. } => None,
        }
    }
}

/// A loaded GraspMolmo model with its processor, the prediction settings and the prefix
/// cache of the frames it was asked about.
#[derive(Debug)]
pub struct GraspPredictor {
    pub runner: MolmoRunner,
    pub options: PredictOptions,
    pub prefixes: PrefixCache,
    /// The latest answers (token ids), drafts of speculative decoding are looked up in when
    /// `options.generation.draft` is set (GraspMolmo's answers repeat their phrasing).
    answers: Mutex<VecDeque<Vec<u32>>>,
}

/// Answers kept as speculative decoding's corpus.
const REMEMBERED_ANSWERS: usize = 32;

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
        format: impl Into<WeightFormat>,
        device: &Device,
        options: PredictOptions,
    ) -> Result<Self> {
        let dir = resolve(source)?;
        Ok(Self {
            runner: MolmoRunner::from_dir(&dir, format, device)?,
            options,
            prefixes: PrefixCache::default(),
            answers: Mutex::new(VecDeque::new()),
        })
    }

    /// `generation` with the latest answers added to its draft's corpus (when it drafts).
    fn with_answers(&self, generation: &GenerationConfig) -> GenerationConfig {
        let mut g = generation.clone();
        if let Some(d) = &mut g.draft {
            let answers = self.answers.lock().unwrap_or_else(|e| e.into_inner());
            if !answers.is_empty() {
                let mut corpus = (*d.corpus).clone();
                corpus.extend(answers.iter().cloned());
                d.corpus = Arc::new(corpus);
            }
        }
        g
    }

    fn remember(&self, tokens: &[u32]) {
        let mut answers = self.answers.lock().unwrap_or_else(|e| e.into_inner());
        if answers.len() == REMEMBERED_ANSWERS {
            answers.pop_front();
        }
        answers.push_back(tokens.to_vec());
    }

    /// The same predictor with a prefix cache of at most `bytes` (0 keeps no frame).
    pub fn with_prefix_cache(mut self, bytes: usize) -> Self {
        self.prefixes = PrefixCache::new(bytes);
        self
    }

    /// The frame's prefix from the cache, or encoded and run now (and kept); with whether it
    /// was cached, and the vision and prefix times.
    fn frame_prefix(&self, rgb: &RgbImage) -> Result<(Arc<FramePrefix>, bool, f64, f64)> {
        let key = PrefixCache::key(rgb);
        if let Some(hit) = self.prefixes.get(&key) {
            return Ok((hit, true, 0.0, 0.0));
        }
        let t = Instant::now();
        let (prepared, encoded) = self.runner.encode(rgb)?;
        let vision_ms = ms(t.elapsed());
        let prefix = self.runner.image_prefix(&prepared, &encoded)?;
        let prefix_ms = ms(prefix.prefill());
        let value = self.prefixes.insert(
            key,
            FramePrefix {
                prefix,
                image_size: prepared.image_size,
            },
        );
        Ok((value, false, vision_ms, prefix_ms))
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
        self.predict_many_with(frame, tasks, candidates, &self.options, &|| false)
    }

    /// [`predict_many`](Self::predict_many) with other settings than the loaded ones (a service
    /// answering requests that each bring their own), stopping with `ModelError::Cancelled` once
    /// `cancelled` answers true (asked before the image encoding and every forward pass).
    pub fn predict_many_with(
        &self,
        frame: FrameRef<'_>,
        tasks: &[&str],
        candidates: &[&[CameraFromGrasp]],
        options: &PredictOptions,
        cancelled: &dyn Fn() -> bool,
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
        let t_match = Instant::now();
        let index = CloudIndex::build(frame.cloud)?;
        let index_ms = ms(t_match.elapsed());
        if cancelled() {
            return Err(graspmolmo_model::ModelError::Cancelled { tokens: 0 }.into());
        }
        let (frame_prefix, prefix_cached, vision_ms, prefix_ms) = self.frame_prefix(frame.rgb)?;
        let prompts: Vec<String> = tasks.iter().map(|t| options.template.render(t)).collect();
        let prompt_refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
        let generation = self.with_answers(&options.generation);
        let outputs = self.runner.generate_after_until(
            &frame_prefix.prefix,
            frame_prefix.image_size,
            &prompt_refs,
            &generation,
            cancelled,
        )?;
        if generation.draft.is_some() {
            for out in &outputs {
                self.remember(&out.token_ids);
            }
        }
        let (w, h) = (frame.rgb.width, frame.rgb.height);
        tasks
            .iter()
            .zip(prompts)
            .zip(outputs)
            .enumerate()
            .map(|(i, ((task, prompt), out))| {
                let set = candidates[if candidates.len() == 1 { 0 } else { i }];
                let t_match = Instant::now();
                let parsed = parse_point(&out.text);
                let (point, outcome) = match &parsed {
                    PointParse::Found { point, .. } => {
                        let (u, v) = point.to_pixels(w, h);
                        let m = match_indexed(
                            &index,
                            frame.intrinsics,
                            set,
                            [u, v],
                            &options.matching,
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
                let timings = Timings {
                    queue_ms: None,
                    propose_ms: None,
                    vision_ms,
                    prefix_ms,
                    prefix_cached,
                    prefill_ms: ms(out.prefill),
                    decode_ms: ms(out.decode),
                    // The cloud index is built once per frame; each task is charged for it.
                    match_ms: index_ms + ms(t_match.elapsed()),
                };
                Ok(Prediction {
                    timings,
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

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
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
