//! `graspmolmo predict` (an RGB-D frame, tasks and candidate grasps to the chosen grasp) and
//! `graspmolmo demo` (the same on the sample scene built into the binary).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::ValueEnum;
use graspmolmo_data::RgbImage;
use graspmolmo_infer::{CandidateSource, InferError};

use super::propose::{self, ProposerArgs};
use super::{open_image, DtypeArg};

/// Exit code of `predict` when an answer holds no point (the `NoPoint` outcome).
pub const EXIT_NO_POINT: u8 = 3;

/// Exit code of `predict --server` when the server is busy (503; sysexits' EX_TEMPFAIL: retry).
pub const EXIT_BUSY: u8 = 75;

/// `graspmolmo predict`.
#[derive(clap::Args)]
pub struct PredictCmd {
    /// Hugging Face repo id (default allenai/GraspMolmo; found in the hub cache, HF_HUB_OFFLINE honoured) or a model folder.
    #[arg(long, default_value = graspmolmo_weights::hub::DEFAULT_REPO)]
    model: String,
    /// Revision of a hub model (branch, tag or commit).
    #[arg(long)]
    revision: Option<String>,
    #[command(flatten)]
    frame: FrameArgs,
    /// Candidate grasps, [K, 4, 4] .npy, camera frame, ACRONYM/Franka convention. Without it,
    /// the built-in Contact-GraspNet proposes them (see `graspmolmo fetch proposer`).
    #[arg(long)]
    grasps: Option<PathBuf>,
    /// Frame of --grasps: camera, or world (M2T2's default output; needs --camera-pose).
    #[arg(long, value_enum, default_value = "camera", requires = "grasps")]
    grasps_frame: GraspsFrame,
    /// Convention of --grasps: acronym (Franka hand, §1.1) or taskgrasp (x approach, origin 0.09 m along it).
    #[arg(long, value_enum, default_value = "acronym", requires = "grasps")]
    grasps_convention: GraspsConvention,
    /// The task ("pour me some tea"); repeat for several tasks about the same frame (one image encoding).
    #[arg(long, required = true)]
    task: Vec<String>,
    #[command(flatten)]
    predict: PredictArgs,
    #[command(flatten)]
    proposer: ProposerArgs,
    /// Send the inputs to a running `graspmolmo serve` (http://127.0.0.1:8080) instead of loading
    /// a model here; --model, --revision and --dtype are then the server's. Exit 75 when it is busy.
    #[arg(long)]
    server: Option<String>,
    /// Bearer token file of the server (default: $GRASPMOLMO_SERVER_TOKEN).
    #[arg(long, requires = "server")]
    server_token_file: Option<PathBuf>,
    /// How long to wait for the server's answer.
    #[arg(long, default_value = "300s", value_parser = super::serve::parse_duration, requires = "server")]
    server_timeout: std::time::Duration,
}

/// `graspmolmo demo`.
#[derive(clap::Args)]
pub struct DemoCmd {
    /// Hugging Face repo id or model folder (tests/fixtures/molmo-tiny-pointer works offline).
    #[arg(long, default_value = graspmolmo_weights::hub::DEFAULT_REPO)]
    model: String,
    #[arg(long)]
    revision: Option<String>,
    #[arg(long, default_value = "pour me some tea")]
    task: Vec<String>,
    #[command(flatten)]
    predict: PredictArgs,
    /// Propose the candidates with Contact-GraspNet instead of using the scene's stored grasps.
    #[arg(long)]
    propose: bool,
    #[command(flatten)]
    proposer: ProposerArgs,
}

impl PredictCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let PredictCmd {
            model,
            revision,
            frame,
            grasps,
            grasps_frame,
            grasps_convention,
            task,
            predict,
            proposer,
            server,
            server_token_file,
            server_timeout,
        } = self;
        if let Some(url) = server {
            return predict_remote(
                &url,
                server_token_file.as_deref(),
                server_timeout,
                &frame,
                grasps.as_deref(),
                grasps_frame,
                grasps_convention,
                &task,
                &predict,
                &proposer,
            );
        }
        use graspmolmo_data::Intrinsics;
        use graspmolmo_infer::proposer::{FileProposer, GraspConvention, ProposerScene};
        use graspmolmo_infer::GraspProposer;
        let rgb = open_image(&frame.rgb)?;
        let depth = super::open_depth(&frame.depth, frame.depth_scale, frame.depth_8bit)?;
        let k = Intrinsics::from_file(&frame.intrinsics).map_err(InferError::from)?;
        let candidates = match &grasps {
            Some(g) => {
                let world_from_camera = match grasps_frame {
                    GraspsFrame::Camera => None,
                    GraspsFrame::World => {
                        Some(
                            proposer
                                .camera_pose()?
                                .ok_or_else(|| InferError::Argument {
                                    what: "grasps-frame",
                                    why: "world-frame grasps need --camera-pose".into(),
                                })?,
                        )
                    }
                };
                let file = FileProposer {
                    grasps: g.clone(),
                    confidences: None,
                    world_from_camera,
                    convention: match grasps_convention {
                        GraspsConvention::Acronym => GraspConvention::Acronym,
                        GraspsConvention::Taskgrasp => GraspConvention::TaskGrasp,
                    },
                };
                let empty = graspmolmo_data::PointCloud::default();
                let proposals = file
                    .propose(&ProposerScene {
                        cloud: &empty,
                        world_from_camera: None,
                        mask: None,
                    })
                    .map_err(InferError::from)?;
                CandidateSource::Given(vec![proposals.into_iter().map(|p| p.pose).collect()])
            }
            None => CandidateSource::Propose {
                options: proposer.options(),
                pose: proposer.camera_pose()?,
            },
        };
        predict_and_report(
            &model,
            revision.as_deref(),
            &SceneFiles {
                rgb,
                depth,
                k,
                candidates,
                proposer,
            },
            &task,
            &predict,
        )
    }
}

impl DemoCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let DemoCmd {
            model,
            revision,
            task,
            predict,
            propose,
            proposer,
        } = self;
        let graspmolmo_data::sample_scene::SampleFrame {
            rgb,
            depth,
            intrinsics: k,
            grasps: candidates,
            world_from_camera,
        } = graspmolmo_data::sample_scene::SAMPLE_SCENE
            .decode()
            .map_err(InferError::from)?;
        let candidates = if propose {
            CandidateSource::Propose {
                options: proposer.options(),
                pose: Some(proposer.camera_pose()?.unwrap_or(world_from_camera)),
            }
        } else {
            CandidateSource::Given(vec![candidates])
        };
        let mut predict = predict;
        if predict.out.is_none() {
            predict.out = Some(PathBuf::from("graspmolmo-demo"));
        }
        let code = predict_and_report(
            &model,
            revision.as_deref(),
            &SceneFiles {
                rgb,
                depth,
                k,
                candidates,
                proposer,
            },
            &task,
            &predict,
        )?;
        if let Some(out) = &predict.out {
            eprintln!(
                "wrote {} and {}",
                out.join("prediction.json").display(),
                out.join("overlay.png").display()
            );
        }
        Ok(code)
    }
}

#[derive(clap::Args)]
pub struct FrameArgs {
    /// RGB image (PNG or JPEG).
    #[arg(long)]
    rgb: PathBuf,
    /// Depth image: 16-bit PNG or [H, W] .npy, same size as the RGB.
    #[arg(long)]
    depth: PathBuf,
    /// Metres per depth unit (0.001 for millimetre PNGs).
    #[arg(long, default_value_t = 0.001)]
    depth_scale: f64,
    /// {"fx","fy","cx","cy"} or {"K": 3x3} JSON.
    #[arg(long)]
    intrinsics: PathBuf,
    /// Accept an 8-bit depth PNG, its 0-255 values as raw depth units (refused otherwise).
    #[arg(long)]
    depth_8bit: bool,
}

#[derive(clap::Args)]
pub struct PredictArgs {
    /// Prompt template: graspmolmo (the original) or molmo-point (the paper's Molmo baseline).
    #[arg(long, default_value = "graspmolmo")]
    template: String,
    #[arg(long, default_value_t = 256)]
    max_new_tokens: usize,
    #[arg(long, value_enum, default_value = "auto")]
    dtype: DtypeArg,
    /// Drop candidates whose grasp point is a fallback farther than this (metres).
    #[arg(long)]
    max_fallback_distance: Option<f64>,
    /// Speculative decoding: n-gram drafts from the prompt and the earlier answers of this run's
    /// tasks, verified several tokens a pass (the same answer; docs/models.md).
    #[arg(long)]
    speculative: bool,
    /// Write prediction.json and overlay.png (overlay_<i>.png for further tasks) into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the whole prediction as JSON (an array with several tasks).
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum GraspsFrame {
    Camera,
    World,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum GraspsConvention {
    Acronym,
    Taskgrasp,
}

/// The inputs of one prediction run, as read from files or the built-in scene.
struct SceneFiles {
    rgb: RgbImage,
    depth: graspmolmo_data::DepthImage,
    k: graspmolmo_data::Intrinsics,
    candidates: CandidateSource,
    /// The proposer's flags, loaded when `candidates` asks for proposals.
    proposer: ProposerArgs,
}

/// Loads the model, runs the tasks, prints and writes the predictions; returns the exit code.
fn predict_and_report(
    model: &str,
    revision: Option<&str>,
    scene: &SceneFiles,
    tasks: &[String],
    args: &PredictArgs,
) -> anyhow::Result<u8> {
    use graspmolmo_data::{PromptTemplate, RgbdFrame};
    use graspmolmo_infer::{candidate_sets, FrameRef, GraspPredictor, PredictOptions};
    use graspmolmo_weights::hub::ModelSource;
    let SceneFiles {
        rgb,
        depth,
        k,
        candidates,
        proposer,
    } = scene;
    let template = PromptTemplate::parse(&args.template).ok_or_else(|| InferError::Argument {
        what: "template",
        why: format!("{:?} is not graspmolmo or molmo-point", args.template),
    })?;
    let frame = RgbdFrame::new(rgb.clone(), depth.clone(), *k).map_err(InferError::from)?;
    let cloud = frame.cloud();
    let mut proposer = match candidates {
        CandidateSource::Given(_) => None,
        CandidateSource::Propose { .. } => Some(proposer.load()?),
    };
    let (sets, run) = candidate_sets(
        candidates,
        proposer.as_mut(),
        &cloud,
        "try a lower --threshold or give --grasps",
    )?;
    let proposals = run.map(|r| r.proposals);
    let mut options = PredictOptions::with(
        template,
        Some(args.max_new_tokens),
        args.max_fallback_distance,
    );
    if args.speculative {
        options.generation.draft = Some(Default::default());
    }
    if let Some(out) = &args.out {
        if out.exists() && !out.is_dir() {
            return Err(InferError::Argument {
                what: "out",
                why: format!("{} exists and is not a folder", out.display()),
            }
            .into());
        }
    }
    let device = graspmolmo_model::default_device();
    let predictor = GraspPredictor::load(
        &ModelSource::parse(model, revision),
        args.dtype,
        &device,
        options,
    )?;
    let task_refs: Vec<&str> = tasks.iter().map(String::as_str).collect();
    let preds = predictor.predict_many(
        FrameRef {
            rgb,
            cloud: &cloud,
            intrinsics: k,
        },
        &task_refs,
        &[sets[0].as_slice()],
    )?;
    report(&preds, rgb, k, proposals.as_deref(), args)
}

/// Writes `--out` (prediction.json, overlays, proposals) and prints the predictions; returns
/// the exit code. `proposals`: the candidates Contact-GraspNet proposed here (drawn under the
/// match).
fn report(
    preds: &[graspmolmo_infer::Prediction],
    rgb: &RgbImage,
    k: &graspmolmo_data::Intrinsics,
    proposals: Option<&[graspmolmo_infer::Proposal]>,
    args: &PredictArgs,
) -> anyhow::Result<u8> {
    use graspmolmo_infer::Outcome;
    let gripper = graspmolmo_infer::matcher::MatchOptions::default().gripper;
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        if let Some(p) = proposals {
            propose::write_proposal_files(out, p)?;
        }
        let json = if preds.len() == 1 {
            serde_json::to_vec_pretty(&preds[0])?
        } else {
            serde_json::to_vec_pretty(preds)?
        };
        graspmolmo_weights::fsutil::write_atomic(&out.join("prediction.json"), &json)
            .map_err(InferError::from)?;
        let poses: Option<Vec<_>> = proposals.map(|props| props.iter().map(|p| p.pose).collect());
        for (i, p) in preds.iter().enumerate() {
            let drawn =
                graspmolmo_infer::draw::draw_prediction(rgb, k, p, poses.as_deref(), &gripper);
            let name = if i == 0 {
                "overlay.png".to_string()
            } else {
                format!("overlay_{i}.png")
            };
            graspmolmo_weights::fsutil::write_atomic(
                &out.join(name),
                &drawn.encode_png().map_err(InferError::from)?,
            )
            .map_err(InferError::from)?;
        }
    }
    for p in preds {
        if let Outcome::Chosen { warnings, .. } = &p.outcome {
            for w in warnings {
                eprintln!("warning ({}): {w}", p.task);
            }
        }
    }
    if args.json {
        if preds.len() == 1 {
            println!("{}", serde_json::to_string(&preds[0])?);
        } else {
            println!("{}", serde_json::to_string(preds)?);
        }
    } else {
        for p in preds {
            println!("task: {}", p.task);
            match &p.outcome {
                Outcome::Chosen { index, pose, .. } => {
                    if let Some(d) = &p.description {
                        println!("  description: {d}");
                    }
                    if let Some(pt) = &p.point {
                        let px = pt.pixel.unwrap_or([f64::NAN; 2]);
                        println!(
                            "  point: x={} y={} (pixel {:.1}, {:.1})",
                            pt.x, pt.y, px[0], px[1]
                        );
                    }
                    println!("  chosen grasp {index} (camera frame):");
                    for row in pose {
                        println!(
                            "    {:>10.6} {:>10.6} {:>10.6} {:>10.6}",
                            row[0], row[1], row[2], row[3]
                        );
                    }
                }
                Outcome::NoPoint { raw_text, reason } => {
                    println!("  no point: {reason}\n  answer: {raw_text:?}")
                }
            }
        }
    }
    Ok(if preds.iter().any(|p| p.chosen().is_none()) {
        EXIT_NO_POINT
    } else {
        0
    })
}

/// `predict --server`: the same inputs as a request to a running server, the same output.
#[allow(clippy::too_many_arguments)]
fn predict_remote(
    url: &str,
    token_file: Option<&Path>,
    timeout: std::time::Duration,
    frame: &FrameArgs,
    grasps: Option<&Path>,
    grasps_frame: GraspsFrame,
    grasps_convention: GraspsConvention,
    tasks: &[String],
    args: &PredictArgs,
    proposer: &ProposerArgs,
) -> anyhow::Result<u8> {
    use graspmolmo_infer::api::{self, Base64};
    use graspmolmo_infer::client::{Client, ClientError};
    let read = |p: &Path, what: &'static str| -> anyhow::Result<Vec<u8>> {
        Ok(std::fs::read(p).map_err(|e| InferError::Argument {
            what,
            why: format!("{}: {e}", p.display()),
        })?)
    };
    let token = match token_file {
        Some(p) => Some(
            String::from_utf8_lossy(&read(p, "server-token-file")?)
                .trim()
                .to_string(),
        ),
        None => std::env::var("GRASPMOLMO_SERVER_TOKEN").ok(),
    };
    // Read and checked here too: the overlays need them, and a bad file fails before sending.
    let rgb = open_image(&frame.rgb)?;
    let k = graspmolmo_data::Intrinsics::from_file(&frame.intrinsics).map_err(InferError::from)?;
    let intrinsics: serde_json::Value =
        serde_json::from_slice(&read(&frame.intrinsics, "intrinsics")?).map_err(|e| {
            InferError::Argument {
                what: "intrinsics",
                why: format!("{}: {e}", frame.intrinsics.display()),
            }
        })?;
    let o = &proposer;
    let req = api::PredictRequest {
        rgb: Base64(read(&frame.rgb, "rgb")?),
        depth: Base64(read(&frame.depth, "depth")?),
        depth_scale: frame.depth_scale,
        depth_8bit: frame.depth_8bit,
        intrinsics,
        tasks: tasks.to_vec(),
        candidates: grasps
            .map(|g| read(g, "grasps").map(|b| api::CandidateFiles::Shared(Base64(b))))
            .transpose()?,
        candidates_frame: match grasps_frame {
            GraspsFrame::Camera => api::CandidatesFrame::Camera,
            GraspsFrame::World => api::CandidatesFrame::World,
        },
        candidates_convention: match grasps_convention {
            GraspsConvention::Acronym => api::CandidatesConvention::Acronym,
            GraspsConvention::Taskgrasp => api::CandidatesConvention::Taskgrasp,
        },
        camera_pose: o.camera_pose()?.map(|p| p.m),
        propose: grasps.is_none(),
        proposer: o.request_options(),
        template: Some(args.template.clone()),
        max_new_tokens: Some(args.max_new_tokens),
        max_fallback_distance: args.max_fallback_distance,
    };
    let client = Client::new(url, token, timeout).map_err(|e| InferError::Argument {
        what: "server",
        why: e.to_string(),
    })?;
    match client.predict(&req) {
        Ok(preds) => report(&preds, &rgb, &k, None, args),
        Err(e @ ClientError::Busy { .. }) => {
            eprintln!("error: {e}");
            Ok(EXIT_BUSY)
        }
        Err(e) if e.is_bad_input() => Err(InferError::Argument {
            what: "request",
            why: e.to_string(),
        }
        .into()),
        Err(e) => Err(e.into()),
    }
}
