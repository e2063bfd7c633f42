//! `graspmolmo serve`: one loaded model answering grasp requests over HTTP (axum on tokio). One
//! worker thread owns the model; a bounded queue sits in front of it (full: 503 with
//! `Retry-After`). Requests are decoded and checked before they queue (400 naming the field),
//! time out as a whole (504, their work dropped), and free their slot when the client goes away.
//! SIGTERM or Ctrl-C drains (new work and `/healthz` answer 503 while what was admitted
//! finishes), then closes the connections and returns. What one client
//! connection may hold (a head's time and size, how many are open) is `connections`'.

pub mod connections;
pub mod metrics;
pub mod worker;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use candle_core::Device;
use graspmolmo_model::WeightFormat;
use graspmolmo_weights::hub::ModelSource;
use tokio::sync::{mpsc, oneshot};

use graspmolmo_predict::api::{
    self, ErrorBody, ErrorDetail, FieldError, PredictResponse, ProposeResponse,
};
use graspmolmo_predict::InferError;
use metrics::Metrics;
use worker::{Done, Job, ModelInfo, Work, WorkerSetup};

/// Settings of a server.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub model: ModelSource,
    pub dtype: WeightFormat,
    pub device: Device,
    pub addr: SocketAddr,
    /// Requests must carry `Authorization: Bearer <token>` (all but `/healthz`).
    pub token: Option<String>,
    /// Requests that may wait for the worker (one more runs).
    pub max_queue: usize,
    /// Longest time from a request's arrival to its answer.
    pub request_timeout: Duration,
    /// Largest request body, in bytes.
    pub max_body: usize,
    /// Open client connections at most, and how long a request head may take.
    pub limits: connections::Limits,
    /// Contact-GraspNet weights, for `/v1/propose` and `"propose": true`.
    pub proposer_checkpoint: Option<PathBuf>,
    /// Bytes of frames' decoder prefixes kept for their next requests (0: none kept).
    pub prefix_cache_bytes: usize,
    /// Speculative decoding for every request (the same answers; docs/models.md).
    pub speculative: bool,
}

/// Errors that stop a server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {reason}")]
    Bind { addr: SocketAddr, reason: String },
    #[error("cannot load the model: {0}")]
    Load(#[source] Box<InferError>),
    #[error("the server failed: {0}")]
    Io(String),
}

impl ServeError {
    /// 2 when the address or the model is at fault (bad input, missing resource), else 1.
    pub fn exit_code(&self) -> i32 {
        match self {
            ServeError::Bind { .. } => 2,
            ServeError::Load(e) => e.exit_code(),
            ServeError::Io(_) => 1,
        }
    }
}

/// What every handler shares.
struct AppState {
    jobs: mpsc::UnboundedSender<Job>,
    /// One permit per request admitted (waiting or running): `max_queue + 1`.
    slots: Arc<tokio::sync::Semaphore>,
    /// One permit per body being read or decoded: `2 * (max_queue + 1)`, so that bodies in
    /// memory stay within that many times --max-body however many clients send at once.
    bodies: Arc<tokio::sync::Semaphore>,
    /// Set at SIGTERM: new work and /healthz answer 503 while the admitted requests finish.
    draining: AtomicBool,
    metrics: Arc<Metrics>,
    model: OnceLock<ModelInfo>,
    token: Option<String>,
    max_queue: usize,
    request_timeout: Duration,
    max_body: usize,
}

/// An error answer: `{"error": {"status", "field"?, "message"}}`.
struct ApiError {
    status: StatusCode,
    field: Option<String>,
    message: String,
    retry_after: Option<u64>,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            field: None,
            message: message.into(),
            retry_after: None,
        }
    }
}

impl From<FieldError> for ApiError {
    fn from(e: FieldError) -> Self {
        Self {
            status: StatusCode::BAD_REQUEST,
            field: Some(e.field),
            message: e.message,
            retry_after: None,
        }
    }
}

impl From<InferError> for ApiError {
    fn from(e: InferError) -> Self {
        let field = match &e {
            InferError::Argument { what, .. } => Some(what.to_string()),
            InferError::Match(_) => Some("candidates".to_string()),
            _ => None,
        };
        let status = match (&e, e.exit_code()) {
            (
                InferError::Argument {
                    what: "propose", ..
                },
                _,
            ) => StatusCode::NOT_IMPLEMENTED,
            (_, 2) => StatusCode::BAD_REQUEST,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self {
            status,
            field,
            message: e.to_string(),
            retry_after: None,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                status: self.status.as_u16(),
                field: self.field,
                message: self.message,
            },
        };
        let mut resp = (self.status, axum::Json(body)).into_response();
        if let Some(s) = self.retry_after {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if self.status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

/// Counts a request when it is answered, or as 499 when its client went away first (the
/// handler's future is then dropped, and so is this).
struct Tracked {
    metrics: Arc<Metrics>,
    endpoint: String,
    start: Instant,
    status: Option<u16>,
}

impl Drop for Tracked {
    fn drop(&mut self) {
        let status = self.status.unwrap_or(499);
        self.metrics
            .request(&self.endpoint, status, self.start.elapsed());
    }
}

async fn track(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let endpoint = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "other".into());
    let mut tracked = Tracked {
        metrics: s.metrics.clone(),
        endpoint,
        start: Instant::now(),
        status: None,
    };
    let resp = next.run(req).await;
    tracked.status = Some(resp.status().as_u16());
    resp
}

/// Compares in time independent of where the strings differ.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn authorize(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    if let Some(token) = &s.token {
        if req.uri().path() != "/healthz" {
            let given = req
                .headers()
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "));
            if !given.is_some_and(|g| same_secret(g.trim().as_bytes(), token.as_bytes())) {
                discard_body(req.into_body(), Duration::from_secs(10)).await;
                return ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "missing or wrong bearer token (Authorization: Bearer <token of --token-file>)",
                )
                .into_response();
            }
        }
    }
    next.run(req).await
}

/// Most bytes of an oversized body read and discarded before answering 413, so that the client,
/// still sending, reads the answer instead of a reset connection (nginx's lingering close).
const DRAIN_LIMIT: usize = 256 << 20;

/// Longest time a refused request's body is read (and discarded) before the refusal is sent.
const REFUSAL_DRAIN: Duration = Duration::from_secs(2);

/// Reads and discards what the client is sending (for at most `within`), so that a refusal
/// sent before the body was used reaches it instead of a reset connection.
async fn discard_body(body: Body, within: Duration) {
    let _ = tokio::time::timeout(within, read_body(body, 0)).await;
}

/// The whole body, or 413 when it is larger than `max` bytes.
async fn read_body(body: Body, max: usize) -> Result<Bytes, ApiError> {
    use http_body_util::BodyExt;
    let too_large = || ApiError {
        status: StatusCode::PAYLOAD_TOO_LARGE,
        field: Some("body".into()),
        message: format!("the request body is larger than the server's --max-body ({max} bytes)"),
        retry_after: None,
    };
    let mut body = body;
    let mut buf: Vec<u8> = Vec::new();
    let mut over = false;
    let mut seen = 0usize;
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| ApiError {
            field: Some("body".into()),
            ..ApiError::new(
                StatusCode::BAD_REQUEST,
                format!("cannot read the body: {e}"),
            )
        })?;
        let Ok(data) = frame.into_data() else {
            continue;
        };
        seen += data.len();
        if over {
            if seen > DRAIN_LIMIT {
                break;
            }
        } else if seen > max {
            over = true;
            buf = Vec::new();
        } else {
            buf.extend_from_slice(&data);
        }
    }
    if over {
        return Err(too_large());
    }
    Ok(Bytes::from(buf))
}

/// A request's place in the system: dropped when the request is answered, times out, or its
/// client goes away. It cancels the work (taking it back when it has not started) and frees the
/// permit at once, so an abandoned request never holds a queue slot.
struct Admitted {
    slot: Arc<worker::Slot>,
    metrics: Arc<Metrics>,
    _permit: tokio::sync::OwnedSemaphorePermit,
    /// False when the request future is dropped before the answer came: its client went away.
    waited: bool,
}

impl Drop for Admitted {
    fn drop(&mut self) {
        if !self.waited {
            self.metrics.dropped("disconnect");
        }
        self.slot.cancel.store(true, Ordering::Relaxed);
        if self.slot.take().is_some() {
            self.metrics.queue_depth.dec();
        }
    }
}

impl AppState {
    /// 503 once the server is draining (SIGTERM): it takes no new work.
    fn open(&self) -> Result<(), ApiError> {
        if self.draining.load(Ordering::Relaxed) {
            return Err(ApiError {
                retry_after: Some(5),
                ..ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "the server is shutting down: it finishes the requests it admitted and takes no new ones",
                )
            });
        }
        Ok(())
    }

    fn ready(&self) -> Result<(), ApiError> {
        self.open()?;
        match self.model.get() {
            Some(_) => Ok(()),
            None => Err(ApiError {
                retry_after: Some(5),
                ..ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "the model is still loading",
                )
            }),
        }
    }

    /// 503 with `Retry-After`: the queue is full.
    fn busy(&self) -> ApiError {
        ApiError {
            retry_after: Some(self.metrics.retry_after(self.max_queue)),
            ..ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                format!(
                    "the server is busy: {} requests are already waiting; retry later",
                    self.max_queue
                ),
            )
        }
    }

    /// Queues `work` and waits for its answer until `deadline`.
    async fn run(&self, work: Work, deadline: tokio::time::Instant) -> Result<Done, ApiError> {
        let Ok(permit) = self.slots.clone().try_acquire_owned() else {
            return Err(self.busy());
        };
        let slot = Arc::new(worker::Slot {
            work: std::sync::Mutex::new(Some(work)),
            cancel: AtomicBool::new(false),
        });
        let (tx, rx) = oneshot::channel();
        self.metrics.queue_depth.inc();
        let mut admitted = Admitted {
            slot: slot.clone(),
            metrics: self.metrics.clone(),
            _permit: permit,
            waited: false,
        };
        let job = Job {
            slot,
            enqueued: Instant::now(),
            reply: tx,
        };
        if self.jobs.send(job).is_err() {
            admitted.waited = true;
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "the server is shutting down",
            ));
        }
        let answer = tokio::time::timeout_at(deadline, rx).await;
        admitted.waited = true;
        drop(admitted);
        match answer {
            Ok(Ok(result)) => Ok(result?),
            Ok(Err(_)) => Err(ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "the model worker stopped",
            )),
            Err(_) => {
                self.metrics.dropped("timeout");
                Err(ApiError::new(
                    StatusCode::GATEWAY_TIMEOUT,
                    format!(
                        "no answer within the server's --request-timeout of {:?}; the work was dropped",
                        self.request_timeout
                    ),
                ))
            }
        }
    }

    /// The request body, read before `deadline` (408 after it) and within --max-body, with the
    /// permit that counts it in memory until it is decoded; 503 when the queue is full already
    /// (`for_the_queue`: work for the model), or as many bodies as the queue can take twice over
    /// are being read.
    async fn body(
        &self,
        body: Body,
        deadline: tokio::time::Instant,
        for_the_queue: bool,
    ) -> Result<(Bytes, tokio::sync::OwnedSemaphorePermit), ApiError> {
        // A full queue refuses before the body is decoded (the CPU a refusal costs is reading
        // the bytes, not decoding images it will never use).
        let reading = match for_the_queue && self.slots.available_permits() == 0 {
            true => None,
            false => self.bodies.clone().try_acquire_owned().ok(),
        };
        let Some(reading) = reading else {
            // A body that trickles gets the answer after REFUSAL_DRAIN.
            discard_body(body, REFUSAL_DRAIN).await;
            return Err(self.busy());
        };
        let bytes = tokio::time::timeout_at(deadline, read_body(body, self.max_body))
            .await
            .map_err(|_| {
                ApiError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    "the body did not arrive within --request-timeout",
                )
            })??;
        Ok((bytes, reading))
    }

    fn deadline(&self) -> tokio::time::Instant {
        tokio::time::Instant::now() + self.request_timeout
    }
}

/// Parses and decodes a body on the blocking pool (base64, PNG decoding, clouds are CPU work).
async fn decode<R, D>(
    body: Bytes,
    f: impl FnOnce(&R) -> Result<D, FieldError> + Send + 'static,
) -> Result<D, ApiError>
where
    R: serde::de::DeserializeOwned,
    D: Send + 'static,
{
    tokio::task::spawn_blocking(move || {
        let req: R = api::parse_body(&body)?;
        drop(body);
        f(&req)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(ApiError::from)
}

/// `POST /v1/predict`.
async fn predict(State(s): State<Arc<AppState>>, body: Body) -> Result<Response, ApiError> {
    let deadline = s.deadline();
    s.ready()?;
    let (body, reading) = s.body(body, deadline, true).await?;
    let req = tokio::time::timeout_at(deadline, decode(body, |r: &api::PredictRequest| r.decode()))
        .await
        .map_err(|_| {
            ApiError::new(
                StatusCode::GATEWAY_TIMEOUT,
                "decoding the request timed out",
            )
        })??;
    drop(reading);
    let has_proposer = s.model.get().is_some_and(|m| m.proposer);
    if matches!(req.candidates, api::CandidateSource::Propose { .. }) && !has_proposer {
        return Err(InferError::Argument {
            what: "propose",
            why: "this server has no proposer: start it with --proposer-checkpoint (or after `graspmolmo fetch proposer`), or send candidates".into(),
        }
        .into());
    }
    match s.run(Work::Predict(Box::new(req)), deadline).await {
        Ok(Done::Predict(preds)) => {
            Ok(axum::Json(PredictResponse::from_predictions(preds)).into_response())
        }
        Ok(_) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "wrong answer kind",
        )),
        Err(e) => {
            if e.status == StatusCode::SERVICE_UNAVAILABLE {
                tracing::debug!("503: {}", e.message);
            }
            Err(e)
        }
    }
}

async fn propose(State(s): State<Arc<AppState>>, body: Body) -> Result<Response, ApiError> {
    let deadline = s.deadline();
    s.ready()?;
    let (body, reading) = s.body(body, deadline, true).await?;
    let req = decode(body, |r: &api::ProposeRequest| r.decode()).await?;
    drop(reading);
    if !s.model.get().is_some_and(|m| m.proposer) {
        return Err(InferError::Argument {
            what: "propose",
            why: "this server has no proposer: start it with --proposer-checkpoint (or after `graspmolmo fetch proposer`)".into(),
        }
        .into());
    }
    match s.run(Work::Propose(Box::new(req)), deadline).await? {
        Done::Propose {
            run,
            queue_ms,
            propose_ms,
        } => Ok(axum::Json(ProposeResponse {
            grasps: &run.proposals,
            world_from_camera: run.world_from_camera.m,
            points_used: run.points_used,
            collisions_removed: run.collisions_removed,
            timings: api::ProposeTimings {
                queue_ms,
                propose_ms,
            },
        })
        .into_response()),
        Done::Predict(_) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "wrong answer kind",
        )),
    }
}

/// The plan of `execute --dry-run`: planning needs no model, so it runs on the blocking pool.
async fn plan(State(s): State<Arc<AppState>>, body: Body) -> Result<Response, ApiError> {
    let deadline = s.deadline();
    s.open()?;
    let (body, reading) = s.body(body, deadline, false).await?;
    let work = tokio::task::spawn_blocking(move || {
        let _reading = reading;
        plan_request(&body)
    });
    let answer = tokio::time::timeout_at(deadline, work)
        .await
        .map_err(|_| ApiError::new(StatusCode::GATEWAY_TIMEOUT, "planning timed out"))?
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    Ok(axum::Json(answer).into_response())
}

fn plan_request(body: &[u8]) -> Result<serde_json::Value, ApiError> {
    use graspmolmo_robot::calibration::HandEye;
    use graspmolmo_robot::fr3::{Fr3, JointLimits, READY};
    use graspmolmo_robot::RobotError;
    let req: api::PlanRequest = api::parse_body(body)?;
    let grasp = graspmolmo_predict::grasp_plan::chosen_grasp(&req.prediction, "prediction")
        .map_err(|e| api::field_error("prediction", e))?;
    let hand_eye = HandEye::from_json(&req.calibration.to_string(), "calibration")
        .map_err(|e| api::field_error("calibration", e))?;
    let limits = match &req.limits {
        Some(v) => JointLimits::from_json(&v.to_string(), "limits")
            .map_err(|e| api::field_error("limits", e))?,
        None => JointLimits::fr3(),
    };
    let arm = Fr3 { limits };
    let cloud = api::decode_plan_cloud(&req)?;
    let start = req.start_joints.unwrap_or(READY);
    if start.iter().any(|v| !v.is_finite()) {
        return Err(api::field_error("start_joints", "not finite").into());
    }
    let cfg = graspmolmo_robot::plan::PlanConfig::default();
    match graspmolmo_robot::grasp::plan_camera_grasp(
        &arm,
        &start,
        &grasp,
        &hand_eye,
        cloud.as_ref(),
        &cfg,
    ) {
        Ok(p) => Ok(p.dry_run_json()),
        Err(e @ (RobotError::Refused(_) | RobotError::Unreachable { .. })) => {
            Ok(serde_json::json!({"status": "refused", "reason": e.to_string()}))
        }
        Err(e) => Err(ApiError {
            field: None,
            ..ApiError::new(StatusCode::BAD_REQUEST, e.to_string())
        }),
    }
}

async fn model(State(s): State<Arc<AppState>>) -> Result<Response, ApiError> {
    s.ready()?;
    Ok(axum::Json(s.model.get()).into_response())
}

async fn healthz(State(s): State<Arc<AppState>>) -> Response {
    let status = match (s.draining.load(Ordering::Relaxed), s.model.get()) {
        (true, _) => "draining",
        (false, Some(_)) => {
            return axum::Json(serde_json::json!({"status": "ready"})).into_response()
        }
        (false, None) => "loading",
    };
    (
        StatusCode::SERVICE_UNAVAILABLE,
        axum::Json(serde_json::json!({ "status": status })),
    )
        .into_response()
}

async fn metrics_text(State(s): State<Arc<AppState>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        s.metrics.encode(),
    )
        .into_response()
}

fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/v1/predict", post(predict))
        .route("/v1/propose", post(propose))
        .route("/v1/plan", post(plan))
        .route("/v1/model", get(model))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_text))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            authorize,
        ))
        .route_layer(axum::middleware::from_fn_with_state(state.clone(), track))
        // Bodies are read by `read_body`, which enforces --max-body itself.
        .layer(DefaultBodyLimit::disable())
        .with_state(state)
}

/// A bound server: the address it listens on, ready to [`run`](Self::run).
pub struct Server {
    listener: tokio::net::TcpListener,
    cfg: ServeConfig,
}

impl Server {
    /// Binds the address (port 0 picks a free one; see [`local_addr`](Self::local_addr)).
    pub async fn bind(cfg: ServeConfig) -> Result<Self, ServeError> {
        let listener =
            tokio::net::TcpListener::bind(cfg.addr)
                .await
                .map_err(|e| ServeError::Bind {
                    addr: cfg.addr,
                    reason: e.to_string(),
                })?;
        Ok(Self { listener, cfg })
    }

    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener
            .local_addr()
            .map_err(|e| ServeError::Io(e.to_string()))
    }

    /// Loads the model on the worker thread while already answering `/healthz` (503 until
    /// loaded), serves until `shutdown` resolves, then drains: requests in flight and queued
    /// are answered before this returns.
    pub async fn run(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let cfg = self.cfg;
        let (jobs_tx, jobs_rx) = mpsc::unbounded_channel();
        let metrics = Arc::new(Metrics::default());
        let state = Arc::new(AppState {
            jobs: jobs_tx,
            slots: Arc::new(tokio::sync::Semaphore::new(cfg.max_queue.max(1) + 1)),
            bodies: Arc::new(tokio::sync::Semaphore::new(2 * (cfg.max_queue.max(1) + 1))),
            draining: AtomicBool::new(false),
            metrics: metrics.clone(),
            model: OnceLock::new(),
            token: cfg.token.clone(),
            max_queue: cfg.max_queue.max(1),
            request_timeout: cfg.request_timeout,
            max_body: cfg.max_body,
        });
        let conn_metrics = metrics.clone();
        let (load_tx, load_rx) = oneshot::channel::<Result<(), InferError>>();
        let setup = WorkerSetup {
            model: cfg.model.clone(),
            dtype: cfg.dtype,
            device: cfg.device.clone(),
            proposer_checkpoint: cfg.proposer_checkpoint.clone(),
            prefix_cache_bytes: cfg.prefix_cache_bytes,
            speculative: cfg.speculative,
        };
        let ready_state = state.clone();
        let worker = std::thread::Builder::new()
            .name("graspmolmo-model".into())
            .spawn(move || {
                worker::run(setup, jobs_rx, metrics, move |info| {
                    let r = info.map(|i| {
                        let _ = ready_state.model.set(i);
                    });
                    drop(ready_state);
                    let _ = load_tx.send(r);
                })
            })
            .map_err(|e| ServeError::Io(format!("cannot start the model thread: {e}")))?;
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let load_failed = Arc::new(OnceLock::<InferError>::new());
        let failed = load_failed.clone();
        tokio::spawn(async move {
            match load_rx.await {
                Ok(Ok(())) => tracing::info!("ready"),
                Ok(Err(e)) => {
                    let _ = failed.set(e);
                    let _ = stop_tx.send(());
                }
                Err(_) => {
                    let _ = stop_tx.send(());
                }
            }
        });
        // Request bodies are freed on the runtime's threads; give the memory back while idle.
        let housekeeping = tokio::spawn(async {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                graspmolmo_model::collect_freed_memory();
            }
        });
        let app = router(state.clone());
        let stop = async move {
            tokio::select! {
                _ = shutdown => {}
                // The sender is dropped without a message once the model loaded: keep serving.
                _ = async { if stop_rx.await.is_err() { std::future::pending::<()>().await } } => return,
            }
            // Draining: still listening, so that clients get 503 (and /healthz "draining")
            // instead of a refused connection, until every admitted request is answered.
            tracing::info!("shutting down: finishing the requests in flight, refusing new ones");
            state.draining.store(true, Ordering::Relaxed);
            let _ = state.slots.acquire_many(state.max_queue as u32 + 1).await;
        };
        let limits = connections::Limits {
            max_connections: connections::fit_open_files(cfg.limits.max_connections),
            ..cfg.limits
        };
        connections::serve(self.listener, app, limits, conn_metrics, stop).await;
        housekeeping.abort();
        // The router (and with it the queue's sender) is gone: the worker ends after its queue.
        let _ = tokio::task::spawn_blocking(move || worker.join()).await;
        if let Some(e) = Arc::try_unwrap(load_failed)
            .ok()
            .and_then(|l| l.into_inner())
        {
            return Err(ServeError::Load(Box::new(e)));
        }
        Ok(())
    }
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
