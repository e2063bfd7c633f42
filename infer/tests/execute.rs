//! `graspmolmo execute` on the predict demo's output: the whole plan runs on the simulated FR3 and
//! the MCAP episode reads back with the expected channels, schemas and message counts; bad inputs
//! (non-rigid calibration, no chosen grasp, a NaN pose, a log in a missing folder) and a refused
//! plan move nothing and leave no MCAP; `robot fk` / `robot ik` round-trip.

use std::collections::BTreeMap;
use std::path::Path;

use graspmolmo_tests::{
    fixture, proposer_checkpoint, read_mcap, sample_scene as scene, sample_scene_frame_args,
};

use crate::bin;

fn execute(prediction: &Path, calibration: &Path, log: &Path) -> std::process::Output {
    bin()
        .arg("execute")
        .arg("--prediction")
        .arg(prediction)
        .arg("--calibration")
        .arg(calibration)
        .args(["--robot", "sim", "--json"])
        .args(sample_scene_frame_args())
        .arg("--log")
        .arg(log)
        .output()
        .unwrap()
}

fn demo(out: &Path, extra: &[&str], ckpt: Option<&Path>) {
    let mut c = bin();
    c.args(["demo", "--model"])
        .arg(fixture("molmo-tiny-pointer"))
        .arg("--out")
        .arg(out)
        .args(extra);
    if let Some(p) = ckpt {
        c.arg("--proposer-checkpoint").arg(p);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn execute_runs_the_demo_prediction_and_logs_a_readable_episode() {
    let Some(ckpt) = proposer_checkpoint() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    demo(&out, &["--propose", "--collision-filter"], Some(&ckpt));
    let log = dir.path().join("run.mcap");
    let o = execute(
        &out.join("prediction.json"),
        &scene("calibration.json"),
        &log,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["status"], "executed");
    assert_eq!(report["grasped"], true);
    let samples: u64 = report["steps"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s["samples"].as_u64())
        .map(|n| n - 1)
        .sum();

    let mut counts: BTreeMap<(String, String), u64> = BTreeMap::new();
    for m in read_mcap(&log) {
        *counts.entry((m.topic, m.schema)).or_default() += 1;
    }
    let c = |t: &str, s: &str| {
        counts
            .get(&(t.to_string(), s.to_string()))
            .copied()
            .unwrap_or(0)
    };
    assert_eq!(c("/camera/rgb", "foxglove.RawImage"), 1);
    assert_eq!(c("/camera/depth", "foxglove.RawImage"), 1);
    assert_eq!(c("/scene/cloud", "foxglove.PointCloud"), 1);
    assert_eq!(c("/grasps", "foxglove.SceneUpdate"), 1);
    assert_eq!(
        c("/joint_states", "graspmolmo.JointState"),
        samples,
        "one joint state per 1 kHz tick"
    );
    assert!(
        c("/tf", "foxglove.FrameTransform") > samples / 20,
        "base->camera and base->tcp transforms"
    );
    assert_eq!(
        c("/gripper", "graspmolmo.GripperState"),
        2,
        "open, then grasp"
    );
    assert!(c("/events", "foxglove.Log") >= 4);
}

#[test]
fn bad_inputs_and_refused_plans_move_nothing_and_write_no_log() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    demo(&out, &[], None);
    let pred = out.join("prediction.json");
    let log = dir.path().join("run.mcap");
    let no_log = |what: &str| {
        assert!(
            !log.exists()
                && std::fs::read_dir(dir.path())
                    .unwrap()
                    .flatten()
                    .all(|e| !e.file_name().to_string_lossy().contains("mcap")),
            "{what}: a log was left"
        )
    };

    // The stored sample-scene candidate the model picks puts the hand body into the scene: refused.
    let o = execute(&pred, &scene("calibration.json"), &log);
    assert_eq!(
        o.status.code(),
        Some(4),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("collides"));
    no_log("refused plan");

    // A calibration that is not rigid.
    let cal = dir.path().join("bad_cal.json");
    std::fs::write(
        &cal,
        r#"{"type": "eye_to_hand", "base_from_camera": [[1,0,0,0],[0,2,0,0],[0,0,1,0],[0,0,0,1]]}"#,
    )
    .unwrap();
    let o = execute(&pred, &cal, &log);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("orthonormal"));
    no_log("bad calibration");

    // A prediction without a chosen grasp, and one with a NaN pose.
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&pred).unwrap()).unwrap();
    let mut none = v.clone();
    none["outcome"] =
        serde_json::json!({"status": "no_point", "raw_text": "no idea", "reason": "no point"});
    let p_none = dir.path().join("none.json");
    std::fs::write(&p_none, none.to_string()).unwrap();
    let o = execute(&p_none, &scene("calibration.json"), &log);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no chosen grasp"));
    let text = std::fs::read_to_string(&pred).unwrap();
    let nan = text.replacen(
        &format!("{}", v["outcome"]["pose"][0][3].as_f64().unwrap()),
        "NaN",
        1,
    );
    let p_nan = dir.path().join("nan.json");
    std::fs::write(&p_nan, nan).unwrap();
    let o = execute(&p_nan, &scene("calibration.json"), &log);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    no_log("no chosen grasp / NaN pose");

    // A log in a folder that does not exist.
    let o = execute(
        &pred,
        &scene("calibration.json"),
        &dir.path().join("missing/run.mcap"),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not exist"));
    assert!(!dir.path().join("missing").exists());
}

/// `robot ik --pose POSE --seed SEED` solves for a TCP at `tcp`'s position (within 0.1 mm).
fn assert_ik_reaches(pose: &str, seed: &str, tcp: &[Vec<f64>]) {
    let o = bin()
        .args(["robot", "ik", "--pose", pose, "--seed", seed, "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ik: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let back: Vec<Vec<f64>> = serde_json::from_value(ik["tcp"].clone()).unwrap();
    for i in 0..3 {
        assert!((back[i][3] - tcp[i][3]).abs() < 1e-4);
    }
}

/// Comma lists that start with a minus sign are values, not flags (FR3 joint 4 is always negative).
#[test]
fn negative_numbers_are_accepted_in_their_natural_form() {
    let joints = "-0.1,-0.78,0,-2.35,0,1.57,0.78";
    let o = bin()
        .args(["robot", "fk", "--joints", joints, "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fk: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let want: Vec<f64> = joints.split(',').map(|v| v.parse().unwrap()).collect();
    assert_eq!(fk["joints"], serde_json::json!(want));
    let tcp: Vec<Vec<f64>> = serde_json::from_value(fk["tcp"].clone()).unwrap();
    // The TCP as x,y,z,qx,qy,qz,qw, rotated so that some components are negative.
    let m = nalgebra::Matrix3::from_fn(|r, c| tcp[r][c]);
    let q = nalgebra::UnitQuaternion::from_matrix(&m);
    let q = if q.w > 0.0 {
        -q.into_inner()
    } else {
        q.into_inner()
    };
    let pose = format!(
        "{},{},{},{},{},{},{}",
        tcp[0][3], tcp[1][3], tcp[2][3], q.i, q.j, q.k, q.w
    );
    assert!(pose.starts_with('-') || pose.contains(",-"));
    assert_ik_reaches(&pose, joints, &tcp);
    // A pose whose first number is negative.
    let o = bin()
        .args(["robot", "ik", "--pose", "-0.3,0.4,0.3,1,0,0,0", "--json"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("unexpected argument"), "{err}");
    // A malformed list is still a bad-input error that names the value.
    let o = bin()
        .args(["robot", "fk", "--joints", "-0.1,-x,0,-2.35,0,1.57,0.78"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("\"-x\""));
}

#[test]
fn robot_fk_and_ik_round_trip_on_the_command_line() {
    let o = bin()
        .args([
            "robot",
            "fk",
            "--joints",
            "0.1,-0.5,0.2,-2.0,0.1,1.8,0.5",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fk: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let tcp: Vec<Vec<f64>> = serde_json::from_value(fk["tcp"].clone()).unwrap();
    let pose = std::env::temp_dir().join(format!("tcp-{}.json", std::process::id()));
    std::fs::write(&pose, serde_json::to_string(&tcp).unwrap()).unwrap();
    assert_ik_reaches(
        pose.to_str().unwrap(),
        "0.1,-0.5,0.2,-2.0,0.1,1.8,0.5",
        &tcp,
    );
    let _ = std::fs::remove_file(&pose);
    // Out of reach and malformed input: exit 1 (unreachable) / 2 (bad input).
    let o = bin()
        .args(["robot", "ik", "--pose", "3,0,0,0,0,0,1"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unreachable"));
    let o = bin()
        .args(["robot", "fk", "--joints", "0,0,0"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
}
