//! The robot side of the CLI: `graspmolmo execute` (a prediction to a checked grasp plan, run on
//! an arm, logged to MCAP), `graspmolmo robot fk|ik` and `graspmolmo bench robot`.

use std::path::{Path, PathBuf};

use graspmolmo_data::RgbImage;
use graspmolmo_infer::InferError;
use graspmolmo_robot::calibration::{isometry, matrix, HandEye};
use graspmolmo_robot::execute::{execute_plan, EpisodeFrame, ExecuteFailure, Executed};
use graspmolmo_robot::fr3::{
    flange_from_hand, hand_from_tcp, Fr3, JointLimits, Joints, DOF, READY,
};
use graspmolmo_robot::grasp::plan_camera_grasp;
use graspmolmo_robot::log::EpisodeLog;
use graspmolmo_robot::plan::{plan_grasp, plan_move, GripperCommand, PlanConfig};
use graspmolmo_robot::sim::SimRobot;
use graspmolmo_robot::{Robot, RobotError};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

/// Exit code of `execute` when the plan is refused by a safety check (nothing moved).
pub const EXIT_REFUSED: u8 = 4;

/// Exit code of `execute` when everything ran but the hand closed on nothing.
pub const EXIT_EMPTY_GRASP: u8 = 3;

/// Exit code when the robot stopped a motion (a reflex, or the connection failed); run
/// `graspmolmo robot recover` before the next motion. The executor never retries on its own.
pub const EXIT_FAULT: u8 = 5;

/// Which arm to drive and how to reach it.
#[derive(clap::Args, Clone)]
pub struct BackendArgs {
    /// Backend: sim (the kinematic simulation) or fr3 (a Franka FR3 over FCI, or a server
    /// speaking its protocol, such as franka-sim).
    #[arg(long, default_value = "sim")]
    pub robot: String,
    /// Address of the FR3's control box (with --robot fr3).
    #[arg(long)]
    pub host: Option<String>,
    /// enforce (real-time scheduling on a PREEMPT_RT kernel, as the real arm needs) or ignore
    /// (a simulator or a bench).
    #[arg(long, default_value = "enforce")]
    pub realtime: String,
    /// Safety profile JSON: collision thresholds, joint and Cartesian impedances, gripper speed
    /// and force (conservative defaults: the robot stops on 20 Nm / 20 N of unexpected load).
    #[arg(long)]
    pub safety: Option<PathBuf>,
    /// FCI version: auto (FR3 v10, falling back to FER v5), 10 or 5.
    #[arg(long, default_value = "auto")]
    pub fci_version: String,
}

impl BackendArgs {
    pub fn is_sim(&self) -> bool {
        self.robot == "sim"
    }

    /// Checks the flags without connecting.
    pub fn check(&self) -> anyhow::Result<()> {
        match self.robot.as_str() {
            "sim" => Ok(()),
            "fr3" if self.host.is_some() => Ok(()),
            "fr3" => Err(arg(
                "host",
                "--robot fr3 needs --host ADDR (the control box)".into(),
            )),
            other => Err(arg("robot", format!("{other:?} is not sim or fr3"))),
        }
    }

    pub fn describe(&self) -> String {
        match (&self.host, self.is_sim()) {
            (Some(h), false) => format!("the FR3 at {h}"),
            _ => "the simulated FR3".into(),
        }
    }

    /// The backend, connected (a real arm: version checked, safety profile applied).
    pub fn connect(&self, arm: &Fr3, gripper: bool) -> anyhow::Result<Box<dyn Robot>> {
        self.check()?;
        if self.is_sim() {
            return Ok(Box::new(SimRobot::new(arm.clone(), READY)));
        }
        connect_fr3(self, gripper)
    }
}

#[cfg(feature = "fr3")]
fn connect_fr3(b: &BackendArgs, gripper: bool) -> anyhow::Result<Box<dyn Robot>> {
    use graspmolmo_robot::fci::{FciVersion, Fr3Robot, Realtime, SafetyProfile};
    let realtime = match b.realtime.as_str() {
        "enforce" => Realtime::Enforce,
        "ignore" => Realtime::Ignore,
        other => {
            return Err(arg(
                "realtime",
                format!("{other:?} is not enforce or ignore"),
            ))
        }
    };
    let version = match b.fci_version.as_str() {
        "auto" => FciVersion::Auto,
        "10" | "v10" | "fr3" => FciVersion::Fr3,
        "5" | "v5" | "fer" => FciVersion::Fer,
        other => {
            return Err(arg(
                "fci-version",
                format!("{other:?} is not auto, 10 or 5"),
            ))
        }
    };
    let profile = match &b.safety {
        Some(p) => SafetyProfile::from_file(p).map_err(robot_err)?,
        None => SafetyProfile::default(),
    };
    let host = b.host.clone().unwrap_or_default();
    let r = Fr3Robot::connect(&host, version, realtime, profile, gripper).map_err(robot_err)?;
    tracing::info!("connected to {host}: FCI version {}", r.server_version());
    Ok(Box::new(r))
}

#[cfg(not(feature = "fr3"))]
fn connect_fr3(_: &BackendArgs, _: bool) -> anyhow::Result<Box<dyn Robot>> {
    Err(arg(
        "robot",
        "this build has no FR3 backend (feature fr3)".into(),
    ))
}

use super::bad_arg as arg;

fn robot_err(e: RobotError) -> anyhow::Error {
    match e {
        RobotError::Input { what, why } => arg(what, why),
        RobotError::Version(why) => arg("fci-version", why),
        RobotError::Log { path, why } => arg("log", format!("{}: {why}", path.display())),
        other => anyhow::Error::new(other),
    }
}

/// `q1,..,q7` in radians.
fn parse_joints(s: &str) -> Result<Joints, String> {
    let v = super::parse_numbers(s)?;
    if v.len() != DOF {
        return Err(format!(
            "expected {DOF} joint angles (rad), got {}",
            v.len()
        ));
    }
    Ok(std::array::from_fn(|i| v[i]))
}

fn arm(limits: Option<&Path>) -> anyhow::Result<Fr3> {
    Ok(Fr3 {
        limits: match limits {
            Some(p) => JointLimits::from_file(p).map_err(robot_err)?,
            None => JointLimits::fr3(),
        },
    })
}

/// `graspmolmo robot fk`.
fn run_fk(joints: &Joints, limits: Option<&Path>, json: bool) -> anyhow::Result<u8> {
    let a = arm(limits)?;
    if !a.limits.within(joints, 0.0) {
        return Err(arg(
            "joints",
            format!("{joints:?} are outside the joint limits"),
        ));
    }
    let flange = a.flange(joints);
    let tcp = a.tcp(joints);
    if json {
        println!(
            "{}",
            serde_json::json!({"joints": joints, "flange": matrix(&flange), "tcp": matrix(&tcp)})
        );
    } else {
        for (name, t) in [("flange (fr3_link8)", flange), ("hand TCP", tcp)] {
            println!("{name}, base frame (m):");
            for row in matrix(&t) {
                println!(
                    "  {:>10.6} {:>10.6} {:>10.6} {:>10.6}",
                    row[0], row[1], row[2], row[3]
                );
            }
        }
    }
    Ok(0)
}

/// A pose from a 4x4 JSON file or `x,y,z,qx,qy,qz,qw` (of the hand TCP).
fn parse_pose(s: &str) -> anyhow::Result<Isometry3<f64>> {
    let p = Path::new(s);
    if p.is_file() {
        let text =
            std::fs::read_to_string(p).map_err(|e| arg("pose", format!("{}: {e}", p.display())))?;
        let m: [[f64; 4]; 4] = serde_json::from_str(&text).map_err(|e| {
            arg(
                "pose",
                format!("{}: expected a 4x4 row-major matrix: {e}", p.display()),
            )
        })?;
        return isometry(&m, "pose").map_err(robot_err);
    }
    let v = super::parse_numbers(s).map_err(|e| {
        arg(
            "pose",
            format!("{s:?} is neither a file nor x,y,z,qx,qy,qz,qw: {e}"),
        )
    })?;
    if v.len() != 7 {
        return Err(arg(
            "pose",
            format!("expected 7 numbers x,y,z,qx,qy,qz,qw, got {s:?}"),
        ));
    }
    let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
    if (q.norm() - 1.0).abs() > 1e-3 {
        return Err(arg(
            "pose",
            format!("the quaternion has norm {:.4}, not 1", q.norm()),
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// `graspmolmo robot ik`.
fn run_ik(
    pose: &str,
    seed: Option<&Joints>,
    limits: Option<&Path>,
    json: bool,
) -> anyhow::Result<u8> {
    let a = arm(limits)?;
    let tcp = parse_pose(pose)?;
    let flange = tcp * (flange_from_hand() * hand_from_tcp()).inverse();
    let sol = a.ik(&flange, seed.unwrap_or(&READY)).map_err(robot_err)?;
    if json {
        println!(
            "{}",
            serde_json::json!({"joints": sol.joints, "position_error_m": sol.position_error,
                "rotation_error_rad": sol.rotation_error, "flange": matrix(&a.flange(&sol.joints)), "tcp": matrix(&a.tcp(&sol.joints))})
        );
    } else {
        let q: Vec<String> = sol.joints.iter().map(|v| format!("{v:.6}")).collect();
        println!("{}", q.join(","));
        eprintln!(
            "residual {:.3} mm, {:.4} deg",
            sol.position_error * 1e3,
            sol.rotation_error.to_degrees()
        );
    }
    Ok(0)
}

/// The chosen camera-frame grasp of a `predict --json` / `prediction.json` (first task of a list).
fn chosen_grasp(path: &Path) -> anyhow::Result<Isometry3<f64>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| arg("prediction", format!("{}: {e}", path.display())))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| arg("prediction", format!("{}: {e}", path.display())))?;
    Ok(graspmolmo_infer::grasp_plan::chosen_grasp(
        &v,
        &path.display().to_string(),
    )?)
}

/// `graspmolmo execute`: a prediction's chosen grasp, run on a Franka FR3.
#[derive(clap::Args)]
pub struct ExecuteArgs {
    /// prediction.json of `graspmolmo predict --out` (or its --json output).
    #[arg(long)]
    pub prediction: PathBuf,
    /// Hand-eye calibration JSON: {"type": "eye_to_hand", "base_from_camera": 4x4} or {"type": "eye_in_hand", "flange_from_camera": 4x4, "capture_joints": [7]}.
    #[arg(long)]
    pub calibration: PathBuf,
    #[command(flatten)]
    pub backend: BackendArgs,
    /// Plan and check only (on a real arm: read its joints, move nothing).
    #[arg(long)]
    pub dry_run: bool,
    /// Move a real arm without asking.
    #[arg(long)]
    pub yes: bool,
    /// Write the episode to this MCAP file (its folder must exist).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// The frame's RGB (logged).
    #[arg(long)]
    pub rgb: Option<PathBuf>,
    /// The frame's depth (collision checks against its cloud; logged).
    #[command(flatten)]
    pub frame: super::DepthArgs,
    /// Joint limits JSON overriding the FR3 datasheet table.
    #[arg(long)]
    pub limits: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// `graspmolmo robot`: FR3 kinematics.
#[derive(clap::Subcommand)]
pub enum RobotCommand {
    /// Flange and hand-TCP poses (base frame, metres; JSON: 4x4 row-major) of a joint configuration.
    Fk {
        /// q1,..,q7 in radians (negative values as they are: --joints -0.1,-0.78,0,-2.35,0,1.57,0.78).
        #[arg(long, value_parser = parse_joints, allow_hyphen_values = true)]
        joints: Joints,
        #[arg(long)]
        limits: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Joints reaching a hand-TCP pose (4x4 JSON file, or x,y,z,qx,qy,qz,qw in the base frame).
    Ik {
        #[arg(long, allow_hyphen_values = true)]
        pose: String,
        /// Start of the search; the solution keeps this elbow when it can (default: the ready pose).
        #[arg(long, value_parser = parse_joints, allow_hyphen_values = true)]
        seed: Option<Joints>,
        #[arg(long)]
        limits: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The measured state of an arm: joints q, flange pose (base frame), robot mode, active error
    /// flags and the hand's width. Nothing moves.
    State {
        #[command(flatten)]
        backend: BackendArgs,
        #[arg(long)]
        limits: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Moves the arm to the ready pose along a checked jerk-limited joint trajectory from its
    /// measured joints (asks first unless --yes).
    Home {
        #[command(flatten)]
        backend: BackendArgs,
        #[arg(long)]
        limits: Option<PathBuf>,
        /// Move without asking.
        #[arg(long)]
        yes: bool,
        #[arg(long)]
        json: bool,
    },
    /// The Franka Hand: home (calibrate the width range), open, move to --width, or grasp
    /// (--width of the object, default: anything between the fingers).
    Gripper {
        #[command(flatten)]
        backend: BackendArgs,
        #[arg(value_enum)]
        action: GripperAction,
        /// Finger opening (m) for move; object width for grasp.
        #[arg(long)]
        width: Option<f64>,
        /// Move the fingers without asking.
        #[arg(long)]
        yes: bool,
        #[arg(long)]
        json: bool,
    },
    /// Acknowledges a reflex or fault (libfranka's automatic error recovery); nothing moves.
    Recover {
        #[command(flatten)]
        backend: BackendArgs,
        #[arg(long)]
        json: bool,
    },
}

/// What `graspmolmo robot gripper` does.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum GripperAction {
    Home,
    Open,
    Move,
    Grasp,
}

impl RobotCommand {
    pub fn run(self) -> anyhow::Result<u8> {
        match self {
            RobotCommand::Fk {
                joints,
                limits,
                json,
            } => run_fk(&joints, limits.as_deref(), json),
            RobotCommand::Ik {
                pose,
                seed,
                limits,
                json,
            } => run_ik(&pose, seed.as_ref(), limits.as_deref(), json),
            RobotCommand::State {
                backend,
                limits,
                json,
            } => run_state(&backend, limits.as_deref(), json),
            RobotCommand::Home {
                backend,
                limits,
                yes,
                json,
            } => run_home(&backend, limits.as_deref(), yes, json),
            RobotCommand::Gripper {
                backend,
                action,
                width,
                yes,
                json,
            } => run_gripper(&backend, action, width, yes, json),
            RobotCommand::Recover { backend, json } => {
                let mut r = backend.connect(&Fr3::default(), false)?;
                r.recover().map_err(robot_err)?;
                let st = r.state().map_err(robot_err)?;
                if json {
                    println!(
                        "{}",
                        serde_json::json!({"status": "recovered", "mode": st.mode, "errors": st.errors})
                    );
                } else {
                    println!("{}: errors cleared (mode {})", backend.describe(), st.mode);
                }
                Ok(0)
            }
        }
    }
}

/// `graspmolmo robot state`.
fn run_state(b: &BackendArgs, limits: Option<&Path>, json: bool) -> anyhow::Result<u8> {
    let a = arm(limits)?;
    let mut r = b.connect(&a, true)?;
    let st = r.state().map_err(robot_err)?;
    let flange = a.flange(&st.joints);
    if json {
        println!(
            "{}",
            serde_json::json!({"robot": b.describe(), "q": st.joints, "dq": st.velocities,
                "flange": matrix(&flange), "tcp": matrix(&a.tcp(&st.joints)), "mode": st.mode,
                "errors": st.errors, "gripper_width_m": finite(st.gripper_width)})
        );
    } else {
        let q: Vec<String> = st.joints.iter().map(|v| format!("{v:.4}")).collect();
        let p = flange.translation.vector;
        println!("{}: mode {}", b.describe(), st.mode);
        println!("  q (rad): {}", q.join(","));
        println!(
            "  flange (m): {:.4} {:.4} {:.4}, {:.4} rad from identity",
            p.x,
            p.y,
            p.z,
            flange.rotation.angle()
        );
        println!(
            "  errors: {}",
            if st.errors.is_empty() {
                "none".to_string()
            } else {
                st.errors.join(", ")
            }
        );
        if st.gripper_width.is_finite() {
            println!("  hand width (m): {:.4}", st.gripper_width);
        }
    }
    Ok(0)
}

/// NaN (no hand) as JSON null.
fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// `graspmolmo robot home`.
fn run_home(b: &BackendArgs, limits: Option<&Path>, yes: bool, json: bool) -> anyhow::Result<u8> {
    let a = arm(limits)?;
    let mut r = b.connect(&a, false)?;
    let q0 = r.state().map_err(robot_err)?.commanded;
    let off = (0..DOF)
        .map(|j| (q0[j] - READY[j]).abs())
        .fold(0.0, f64::max);
    let mut duration = 0.0;
    if off > 1e-4 {
        let t = plan_move(&a, &q0, &READY, &PlanConfig::default()).map_err(robot_err)?;
        duration = t.duration();
        if !b.is_sim() {
            eprintln!(
                "plan for {}: {duration:.2} s to the ready pose from {q0:?}",
                b.describe()
            );
            confirm(yes, "move to the ready pose")?;
        }
        r.execute(&t, &mut |_| {}).map_err(robot_err)?;
    }
    let q = r.state().map_err(robot_err)?.joints;
    if json {
        println!(
            "{}",
            serde_json::json!({"status": "home", "q": q, "moved_s": duration})
        );
    } else {
        println!(
            "{} is at the ready pose ({duration:.2} s of motion)",
            b.describe()
        );
    }
    Ok(0)
}

/// `graspmolmo robot gripper`.
fn run_gripper(
    b: &BackendArgs,
    action: GripperAction,
    width: Option<f64>,
    yes: bool,
    json: bool,
) -> anyhow::Result<u8> {
    let cfg = PlanConfig::default();
    let command = match (action, width) {
        (GripperAction::Home, _) => None,
        (GripperAction::Open, _) => Some(GripperCommand::Move {
            width: cfg.open_width,
            speed: cfg.grasp_speed,
        }),
        (GripperAction::Move, Some(w)) => Some(GripperCommand::Move {
            width: w,
            speed: cfg.grasp_speed,
        }),
        (GripperAction::Move, None) => {
            return Err(arg("width", "gripper move needs --width (m)".into()))
        }
        (GripperAction::Grasp, w) => Some(GripperCommand::Grasp {
            width: w.unwrap_or(0.0),
            speed: cfg.grasp_speed,
            force: cfg.grasp_force,
        }),
    };
    let mut r = b.connect(&Fr3::default(), true)?;
    if !b.is_sim() {
        confirm(yes, "move the fingers")?;
    }
    let ok = match &command {
        None => r.home_gripper().map(|()| true),
        Some(c) => r.gripper(c),
    }
    .map_err(robot_err)?;
    let width = r.state().map_err(robot_err)?.gripper_width;
    let grasped = matches!(action, GripperAction::Grasp).then_some(ok);
    if json {
        println!(
            "{}",
            serde_json::json!({"status": "done", "ok": ok, "grasped": grasped, "width_m": finite(width)})
        );
    } else {
        println!(
            "{}: width {:.4} m{}",
            b.describe(),
            width,
            match grasped {
                Some(true) => ", object grasped",
                Some(false) => ", nothing grasped",
                None => "",
            }
        );
    }
    Ok(if grasped == Some(false) {
        EXIT_EMPTY_GRASP
    } else {
        0
    })
}

/// `graspmolmo execute`: every check runs before anything moves or any file is written; on a
/// real arm the plan starts at the measured joints and needs `--yes` (or a typed `yes`).
pub fn run_execute(a: &ExecuteArgs) -> anyhow::Result<u8> {
    a.backend.check()?;
    if let Some(log) = &a.log {
        let dir = log
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        if !dir.is_dir() {
            return Err(arg(
                "log",
                format!("folder {} does not exist", dir.display()),
            ));
        }
    }
    let fr3 = arm(a.limits.as_deref())?;
    let camera_from_grasp = chosen_grasp(&a.prediction)?;
    let hand_eye = HandEye::from_file(&a.calibration).map_err(robot_err)?;
    let (k, depth) = a.frame.load()?;
    let rgb = a
        .rgb
        .as_deref()
        .map(RgbImage::open)
        .transpose()
        .map_err(InferError::from)?;
    let mut robot = a.backend.connect(&fr3, true)?;
    // Plans start where the controller holds the arm (q_d), not at the sagging measured q.
    let start = robot.state().map_err(robot_err)?.commanded;
    let cloud_camera = match (&depth, &k) {
        (Some(d), Some(k)) => Some(d.to_cloud(k)),
        _ => None,
    };
    let cfg = PlanConfig::default();
    let planned = match plan_camera_grasp(
        &fr3,
        &start,
        &camera_from_grasp,
        &hand_eye,
        cloud_camera.as_ref(),
        &cfg,
    ) {
        Ok(p) => p,
        Err(e @ (RobotError::Refused(_) | RobotError::Unreachable { .. })) => {
            eprintln!("error: {e}\nnothing was moved");
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({"status": "refused", "reason": e.to_string()})
                );
            }
            return Ok(EXIT_REFUSED);
        }
        Err(e) => return Err(robot_err(e)),
    };
    let summary = planned.steps_summary();
    let plan = &planned.plan;
    if a.dry_run {
        if a.json {
            println!("{}", planned.dry_run_json());
        } else {
            println!(
                "plan OK (dry run, nothing moved): {:.2} s of motion from {:?}",
                plan.duration(),
                start
            );
            for s in &summary {
                println!("  {s}");
            }
        }
        return Ok(0);
    }
    if !a.backend.is_sim() {
        eprintln!(
            "plan for {}: {:.2} s of motion, {} steps, from {:?}",
            a.backend.describe(),
            plan.duration(),
            plan.steps.len(),
            start
        );
        for s in &summary {
            eprintln!("  {s}");
        }
        confirm(a.yes, "execute this plan")?;
    }
    let log = a
        .log
        .as_deref()
        .map(EpisodeLog::create)
        .transpose()
        .map_err(robot_err)?;
    let frame = EpisodeFrame {
        rgb: rgb.as_ref(),
        depth: depth.as_ref(),
    };
    let done = match execute_plan(robot.as_mut(), &fr3, &planned, log, frame) {
        Ok(done) => done,
        Err(f) if !f.moved => return Err(robot_err(f.error)),
        Err(f) => {
            let ExecuteFailure {
                error: e,
                moves,
                robot_errors,
                ..
            } = *f;
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({"status": "fault", "error": e.to_string(), "moves": moves,
                        "robot_errors": robot_errors})
                );
            }
            if matches!(e, RobotError::Fault(_) | RobotError::Communication(_)) {
                eprintln!("error: {e}\nthe motion stopped; run `graspmolmo robot recover` before the next one");
                return Ok(EXIT_FAULT);
            }
            return Err(robot_err(e));
        }
    };
    let Executed {
        moves,
        grasped,
        duration_s,
        final_joints,
        log: written,
    } = done;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"status": "executed", "steps": summary, "moves": moves,
            "duration_s": duration_s, "final_joints": final_joints, "grasped": grasped, "log": written})
        );
    } else {
        println!(
            "executed on {}: {:.2} s, object {}{}",
            a.backend.describe(),
            duration_s,
            if grasped {
                "grasped"
            } else {
                "not grasped (empty grasp)"
            },
            written.map_or(String::new(), |p| format!("; log {}", p.display()))
        );
    }
    Ok(if grasped { 0 } else { EXIT_EMPTY_GRASP })
}

/// Asks before the arm moves: `--yes`, or `yes` typed on a terminal; refused otherwise.
fn confirm(yes: bool, what: &str) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    if yes {
        return Ok(());
    }
    if !std::io::stdin().is_terminal() {
        return Err(arg(
            "yes",
            format!("the arm would move: pass --yes to {what} (stdin is not a terminal to ask on)"),
        ));
    }
    eprint!("{what}? The arm will move. Type yes to continue: ");
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    if line.trim() == "yes" {
        Ok(())
    } else {
        Err(arg("yes", "not confirmed; nothing moved".into()))
    }
}

/// `graspmolmo bench robot`: IK throughput on random reachable poses (seeded near the answer, as
/// a planner does) and the time to plan and check one grasp with a large scene cloud.
pub fn run_bench(
    cloud_points: usize,
    ik_solves: usize,
    runs: usize,
    json: bool,
) -> anyhow::Result<u8> {
    use std::time::Instant;
    let arm = Fr3::default();
    let mut rng = graspmolmo_robot::SplitMix(1);
    let targets: Vec<(Isometry3<f64>, Joints)> = (0..ik_solves.max(1))
        .map(|_| {
            let q: Joints = std::array::from_fn(|i| {
                let (lo, hi) = (
                    arm.limits.position_min[i] + 0.05,
                    arm.limits.position_max[i] - 0.05,
                );
                lo + (hi - lo) * rng.next_f64()
            });
            let seed: Joints = std::array::from_fn(|i| q[i] + 0.1 * (rng.next_f64() - 0.5));
            (arm.flange(&q), seed)
        })
        .collect();
    let t = Instant::now();
    let mut failed = 0;
    for (target, seed) in &targets {
        let mut s = *seed;
        arm.limits.clamp(&mut s, 0.0);
        if arm.ik(target, &s).is_err() {
            failed += 1;
        }
    }
    let ik_per_s = targets.len() as f64 / t.elapsed().as_secs_f64();
    // A table top of points around the grasp (base frame), and a top-down grasp above it.
    let side = (cloud_points as f64).sqrt().ceil() as usize;
    let cloud: Vec<[f64; 3]> = (0..cloud_points)
        .map(|i| {
            [
                0.2 + 0.6 * (i % side) as f64 / side as f64,
                -0.4 + 0.8 * (i / side) as f64 / side as f64,
                0.0,
            ]
        })
        .collect();
    let down = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI);
    let grasp = Isometry3::from_parts(Translation3::new(0.5, 0.05, 0.05 + 0.1034), down);
    let mut times = Vec::new();
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        plan_grasp(&arm, &READY, &grasp, Some(&cloud), &PlanConfig::default())
            .map_err(robot_err)?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let plan_s = times[times.len() / 2];
    if json {
        println!(
            "{}",
            serde_json::json!({"ik_solves_per_s": ik_per_s, "ik_failures": failed, "ik_solves": targets.len(),
            "cloud_points": cloud_points, "plan_s": plan_s})
        );
    } else {
        println!("| measure | value |");
        println!("|---|---|");
        println!("| IK solves/s (random reachable poses, seed within 0.05 rad) | {ik_per_s:.0} ({failed} of {} failed) |", targets.len());
        println!("| plan + checks for one grasp, {cloud_points}-point cloud (median of {runs}) | {:.1} ms |", plan_s * 1e3);
    }
    Ok(0)
}
