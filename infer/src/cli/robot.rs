//! The robot side of the CLI: `graspmolmo execute` (a prediction to a checked grasp plan, run on
//! an arm, logged to MCAP), `graspmolmo robot fk|ik` and `graspmolmo bench robot`.

use std::path::{Path, PathBuf};

use graspmolmo_data::RgbImage;
use graspmolmo_infer::InferError;
use graspmolmo_robot::calibration::{isometry, matrix, HandEye};
use graspmolmo_robot::fr3::{
    flange_from_hand, hand_from_tcp, Fr3, JointLimits, Joints, DOF, READY,
};
use graspmolmo_robot::log::EpisodeLog;
use graspmolmo_robot::plan::{plan_grasp, GripperCommand, PlanConfig, Step};
use graspmolmo_robot::sim::{Robot, SimRobot};
use graspmolmo_robot::RobotError;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

/// Exit code of `execute` when the plan is refused by a safety check (nothing moved).
pub const EXIT_REFUSED: u8 = 4;

use super::bad_arg as arg;

fn robot_err(e: RobotError) -> anyhow::Error {
    match e {
        RobotError::Input { what, why } => arg(what, why),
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
    let p = if v.is_array() { &v[0] } else { &v };
    let outcome = &p["outcome"];
    if outcome["status"].as_str() != Some("chosen") {
        return Err(arg(
            "prediction",
            format!(
                "{} has no chosen grasp (outcome {}): nothing to execute",
                path.display(),
                outcome["status"].as_str().unwrap_or("missing")
            ),
        ));
    }
    let m: [[f64; 4]; 4] = serde_json::from_value(outcome["pose"].clone()).map_err(|e| {
        arg(
            "prediction",
            format!("{}: outcome.pose is not a 4x4 matrix: {e}", path.display()),
        )
    })?;
    isometry(&m, "chosen grasp pose")
        .map_err(|e| arg("prediction", format!("{}: {e}", path.display())))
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
    /// Execution backend: sim (the real FR3 backend comes later).
    #[arg(long, default_value = "sim")]
    pub robot: String,
    /// Plan and check only.
    #[arg(long)]
    pub dry_run: bool,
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
        }
    }
}

/// `graspmolmo execute`: every check runs before anything moves or any file is written.
pub fn run_execute(a: &ExecuteArgs) -> anyhow::Result<u8> {
    if a.robot != "sim" {
        return Err(arg(
            "robot",
            format!(
                "{:?}: only `sim` is available (the real FR3 backend is not built yet)",
                a.robot
            ),
        ));
    }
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
    let base_from_camera = hand_eye.base_from_camera(&fr3);
    let base_from_grasp = base_from_camera * camera_from_grasp;
    let (k, depth) = a.frame.load()?;
    let rgb = a
        .rgb
        .as_deref()
        .map(RgbImage::open)
        .transpose()
        .map_err(InferError::from)?;
    let cloud_base: Option<Vec<[f64; 3]>> = match (&depth, &k) {
        (Some(d), Some(k)) => Some(
            d.to_cloud(k)
                .points
                .iter()
                .map(|p| {
                    let q = base_from_camera * nalgebra::Point3::new(p[0], p[1], p[2]);
                    [q.x, q.y, q.z]
                })
                .collect(),
        ),
        _ => None,
    };
    let cfg = PlanConfig::default();
    let plan = match plan_grasp(&fr3, &READY, &base_from_grasp, cloud_base.as_deref(), &cfg) {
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
    let summary: Vec<serde_json::Value> = plan
        .steps
        .iter()
        .map(|s| match s {
            Step::Move { name, trajectory } => serde_json::json!({"move": name, "duration_s": trajectory.duration(), "samples": trajectory.positions.len()}),
            Step::Gripper(c) => serde_json::to_value(c).unwrap_or_default(),
        })
        .collect();
    if a.dry_run {
        if a.json {
            println!(
                "{}",
                serde_json::json!({"status": "planned", "dry_run": true, "steps": summary,
                "base_from_grasp": matrix(&base_from_grasp), "grasp_joints": plan.grasp})
            );
        } else {
            println!(
                "plan OK (dry run, nothing moved): {:.2} s of motion",
                plan.duration()
            );
            for s in &summary {
                println!("  {s}");
            }
        }
        return Ok(0);
    }
    let mut robot = SimRobot::new(fr3.clone(), READY);
    let mut log = a
        .log
        .as_deref()
        .map(EpisodeLog::create)
        .transpose()
        .map_err(robot_err)?;
    if let Some(l) = log.as_mut() {
        if let Some(img) = &rgb {
            l.rgb(0, "camera", img).map_err(robot_err)?;
        }
        if let Some(d) = &depth {
            l.depth(0, "camera", d.width, d.height, &d.data)
                .map_err(robot_err)?;
        }
        if let Some(c) = &cloud_base {
            l.cloud(0, "base", c).map_err(robot_err)?;
        }
        l.transform(0, "base", "camera", &base_from_camera)
            .map_err(robot_err)?;
        l.grasps(0, "base", &[base_from_grasp], Some(0))
            .map_err(robot_err)?;
        l.event(0, 2, "plan checked; executing")
            .map_err(robot_err)?;
    }
    let mut result: Result<(), RobotError> = Ok(());
    let mut grasped = false;
    for step in &plan.steps {
        let now = (robot.state().time * 1e9) as u64;
        match step {
            Step::Move { name, trajectory } => {
                if let Some(l) = log.as_mut() {
                    let _ = l.event(now, 2, &format!("move: {name}"));
                }
                let mut tick = 0usize;
                let mut err = None;
                let mut observer = |s: &graspmolmo_robot::sim::RobotState| {
                    if let Some(l) = log.as_mut() {
                        let t = (s.time * 1e9) as u64;
                        if let Err(e) = l.joints(t, s) {
                            err = Some(e);
                        }
                        if tick.is_multiple_of(10) {
                            let _ = l.transform(t, "base", "tcp", &fr3.tcp(&s.joints));
                        }
                    }
                    tick += 1;
                };
                let r = robot.execute(trajectory, &mut observer);
                if let Some(e) = err {
                    result = Err(e);
                    break;
                }
                if let Err(e) = r {
                    result = Err(e);
                    break;
                }
            }
            Step::Gripper(c) => {
                let ok = robot.gripper(c).map_err(robot_err)?;
                if matches!(c, GripperCommand::Grasp { .. }) {
                    grasped = ok;
                }
                if let Some(l) = log.as_mut() {
                    let name = match c {
                        GripperCommand::Move { .. } => "move",
                        GripperCommand::Grasp { .. } => "grasp",
                    };
                    l.gripper(now, robot.state().gripper_width, name, grasped)
                        .map_err(robot_err)?;
                }
            }
        }
    }
    if let Err(e) = result {
        robot.stop();
        drop(log); // unfinished: removed
        return Err(anyhow::Error::new(e));
    }
    let written: Option<PathBuf> = match log {
        Some(mut l) => {
            let end = (robot.state().time * 1e9) as u64;
            l.event(end, 2, "done").map_err(robot_err)?;
            Some(l.finish().map_err(robot_err)?)
        }
        None => None,
    };
    let st = robot.state();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"status": "executed", "steps": summary, "duration_s": st.time,
            "final_joints": st.joints, "grasped": grasped, "log": written})
        );
    } else {
        println!(
            "executed on the simulated FR3: {:.2} s, object {}{}",
            st.time,
            if grasped { "grasped" } else { "not grasped" },
            written.map_or(String::new(), |p| format!("; log {}", p.display()))
        );
    }
    Ok(0)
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
