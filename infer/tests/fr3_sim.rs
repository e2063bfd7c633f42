//! `--robot fr3` against franka-sim, a MuJoCo server speaking the FR3's network protocol (FCI
//! v10) on 127.0.0.1, with the robot's motion-limit reflexes enforced: the sample scene's grasp
//! executed end to end (poses reached, hand closed, MCAP of the measured states), a refused
//! plan and a protocol mismatch that move nothing, a reflex and a lost connection mid-motion
//! (typed errors, complete logs, `robot recover`), and 20 executes in a row. Every test starts
//! its own server, clears reflexes and homes the arm first, and checks states, never times.
//! Skipped (with a message) where franka-sim is not installed: see `tests/franka-sim/setup.sh`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use graspmolmo_tests::arm_network::ArmNetwork;
use graspmolmo_tests::franka_sim::{FrankaSim, SimOptions};
use graspmolmo_tests::{
    fixture, proposer_checkpoint, read_mcap, sample_scene as scene, sample_scene_frame_args,
};
use serde_json::Value;

use crate::bin;

/// The server's address where it runs on this machine's loopback.
const LOCAL: &str = "127.0.0.1";

/// The arguments that select the FR3 at `host`.
fn fr3(host: &str) -> [&str; 6] {
    ["--robot", "fr3", "--host", host, "--realtime", "ignore"]
}

/// The hand-eye calibration of the sample scene.
fn calibration() -> PathBuf {
    scene("calibration.json")
}

fn text(o: &Output) -> String {
    format!(
        "exit {:?}\nstdout: {}\nstderr: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// `graspmolmo robot <args> --robot fr3 ...`.
fn robot(args: &[&str]) -> Output {
    robot_at(LOCAL, args)
}

fn robot_at(host: &str, args: &[&str]) -> Output {
    bin()
        .arg("robot")
        .args(args)
        .args(fr3(host))
        .output()
        .unwrap()
}

/// The arm's measured state (`robot state --json`).
fn state() -> Value {
    state_at(LOCAL)
}

fn state_at(host: &str) -> Value {
    let o = robot_at(host, &["state", "--json"]);
    assert!(o.status.success(), "robot state: {}", text(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn joints(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("joint array")
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Where every test starts: reflexes cleared, the arm at the ready pose.
fn prepare() {
    prepare_at(LOCAL)
}

fn prepare_at(host: &str) {
    let o = robot_at(host, &["recover"]);
    assert!(o.status.success(), "robot recover: {}", text(&o));
    let o = robot_at(host, &["home", "--yes", "--json"]);
    assert!(o.status.success(), "robot home: {}", text(&o));
    let s = state_at(host);
    assert_eq!(s["errors"], serde_json::json!([]), "{s}");
    assert!(
        max_diff(&joints(&s["q"]), &graspmolmo_robot::fr3::READY) < 0.01,
        "not at the ready pose: {s}"
    );
}

/// The predict demo's output on the sample scene with proposed, collision-filtered grasps (the
/// plan the arm can run), made once per test process; `None` without the proposer weights.
/// Every test asks for it before it starts a simulator, so this CPU-heavy step never competes
/// with a server's 1 kHz loop (lost cycles make the robot extrapolate, and reflexes follow).
fn prediction() -> Option<&'static Path> {
    static PREDICTION: OnceLock<Option<PathBuf>> = OnceLock::new();
    PREDICTION
        .get_or_init(|| {
            let ckpt = proposer_checkpoint()?;
            let dir = tempfile::tempdir().unwrap().keep();
            let out = dir.join("demo");
            let o = bin()
                .args(["demo", "--model"])
                .arg(fixture("molmo-tiny-pointer"))
                .arg("--out")
                .arg(&out)
                .args(["--propose", "--collision-filter", "--proposer-checkpoint"])
                .arg(ckpt)
                .output()
                .unwrap();
            assert!(o.status.success(), "demo: {}", text(&o));
            Some(out.join("prediction.json"))
        })
        .as_deref()
}

/// `graspmolmo execute --robot fr3 ... --yes --json` on `pred`.
fn execute(pred: &Path, log: Option<&Path>, env: &[(&str, &str)]) -> Command {
    execute_at(LOCAL, pred, log, env)
}

fn execute_at(host: &str, pred: &Path, log: Option<&Path>, env: &[(&str, &str)]) -> Command {
    let mut c = bin();
    c.arg("execute")
        .arg("--prediction")
        .arg(pred)
        .arg("--calibration")
        .arg(calibration())
        .args(fr3(host))
        .args(["--yes", "--json"])
        .args(sample_scene_frame_args());
    if let Some(l) = log {
        c.arg("--log").arg(l);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c
}

fn report(o: &Output) -> Value {
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(o)))
}

/// Acceptance 1: the planned pre-grasp, grasp and lift poses are reached (measured flange within
/// 5 mm / 0.05 rad); the hand closes on the simulator's object; the MCAP holds the measured states.
fn assert_executed(o: &Output, grasped: bool) -> Value {
    let r = report(o);
    assert_eq!(r["status"], "executed", "{}", text(o));
    assert_eq!(r["grasped"], grasped, "{}", text(o));
    assert_eq!(
        o.status.code(),
        Some(if grasped { 0 } else { 3 }),
        "{}",
        text(o)
    );
    let moves = r["moves"].as_array().unwrap();
    let names: Vec<&str> = moves.iter().map(|m| m["move"].as_str().unwrap()).collect();
    assert_eq!(names, ["to pre-grasp", "approach", "lift"]);
    for m in moves {
        let (dp, dr) = (
            m["flange_error_m"].as_f64().unwrap(),
            m["flange_error_rad"].as_f64().unwrap(),
        );
        assert!(
            dp < 0.005 && dr < 0.05,
            "{}: {dp} m, {dr} rad off the plan",
            m["move"]
        );
    }
    r
}

#[test]
fn execute_reaches_the_planned_poses_grasps_and_logs_the_measured_trajectory() {
    let Some(pred) = prediction() else { return };
    let Some(sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    let log = sim.dir().join("run.mcap");
    let o = execute(pred, Some(&log), &[]).output().unwrap();
    let r = assert_executed(&o, true);

    // The arm stays where the lift left it, as measured.
    let lift = &r["moves"][2];
    let q = joints(&state()["q"]);
    assert!(max_diff(&q, &joints(&lift["measured_end"])) < 2e-3);

    // The log: measured joint states every tick (not the plan's samples), the gripper, the events.
    let msgs = read_mcap(&log);
    let js: Vec<&Value> = msgs
        .iter()
        .filter(|m| m.topic == "/joint_states")
        .map(|m| &m.data)
        .collect();
    let planned: u64 = r["steps"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s["samples"].as_u64())
        .sum();
    let lost: u64 = r["moves"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["lost_cycles"].as_u64().unwrap())
        .sum();
    assert!(
        js.len() as u64 + lost + 3 >= planned && js.len() as u64 <= planned + 3,
        "{} joint states for {planned} planned samples ({lost} cycles lost)",
        js.len()
    );
    let last = js.last().unwrap();
    assert!(max_diff(&joints(&last["position"]), &joints(&lift["measured_end"])) < 2e-3);
    let tracking: f64 = js
        .iter()
        .map(|m| max_diff(&joints(&m["position"]), &joints(&m["commanded"])))
        .fold(0.0, f64::max);
    assert!(
        tracking > 1e-5 && tracking < 0.05,
        "measured positions track the commands without equalling them ({tracking} rad)"
    );
    let gripper: Vec<&Value> = msgs
        .iter()
        .filter(|m| m.topic == "/gripper")
        .map(|m| &m.data)
        .collect();
    assert_eq!(gripper.len(), 2, "open, then grasp");
    assert_eq!(gripper[1]["grasped"], true);
    let w = gripper[1]["width"].as_f64().unwrap();
    assert!(
        (0.02..0.035).contains(&w),
        "closed on the 30 mm object: {w}"
    );
    assert!(msgs
        .iter()
        .any(|m| m.topic == "/events" && m.data["message"] == "done"));
}

#[test]
fn a_grasp_of_nothing_is_reported_as_an_empty_grasp() {
    let Some(pred) = prediction() else { return };
    let Some(_sim) = FrankaSim::start(&SimOptions {
        object_width: None,
        ..SimOptions::default()
    }) else {
        return;
    };
    prepare();
    let o = execute(pred, None, &[]).output().unwrap();
    assert_executed(&o, false);
    assert!(String::from_utf8_lossy(&o.stdout).contains("\"grasped\":false"));

    // The hand on its own: a grasp of nothing exits 3, opening and homing succeed.
    let o = robot(&["gripper", "open", "--yes", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = robot(&["gripper", "grasp", "--yes", "--json"]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    assert_eq!(report(&o)["grasped"], false);
    let o = robot(&["gripper", "home", "--yes", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn a_plan_that_fails_a_check_moves_nothing() {
    // The demo without the proposer picks a stored candidate whose hand body hits the scene.
    if prediction().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let o = bin()
        .args(["demo", "--model"])
        .arg(fixture("molmo-tiny-pointer"))
        .arg("--out")
        .arg(dir.path().join("demo"))
        .output()
        .unwrap();
    assert!(o.status.success(), "demo: {}", text(&o));
    let Some(_sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    let before = state();
    let log = dir.path().join("run.mcap");
    let o = execute(&dir.path().join("demo/prediction.json"), Some(&log), &[])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(4), "{}", text(&o));
    assert_eq!(report(&o)["status"], "refused");
    assert!(!log.exists(), "a refused plan writes no log");
    let after = state();
    assert!(
        max_diff(&joints(&before["q"]), &joints(&after["q"])) < 1e-4,
        "the arm moved: {before} -> {after}"
    );
    assert_eq!(before["gripper_width_m"], after["gripper_width_m"]);
}

#[test]
fn a_protocol_mismatch_is_a_clear_error_before_anything_moves() {
    let Some(pred) = prediction() else { return };
    let Some(_sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    let before = state();
    let o = execute(pred, None, &[])
        .args(["--fci-version", "5"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("FCI v10 (FR3)") && err.contains("v5 (FER/Panda)"),
        "{err}"
    );
    let o = robot(&["state", "--fci-version", "5"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let after = state();
    assert!(max_diff(&joints(&before["q"]), &joints(&after["q"])) < 1e-4);
    // The right version (and auto) connect.
    let o = robot(&["state", "--fci-version", "10", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
}

/// Acceptance 3 (the log): the fault is an error event naming the robot's flags, after the
/// measured states up to it, and the file is complete.
fn assert_fault_logged(log: &Path, needle: &str) {
    let msgs = read_mcap(log);
    assert!(msgs.iter().any(|m| m.topic == "/joint_states"));
    let fault = msgs
        .iter()
        .rfind(|m| m.topic == "/events")
        .expect("an event");
    assert_eq!(fault.data["level"], 4, "{:?}", fault.data);
    let message = fault.data["message"].as_str().unwrap();
    assert!(message.contains(needle), "{message}");
}

#[test]
fn a_reflex_mid_motion_is_a_typed_error_with_the_robots_flags_and_recover_clears_it() {
    let Some(pred) = prediction() else { return };
    let Some(sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    // A 0.05 rad step on joint 1, half a second into the first move: a velocity discontinuity
    // the robot's motion generator refuses.
    let log = sim.dir().join("fault.mcap");
    let o = execute(
        pred,
        Some(&log),
        &[("GRASPMOLMO_FR3_INJECT_STEP", "500:0.05")],
    )
    .output()
    .unwrap();
    assert_eq!(o.status.code(), Some(5), "{}", text(&o));
    let r = report(&o);
    assert_eq!(r["status"], "fault");
    let flag = "joint_motion_generator_velocity_discontinuity";
    assert!(r["error"].as_str().unwrap().contains(flag), "{r}");
    assert!(r["error"].as_str().unwrap().contains("reflex"), "{r}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("graspmolmo robot recover"));
    assert_fault_logged(&log, flag);

    // Acknowledged, the arm runs the whole grasp again.
    let o = robot(&["recover", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(report(&o)["errors"], serde_json::json!([]));
    let o = robot(&["home", "--yes"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = execute(pred, None, &[]).output().unwrap();
    assert_executed(&o, true);
}

#[test]
fn a_robot_lost_mid_motion_is_a_communication_error_and_the_log_survives() {
    let Some(pred) = prediction() else { return };
    let Some(mut sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    let log = sim.dir().join("lost.mcap");
    let child = execute_until_moving(&sim, LOCAL, pred, &log);
    sim.stop();
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(5), "{}", text(&o));
    let r = report(&o);
    assert_eq!(r["status"], "fault");
    assert!(
        r["error"]
            .as_str()
            .unwrap()
            .contains("no connection to the robot"),
        "{r}"
    );
    assert_fault_logged(&log, "no connection to the robot");
    drop(sim);

    // A robot back on line runs the grasp.
    let Some(_sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    prepare();
    let o = execute(pred, None, &[]).output().unwrap();
    assert_executed(&o, true);
}

/// Acceptance 5: 20 executes in a row on one server, all of them complete. (With the approach
/// as chained stop-and-go moves at half the acceleration limit, about one in 20 tripped a
/// `*_discontinuity` reflex here after late cycles; see `PlanConfig::acceleration_safety`.)
/// `GRASPMOLMO_FR3_SOAK=N` sets the count (CI runs fewer; the full soak is the default).
#[test]
fn twenty_executes_in_a_row_all_succeed() {
    let Some(pred) = prediction() else { return };
    let Some(_sim) = FrankaSim::start(&SimOptions::default()) else {
        return;
    };
    let runs: usize = match std::env::var("GRASPMOLMO_FR3_SOAK") {
        Ok(n) => n
            .parse()
            .expect("GRASPMOLMO_FR3_SOAK takes a count of executes"),
        Err(_) => 20,
    };
    let mut failures = Vec::new();
    for i in 0..runs {
        prepare();
        let o = execute(pred, None, &[]).output().unwrap();
        let ok = o.status.code() == Some(0) && report(&o)["status"] == "executed";
        if !ok {
            failures.push(format!("run {}: {}", i + 1, text(&o)));
        }
    }
    eprintln!(
        "franka-sim: {}/{runs} executes succeeded",
        runs - failures.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// An execute (logging to `log`) half a second into its first motion. (`prepare`'s homing is
/// already in the server's log, so it waits for one motion more.)
fn execute_until_moving(
    sim: &FrankaSim,
    host: &str,
    pred: &Path,
    log: &Path,
) -> std::process::Child {
    let earlier = sim.log_count("Motion started");
    let child = execute_at(host, pred, Some(log), &[])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        sim.wait_for_log_count(
            "Motion started",
            earlier + 1,
            std::time::Duration::from_secs(60)
        ),
        "{}: no motion started:\n{}",
        log.display(),
        sim.log_text()
    );
    std::thread::sleep(std::time::Duration::from_millis(500));
    child
}

/// The child's output, or `None` (and the child killed) when it runs longer than `limit`.
fn wait_or_kill(child: std::process::Child, limit: std::time::Duration) -> Option<Output> {
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(o) => Some(o.unwrap()),
        Err(_) => {
            // Where it hangs, for the failure message (where gdb is installed).
            if let Ok(bt) = Command::new("gdb")
                .args([
                    "-p",
                    &pid.to_string(),
                    "-batch",
                    "-ex",
                    "thread apply all bt 12",
                ])
                .output()
            {
                eprintln!("{}", String::from_utf8_lossy(&bt.stdout));
            }
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            None
        }
    }
}

/// A fault put on the arm's link: what it does, and what the executor's error must say.
struct LinkFault {
    name: &'static str,
    inject: fn(&ArmNetwork) -> Result<(), String>,
    expect: &'static [&'static str],
}

#[test]
fn faults_on_the_arms_network_mid_motion_stop_the_executor_and_the_arm_recovers_once_lifted() {
    let Some(pred) = prediction() else { return };
    let net = match ArmNetwork::new() {
        Ok(n) => n,
        Err(e) => {
            eprintln!("SKIPPED: no network namespace for the arm: {e}");
            return;
        }
    };
    let Some(sim) = FrankaSim::start(&SimOptions {
        netns: Some(net.name.clone()),
        address: net.arm(),
        ..SimOptions::default()
    }) else {
        return;
    };
    let host = net.arm();
    prepare_at(&host);
    let faults = [
        LinkFault {
            name: "cut",
            inject: ArmNetwork::cut,
            expect: &["no connection to the robot"],
        },
        LinkFault {
            name: "loss",
            inject: |n| n.loss(40),
            expect: &[
                "communication_constraints_violation",
                "control_command_success_rate",
            ],
        },
        LinkFault {
            name: "congestion",
            inject: |n| n.congest(2000, 50),
            expect: &[
                "communication_constraints_violation",
                "control_command_success_rate",
            ],
        },
    ];
    for fault in &faults {
        let log = sim.dir().join(format!("{}.mcap", fault.name));
        let child = execute_until_moving(&sim, &host, pred, &log);
        (fault.inject)(&net).unwrap();
        let t = std::time::Instant::now();
        let o = wait_or_kill(child, std::time::Duration::from_secs(90))
            .unwrap_or_else(|| panic!("{}: the executor did not stop within 90 s", fault.name));
        let took = t.elapsed();
        eprintln!(
            "{}: the executor stopped {took:?} after the fault",
            fault.name
        );
        assert_eq!(o.status.code(), Some(5), "{}: {}", fault.name, text(&o));
        let r = report(&o);
        assert_eq!(r["status"], "fault", "{}: {r}", fault.name);
        let error = r["error"].as_str().unwrap();
        eprintln!("{}: {error}", fault.name);
        let Some(named) = fault.expect.iter().find(|e| error.contains(*e)) else {
            panic!("{}: the error does not name the fault: {error}", fault.name);
        };
        // The log is complete (it reads back) and ends with the fault.
        assert_fault_logged(&log, named);
        let motions = sim.log_count("Motion started");
        net.heal().unwrap();
        // No motion after the fault until the arm is recovered and homed on purpose.
        std::thread::sleep(std::time::Duration::from_millis(500));
        assert_eq!(sim.log_count("Motion started"), motions, "{}", fault.name);
        prepare_at(&host);
        let o = execute_at(&host, pred, None, &[]).output().unwrap();
        assert_executed(&o, true);
    }
}
