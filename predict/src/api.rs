//! The wire format of `graspmolmo serve` (JSON; files as standard base64 strings), shared by the
//! server and [`crate::client`]. A request names everything it sends; nothing in it is ever used
//! as a file path. Decoding turns a request into the predictor's inputs, each failure naming the
//! field at fault.

use base64::Engine;
use graspmolmo_core::geometry::grasps_from_npy;
use graspmolmo_core::npy::NpyArray;
use graspmolmo_core::{
    CameraFromGrasp, DepthImage, DepthOptions, Intrinsics, PointCloud, PromptTemplate, RgbImage,
    WorldFromCamera,
};
use serde::{Deserialize, Serialize};

pub use crate::predictor::CandidateSource;
use crate::proposer::{FileProposer, GraspConvention, ProposeOptions};
use crate::Prediction;

/// Bytes carried in JSON as a standard (RFC 4648, padded) base64 string.
#[derive(Clone, PartialEq, Eq, Default)]
pub struct Base64(pub Vec<u8>);

impl std::fmt::Debug for Base64 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Base64({} bytes)", self.0.len())
    }
}

impl Serialize for Base64 {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(&self.0))
    }
}

impl<'de> Deserialize<'de> for Base64 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        base64::engine::general_purpose::STANDARD
            .decode(s.as_bytes())
            .map(Base64)
            .map_err(|e| serde::de::Error::custom(format!("not standard base64: {e}")))
    }
}

/// Frame of given candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CandidatesFrame {
    #[default]
    Camera,
    /// World frame (M2T2's default output); needs `camera_pose`.
    World,
}

/// Gripper convention of given candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CandidatesConvention {
    #[default]
    Acronym,
    Taskgrasp,
}

/// Candidate grasps: one [K, 4, 4] `.npy` for every task, or one per task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CandidateFiles {
    Shared(Base64),
    PerTask(Vec<Base64>),
}

/// Options of the built-in Contact-GraspNet proposer (the defaults are `graspmolmo propose`'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProposerOptions {
    pub threshold: f32,
    pub top_k: Option<usize>,
    pub seed: Option<u64>,
    pub collision_filter: bool,
    pub collision_clearance: f64,
}

impl Default for ProposerOptions {
    fn default() -> Self {
        let d = ProposeOptions::default();
        Self {
            threshold: d.threshold,
            top_k: d.top_k,
            seed: d.seed,
            collision_filter: d.collision_filter,
            collision_clearance: d.collision_clearance,
        }
    }
}

impl ProposerOptions {
    pub fn to_options(&self) -> ProposeOptions {
        ProposeOptions {
            threshold: self.threshold,
            top_k: self.top_k,
            seed: self.seed,
            collision_filter: self.collision_filter,
            collision_clearance: self.collision_clearance,
            ..Default::default()
        }
    }
}

fn default_depth_scale() -> f64 {
    0.001
}

/// `POST /v1/predict`: one RGB-D frame (`rgb` PNG/JPEG; `depth` a 16-bit PNG times
/// `depth_scale` metres, or an [H, W] float `.npy`; the intrinsics as in an intrinsics file),
/// the tasks, and the candidates or `propose`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    pub rgb: Base64,
    pub depth: Base64,
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    #[serde(default)]
    pub depth_8bit: bool,
    /// `{"fx","fy","cx","cy"}` or `{"K": 3x3}`.
    pub intrinsics: serde_json::Value,
    /// One or several tasks about the frame (several share one vision encoding).
    pub tasks: Vec<String>,
    /// Given candidates; leave out (with `propose: true`) to let Contact-GraspNet propose them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidates: Option<CandidateFiles>,
    #[serde(default)]
    pub candidates_frame: CandidatesFrame,
    #[serde(default)]
    pub candidates_convention: CandidatesConvention,
    /// World-from-camera (4x4 row-major, z up): for world-frame candidates and the proposer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_pose: Option<[[f64; 4]; 4]>,
    #[serde(default)]
    pub propose: bool,
    #[serde(default)]
    pub proposer: ProposerOptions,
    /// graspmolmo (default) or molmo-point.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub template: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_new_tokens: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_fallback_distance: Option<f64>,
}

/// `POST /v1/propose`: the frame's depth (the RGB is not needed and may be left out).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProposeRequest {
    pub depth: Base64,
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    #[serde(default)]
    pub depth_8bit: bool,
    pub intrinsics: serde_json::Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_pose: Option<[[f64; 4]; 4]>,
    /// Object mask PNG of the depth image's size (non-zero = object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Base64>,
    #[serde(default)]
    pub proposer: ProposerOptions,
}

/// `POST /v1/plan`: a prediction (the `predict --json` answer) and a hand-eye calibration (the
/// calibration file's JSON) to the checked plan of `execute --dry-run`; nothing moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanRequest {
    pub prediction: serde_json::Value,
    pub calibration: serde_json::Value,
    /// Joints the plan starts from (default: the FR3 ready pose).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_joints: Option<[f64; 7]>,
    /// The frame's depth and intrinsics, for collision checks against its cloud.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<Base64>,
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<serde_json::Value>,
    /// A joint-limits file's JSON, overriding the FR3 datasheet table.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limits: Option<serde_json::Value>,
}

/// `/v1/predict`'s answer for one task is a [`Prediction`]; for several, a list of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PredictResponse {
    One(Box<Prediction>),
    Many(Vec<Prediction>),
}

impl PredictResponse {
    /// The shape `predict --json` prints: an object for one task, a list for several.
    pub fn from_predictions(mut preds: Vec<Prediction>) -> Self {
        if preds.len() == 1 {
            PredictResponse::One(Box::new(preds.remove(0)))
        } else {
            PredictResponse::Many(preds)
        }
    }

    pub fn into_predictions(self) -> Vec<Prediction> {
        match self {
            PredictResponse::One(p) => vec![*p],
            PredictResponse::Many(v) => v,
        }
    }
}

/// The body of every error answer: `{"error": {"status", "field"?, "message"}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorDetail {
    pub status: u16,
    /// The request field at fault (`rgb`, `tasks[1]`, `candidates`), when one is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    pub message: String,
}

/// A request field that could not be used, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

pub fn field_error(field: impl Into<String>, message: impl std::fmt::Display) -> FieldError {
    FieldError {
        field: field.into(),
        message: message.to_string(),
    }
}

/// Parses a request body, naming the field at fault (`tasks[0]`, `proposer.threshold`) on error.
pub fn parse_body<T: serde::de::DeserializeOwned>(body: &[u8]) -> Result<T, FieldError> {
    let de = &mut serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let message = inner.to_string();
        if inner.is_syntax() || inner.is_eof() || path.contains('?') {
            return FieldError {
                field: "body".into(),
                message: format!("not valid JSON: {message}"),
            };
        }
        // A missing field is reported at the object that lacks it; name the field itself.
        let missing = message
            .strip_prefix("missing field `")
            .and_then(|r| r.split('`').next())
            .map(str::to_string);
        let field = match (missing, path.as_str()) {
            (Some(m), ".") => m,
            (Some(m), p) => format!("{p}.{m}"),
            (None, ".") => "body".to_string(),
            (None, p) => p.to_string(),
        };
        FieldError { field, message }
    })
}

/// The decoded frame of a request.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    pub rgb: RgbImage,
    pub depth: DepthImage,
    pub intrinsics: Intrinsics,
    pub cloud: PointCloud,
}

fn decode_depth(
    bytes: &[u8],
    scale: f64,
    raw_8bit: bool,
    field: &str,
) -> Result<DepthImage, FieldError> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(field_error(
            "depth_scale",
            format!("must be a positive number, got {scale}"),
        ));
    }
    DepthImage::decode(bytes, scale, DepthOptions { raw_8bit }, field)
        .map_err(|e| field_error(field, e))
}

fn decode_intrinsics(v: &serde_json::Value, field: &str) -> Result<Intrinsics, FieldError> {
    Intrinsics::from_json(&v.to_string()).map_err(|e| field_error(field, e))
}

fn decode_pose(m: &[[f64; 4]; 4]) -> Result<WorldFromCamera, FieldError> {
    WorldFromCamera::from_matrix(*m)
        .map_err(|e| field_error("camera_pose", format!("not a rigid transform: {e}")))
}

impl PredictRequest {
    fn decode_frame(&self) -> Result<DecodedFrame, FieldError> {
        let rgb = RgbImage::decode(&self.rgb.0).map_err(|e| field_error("rgb", e))?;
        let depth = decode_depth(&self.depth.0, self.depth_scale, self.depth_8bit, "depth")?;
        let intrinsics = decode_intrinsics(&self.intrinsics, "intrinsics")?;
        let frame = graspmolmo_core::RgbdFrame::new(rgb.clone(), depth.clone(), intrinsics)
            .map_err(|e| field_error("depth", e))?;
        Ok(DecodedFrame {
            cloud: frame.cloud(),
            rgb,
            depth,
            intrinsics,
        })
    }
}

/// A predict request, checked and decoded.
#[derive(Debug, Clone)]
pub struct DecodedPredict {
    pub frame: DecodedFrame,
    pub tasks: Vec<String>,
    pub candidates: CandidateSource,
    pub template: PromptTemplate,
    pub max_new_tokens: Option<usize>,
    pub max_fallback_distance: Option<f64>,
}

/// Most new tokens a request may ask for.
pub const MAX_NEW_TOKENS: usize = 4096;

fn decode_candidates(
    bytes: &[u8],
    field: &str,
    frame: CandidatesFrame,
    convention: CandidatesConvention,
    pose: Option<&WorldFromCamera>,
) -> Result<Vec<CameraFromGrasp>, FieldError> {
    let name = std::path::Path::new(field);
    let a = NpyArray::from_bytes(bytes, name).map_err(|e| field_error(field, e))?;
    let raw = grasps_from_npy(&a, name).map_err(|e| field_error(field, e))?;
    let world_from_camera = match frame {
        CandidatesFrame::Camera => None,
        CandidatesFrame::World => Some(*pose.ok_or_else(|| {
            field_error(
                "camera_pose",
                "world-frame candidates need camera_pose (world-from-camera)",
            )
        })?),
    };
    let convention = match convention {
        CandidatesConvention::Acronym => GraspConvention::Acronym,
        CandidatesConvention::Taskgrasp => GraspConvention::TaskGrasp,
    };
    Ok(FileProposer::convert(
        &raw,
        world_from_camera.as_ref(),
        convention,
    ))
}

impl PredictRequest {
    /// A request for `tasks` on one frame (PNG/JPEG `rgb`, 16-bit millimetre PNG `depth`, the
    /// intrinsics JSON) with shared camera-frame candidates (a `.npy` of 4x4 grasps); every
    /// other field at its default.
    pub fn with_candidates(
        rgb: Vec<u8>,
        depth: Vec<u8>,
        intrinsics: serde_json::Value,
        tasks: Vec<String>,
        grasps: Vec<u8>,
    ) -> Self {
        PredictRequest {
            rgb: Base64(rgb),
            depth: Base64(depth),
            depth_scale: default_depth_scale(),
            depth_8bit: false,
            intrinsics,
            tasks,
            candidates: Some(CandidateFiles::Shared(Base64(grasps))),
            candidates_frame: Default::default(),
            candidates_convention: Default::default(),
            camera_pose: None,
            propose: false,
            proposer: Default::default(),
            template: None,
            max_new_tokens: None,
            max_fallback_distance: None,
        }
    }

    pub fn decode(&self) -> Result<DecodedPredict, FieldError> {
        if self.tasks.is_empty() {
            return Err(field_error("tasks", "give at least one task"));
        }
        for (i, t) in self.tasks.iter().enumerate() {
            if t.trim().is_empty() {
                return Err(field_error(format!("tasks[{i}]"), "the task is empty"));
            }
            let n = t.chars().count();
            if n > crate::predictor::MAX_TASK_CHARS {
                return Err(field_error(
                    format!("tasks[{i}]"),
                    format!(
                        "{n} characters; at most {} are accepted",
                        crate::predictor::MAX_TASK_CHARS
                    ),
                ));
            }
        }
        let template = match &self.template {
            None => PromptTemplate::GraspMolmo,
            Some(t) => PromptTemplate::parse(t).ok_or_else(|| {
                field_error(
                    "template",
                    format!("{t:?} is not graspmolmo or molmo-point"),
                )
            })?,
        };
        if let Some(n) = self.max_new_tokens {
            if n == 0 || n > MAX_NEW_TOKENS {
                return Err(field_error(
                    "max_new_tokens",
                    format!("must be 1..={MAX_NEW_TOKENS}, got {n}"),
                ));
            }
        }
        if let Some(d) = self.max_fallback_distance {
            if !(d.is_finite() && d >= 0.0) {
                return Err(field_error(
                    "max_fallback_distance",
                    format!("must be a non-negative number of metres, got {d}"),
                ));
            }
        }
        let pose = self.camera_pose.as_ref().map(decode_pose).transpose()?;
        let candidates = match (&self.candidates, self.propose) {
            (Some(_), true) => {
                return Err(field_error(
                    "propose",
                    "give candidates or propose: true, not both",
                ))
            }
            (None, false) => {
                return Err(field_error(
                    "candidates",
                    "missing: give candidates ([K, 4, 4] .npy, base64) or propose: true",
                ))
            }
            (None, true) => CandidateSource::Propose {
                options: self.proposer.to_options(),
                pose,
            },
            (Some(CandidateFiles::Shared(b)), false) => {
                CandidateSource::Given(vec![decode_candidates(
                    &b.0,
                    "candidates",
                    self.candidates_frame,
                    self.candidates_convention,
                    pose.as_ref(),
                )?])
            }
            (Some(CandidateFiles::PerTask(v)), false) => {
                if v.len() != self.tasks.len() {
                    return Err(field_error(
                        "candidates",
                        format!(
                            "{} candidate sets for {} tasks: give one set, or one per task",
                            v.len(),
                            self.tasks.len()
                        ),
                    ));
                }
                CandidateSource::Given(
                    v.iter()
                        .enumerate()
                        .map(|(i, b)| {
                            decode_candidates(
                                &b.0,
                                &format!("candidates[{i}]"),
                                self.candidates_frame,
                                self.candidates_convention,
                                pose.as_ref(),
                            )
                        })
                        .collect::<Result<_, _>>()?,
                )
            }
        };
        if let CandidateSource::Given(sets) = &candidates {
            for (i, s) in sets.iter().enumerate() {
                crate::matcher::check_candidates(s).map_err(|e| {
                    let field = if sets.len() == 1 {
                        "candidates".to_string()
                    } else {
                        format!("candidates[{i}]")
                    };
                    field_error(field, e)
                })?;
            }
        }
        Ok(DecodedPredict {
            frame: self.decode_frame()?,
            tasks: self.tasks.clone(),
            candidates,
            template,
            max_new_tokens: self.max_new_tokens,
            max_fallback_distance: self.max_fallback_distance,
        })
    }
}

/// A propose request, checked and decoded.
#[derive(Debug, Clone)]
pub struct DecodedPropose {
    pub cloud: PointCloud,
    pub pose: Option<WorldFromCamera>,
    pub mask: Option<Vec<bool>>,
    pub options: ProposeOptions,
}

impl ProposeRequest {
    pub fn decode(&self) -> Result<DecodedPropose, FieldError> {
        let depth = decode_depth(&self.depth.0, self.depth_scale, self.depth_8bit, "depth")?;
        let k = decode_intrinsics(&self.intrinsics, "intrinsics")?;
        let cloud = depth.to_cloud(&k);
        let mask = match &self.mask {
            None => None,
            Some(b) => {
                let img = RgbImage::decode(&b.0).map_err(|e| field_error("mask", e))?;
                let on_mask = cloud.points_on_mask(&img, (depth.width, depth.height));
                Some(on_mask.ok_or_else(|| {
                    field_error(
                        "mask",
                        format!(
                            "{}x{}, the depth image {}x{}",
                            img.width, img.height, depth.width, depth.height
                        ),
                    )
                })?)
            }
        };
        Ok(DecodedPropose {
            cloud,
            pose: self.camera_pose.as_ref().map(decode_pose).transpose()?,
            mask,
            options: self.proposer.to_options(),
        })
    }
}

/// `POST /v1/propose`'s answer: what `propose --json` prints, without the output file.
#[derive(Debug, Clone, Serialize)]
pub struct ProposeResponse<'a> {
    pub grasps: &'a [crate::Proposal],
    pub world_from_camera: [[f64; 4]; 4],
    pub points_used: usize,
    pub collisions_removed: usize,
    pub timings: ProposeTimings,
}

#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct ProposeTimings {
    pub queue_ms: f64,
    pub propose_ms: f64,
}

/// A plan request's depth cloud, when it gives one.
pub fn decode_plan_cloud(r: &PlanRequest) -> Result<Option<PointCloud>, FieldError> {
    match (&r.depth, &r.intrinsics) {
        (None, None) => Ok(None),
        (Some(_), None) => Err(field_error("intrinsics", "depth needs intrinsics")),
        (None, Some(_)) => Err(field_error("depth", "intrinsics without depth")),
        (Some(d), Some(k)) => {
            let depth = decode_depth(&d.0, r.depth_scale, false, "depth")?;
            Ok(Some(depth.to_cloud(&decode_intrinsics(k, "intrinsics")?)))
        }
    }
}
