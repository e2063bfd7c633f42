//! The one thread that owns the model (and the proposer): it loads them, then takes jobs from the
//! bounded queue one at a time. A job whose client timed out or went away is dropped unread, and
//! a running one stops at its next forward pass.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use graspmolmo_model::WeightFormat;
use graspmolmo_weights::hub::ModelSource;
use tokio::sync::{mpsc, oneshot};

use super::metrics::Metrics;
use graspmolmo_predict::api::{CandidateSource, DecodedPredict, DecodedPropose};
use graspmolmo_predict::predictor::candidate_sets;
use graspmolmo_predict::proposer::{ContactGraspNetProposer, ProposalRun, ProposerScene};
use graspmolmo_predict::{FrameRef, GraspPredictor, InferError, PredictOptions, Prediction};

/// Work for the model thread.
pub enum Work {
    Predict(Box<DecodedPredict>),
    Propose(Box<DecodedPropose>),
}

/// What a job produced.
pub enum Done {
    Predict(Vec<Prediction>),
    Propose {
        run: ProposalRun,
        queue_ms: f64,
        propose_ms: f64,
    },
}

/// A queued request's work, shared with its request: the worker takes the work out when it
/// starts; a request that is dropped first (timed out, client gone) takes it back, which frees
/// its inputs at once and leaves the worker nothing to do.
#[derive(Default)]
pub struct Slot {
    pub work: std::sync::Mutex<Option<Work>>,
    /// Set when the request is dropped; a running job stops at its next forward pass.
    pub cancel: AtomicBool,
}

impl Slot {
    pub fn take(&self) -> Option<Work> {
        self.work.lock().map(|mut w| w.take()).unwrap_or(None)
    }
}

pub struct Job {
    pub slot: Arc<Slot>,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<Done, InferError>>,
}

/// What the worker needs to start.
pub struct WorkerSetup {
    pub model: ModelSource,
    pub dtype: WeightFormat,
    pub device: Device,
    pub proposer_checkpoint: Option<std::path::PathBuf>,
    pub prefix_cache_bytes: usize,
    /// Speculative decoding (n-gram drafts from the prompt and the latest answers).
    pub speculative: bool,
}

/// Facts about the loaded model for `GET /v1/model`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelInfo {
    pub repo: Option<String>,
    pub revision: Option<String>,
    pub dir: std::path::PathBuf,
    pub dtype: String,
    pub device: String,
    pub parameters: usize,
    pub proposer: bool,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// Loads the model and the proposer; `ready` is called with the model's facts before serving.
pub fn run(
    setup: WorkerSetup,
    mut jobs: mpsc::UnboundedReceiver<Job>,
    metrics: Arc<Metrics>,
    ready: impl FnOnce(Result<ModelInfo, InferError>),
) {
    let loaded = load(&setup);
    let (predictor, proposer) = match loaded {
        Ok((p, c, info)) => {
            ready(Ok(info));
            (p, c)
        }
        Err(e) => {
            ready(Err(e));
            return;
        }
    };
    let mut proposer = proposer;
    while let Some(job) = jobs.blocking_recv() {
        let Some(work) = job.slot.take() else {
            // The request already answered (504) or its client is gone: nothing to do.
            continue;
        };
        metrics.queue_depth.dec();
        let queue_ms = ms(job.enqueued);
        metrics.stage("queue", queue_ms);
        let started = Instant::now();
        let cancelled = || job.slot.cancel.load(Ordering::Relaxed);
        let result = match work {
            Work::Predict(req) => predict(
                &predictor,
                proposer.as_mut(),
                &req,
                &cancelled,
                queue_ms,
                &metrics,
            ),
            Work::Propose(req) => propose(proposer.as_mut(), &req).map(|(run, propose_ms)| {
                metrics.stage("propose", propose_ms);
                Done::Propose {
                    run,
                    queue_ms,
                    propose_ms,
                }
            }),
        };
        metrics.served(started.elapsed());
        // The receiver is gone when the request was dropped meanwhile; the answer is discarded.
        let _ = job.reply.send(result);
    }
}

type Loaded = (GraspPredictor, Option<ContactGraspNetProposer>, ModelInfo);

fn load(setup: &WorkerSetup) -> Result<Loaded, InferError> {
    let dir = graspmolmo_weights::hub::resolve(&setup.model)?;
    let t = Instant::now();
    let mut options = PredictOptions::default();
    if setup.speculative {
        options.generation.draft = Some(Default::default());
    }
    let predictor = GraspPredictor::load(
        &ModelSource::Dir(dir.clone()),
        setup.dtype,
        &setup.device,
        options,
    )?
    .with_prefix_cache(setup.prefix_cache_bytes);
    let parameters = graspmolmo_model::loading::expected_tensors(predictor.runner.model.config())?
        .iter()
        .map(|s| s.numel())
        .sum();
    tracing::info!(
        "model {} loaded in {:.1} s ({parameters} parameters)",
        dir.display(),
        t.elapsed().as_secs_f64()
    );
    let proposer = match &setup.proposer_checkpoint {
        Some(p) => {
            let c = ContactGraspNetProposer::load(p, &setup.device, Default::default())?;
            tracing::info!("proposer {} loaded", p.display());
            Some(c)
        }
        None => None,
    };
    let (repo, revision) = match &setup.model {
        ModelSource::Hub { repo, revision } => (Some(repo.clone()), Some(revision.clone())),
        ModelSource::Dir(_) => (None, None),
    };
    let info = ModelInfo {
        repo,
        revision,
        dir,
        dtype: setup.dtype.name(),
        device: match &setup.device {
            Device::Cpu => "cpu".into(),
            d => format!("{:?}", d.location()).to_lowercase(),
        },
        parameters,
        proposer: proposer.is_some(),
    };
    Ok((predictor, proposer, info))
}

fn no_proposer() -> InferError {
    InferError::Argument {
        what: "propose",
        why: "this server has no proposer: start it with --proposer-checkpoint (or after `graspmolmo fetch proposer`), or send candidates".into(),
    }
}

fn propose(
    proposer: Option<&mut ContactGraspNetProposer>,
    req: &DecodedPropose,
) -> Result<(ProposalRun, f64), InferError> {
    let proposer = proposer.ok_or_else(no_proposer)?;
    proposer.options = req.options.clone();
    let t = Instant::now();
    let run = proposer.run(&ProposerScene {
        cloud: &req.cloud,
        world_from_camera: req.pose.as_ref(),
        mask: req.mask.as_deref(),
    })?;
    Ok((run, ms(t)))
}

fn predict(
    predictor: &GraspPredictor,
    proposer: Option<&mut ContactGraspNetProposer>,
    req: &DecodedPredict,
    cancelled: &dyn Fn() -> bool,
    queue_ms: f64,
    metrics: &Metrics,
) -> Result<Done, InferError> {
    if matches!(req.candidates, CandidateSource::Propose { .. }) && proposer.is_none() {
        return Err(no_proposer());
    }
    let t = Instant::now();
    let (sets, run) = candidate_sets(
        &req.candidates,
        proposer,
        &req.frame.cloud,
        "lower proposer.threshold or send candidates",
    )?;
    let propose_ms = run.map(|_| ms(t));
    if let Some(t) = propose_ms {
        metrics.stage("propose", t);
    }
    let mut options = PredictOptions::with(
        req.template.clone(),
        req.max_new_tokens,
        req.max_fallback_distance,
    );
    // The server's decoding choice (speculative drafts or not) holds for every request.
    options.generation.draft = predictor.options.generation.draft.clone();
    let tasks: Vec<&str> = req.tasks.iter().map(String::as_str).collect();
    let set_refs: Vec<&[graspmolmo_core::CameraFromGrasp]> =
        sets.iter().map(Vec::as_slice).collect();
    let mut preds = predictor.predict_many_with(
        FrameRef {
            rgb: &req.frame.rgb,
            cloud: &req.frame.cloud,
            intrinsics: &req.frame.intrinsics,
        },
        &tasks,
        &set_refs,
        &options,
        cancelled,
    )?;
    if let Some(first) = preds.first() {
        metrics.prefix_cache(
            first.timings.prefix_cached,
            predictor.prefixes.stats().bytes,
        );
        if !first.timings.prefix_cached {
            metrics.stage("vision", first.timings.vision_ms);
            metrics.stage("prefix", first.timings.prefix_ms);
        }
    }
    for p in &mut preds {
        p.timings.queue_ms = Some(queue_ms);
        p.timings.propose_ms = propose_ms;
        metrics.stage("prefill", p.timings.prefill_ms);
        metrics.stage("decode", p.timings.decode_ms);
        metrics.stage("match", p.timings.match_ms);
    }
    Ok(Done::Predict(preds))
}
