//! FR3 kinematics, planning and the simulated arm: FK against the DH table's documented
//! configurations and a numeric Jacobian; IK round trips on 1,000 random reachable poses and
//! errors on unreachable ones; 200 random grasp plans within every limit at 1 kHz; grasps through
//! the table or behind the robot refused with the reason; bad calibration files; the sim
//! executing a plan; an MCAP episode read back with the mcap crate.

use graspmolmo_robot::calibration::{isometry, HandEye};
use graspmolmo_robot::fr3::{Fr3, Joints, DOF, READY};
use graspmolmo_robot::log::{EpisodeLog, TOPICS};
use graspmolmo_robot::plan::{check_limits, plan_grasp, PlanConfig, Step};
use graspmolmo_robot::sim::SimRobot;
use graspmolmo_robot::Robot;
use graspmolmo_robot::{RobotError, SplitMix};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn random_joints(arm: &Fr3, rng: &mut SplitMix, margin: f64) -> Joints {
    std::array::from_fn(|i| {
        let (lo, hi) = (
            arm.limits.position_min[i] + margin,
            arm.limits.position_max[i] - margin,
        );
        lo + (hi - lo) * rng.next_f64()
    })
}

#[test]
fn forward_kinematics_matches_the_documented_configurations_and_the_numeric_jacobian() {
    let arm = Fr3::default();
    // Zero configuration: flange at (a4 + a5 + a7, 0, d1 + d3 + d5 - dF) = (0.088, 0, 0.926), z down.
    let f = arm.flange(&[0.0; DOF]);
    assert!((f.translation.vector - Vector3::new(0.088, 0.0, 0.926)).norm() < 1e-12);
    // Ready pose of Franka's examples: the hand TCP at (0.3069, 0, 0.4869) m pointing down.
    let tcp = arm.tcp(&READY);
    assert!(
        (tcp.translation.vector - Vector3::new(0.3069, 0.0, 0.4869)).norm() < 2e-4,
        "{:?}",
        tcp.translation
    );
    assert!((tcp.rotation * Vector3::z() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9);
    // Numeric Jacobian.
    let mut rng = SplitMix(3);
    for _ in 0..20 {
        let q = random_joints(&arm, &mut rng, 0.1);
        let j = arm.jacobian(&q);
        let f0 = arm.flange(&q);
        for i in 0..DOF {
            let h = 1e-7;
            let mut qh = q;
            qh[i] += h;
            let f1 = arm.flange(&qh);
            let dp = (f1.translation.vector - f0.translation.vector) / h;
            let dr = (f1.rotation * f0.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                assert!((j[(r, i)] - dp[r]).abs() < 1e-5, "linear row {r} col {i}");
                assert!(
                    (j[(r + 3, i)] - dr[r]).abs() < 1e-5,
                    "angular row {r} col {i}"
                );
            }
        }
    }
}

#[test]
fn ik_round_trips_1000_random_reachable_poses_and_refuses_unreachable_ones() {
    let arm = Fr3::default();
    let mut rng = SplitMix(11);
    for n in 0..1000 {
        let q = random_joints(&arm, &mut rng, 0.05);
        let target = arm.flange(&q);
        // Seed near the solution's neighbourhood, as a planner does.
        let seed: Joints = std::array::from_fn(|i| q[i] + 0.2 * (rng.next_f64() - 0.5));
        let mut seed = seed;
        arm.limits.clamp(&mut seed, 0.0);
        let sol = arm
            .ik(&target, &seed)
            .unwrap_or_else(|e| panic!("pose {n}: {e}"));
        assert!(arm.limits.within(&sol.joints, 0.0));
        let got = arm.flange(&sol.joints);
        let dp = (got.translation.vector - target.translation.vector).norm();
        let dr = (got.rotation * target.rotation.inverse()).angle();
        assert!(
            dp < 1e-4 && dr < 0.1f64.to_radians(),
            "pose {n}: {dp} m, {dr} rad"
        );
    }
    let far = Isometry3::translation(2.0, 0.0, 0.5);
    assert!(matches!(
        arm.ik(&far, &READY),
        Err(RobotError::Unreachable { .. })
    ));
    let nan = Isometry3::translation(f64::NAN, 0.0, 0.5);
    assert!(matches!(
        arm.ik(&nan, &READY),
        Err(RobotError::Input { .. })
    ));
}

/// A top-down grasp at (x, y, z) (TCP height z), rotated by yaw about the vertical.
fn top_down(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * down;
    // Grasp origin sits 0.1034 m behind the TCP along the approach (down).
    Isometry3::from_parts(Translation3::new(x, y, z + 0.1034), rot)
}

#[test]
fn random_grasp_plans_respect_every_limit_at_1khz_and_unsafe_grasps_are_refused() {
    let arm = Fr3::default();
    let cfg = PlanConfig::default();
    let mut rng = SplitMix(5);
    let mut planned = 0;
    for n in 0..200 {
        let g = top_down(
            0.35 + 0.3 * rng.next_f64(),
            -0.3 + 0.6 * rng.next_f64(),
            0.03 + 0.2 * rng.next_f64(),
            (rng.next_f64() - 0.5) * 2.0,
        );
        let plan =
            plan_grasp(&arm, &READY, &g, None, &cfg).unwrap_or_else(|e| panic!("grasp {n}: {e}"));
        check_limits(&arm, &plan).unwrap();
        for (name, t) in plan.trajectories() {
            let [v, a, j] = t.peak_derivatives();
            for i in 0..DOF {
                assert!(v[i] <= arm.limits.velocity[i], "{name} v");
                assert!(a[i] <= arm.limits.acceleration[i], "{name} a");
                assert!(
                    j[i] <= arm.limits.jerk[i],
                    "{name} j {} > {}",
                    j[i],
                    arm.limits.jerk[i]
                );
            }
            assert!(t.positions.iter().all(|q| arm.limits.within(q, 0.0)));
        }
        // The grasp pose is reached.
        let f = arm.flange(&plan.grasp) * graspmolmo_robot::fr3::flange_from_grasp();
        assert!((f.translation.vector - g.translation.vector).norm() < 1e-4);
        planned += 1;
    }
    assert_eq!(planned, 200);

    // Through the table: fingertips below z = 0.
    let e = plan_grasp(&arm, &READY, &top_down(0.5, 0.0, -0.03, 0.0), None, &cfg).unwrap_err();
    assert!(
        matches!(&e, RobotError::Refused(m) if m.contains("below the table")),
        "{e}"
    );
    // Behind the robot.
    let e = plan_grasp(&arm, &READY, &top_down(-0.4, 0.0, 0.2, 0.0), None, &cfg).unwrap_err();
    assert!(
        matches!(&e, RobotError::Refused(m) if m.contains("behind the robot")),
        "{e}"
    );
    // Into a wall of cloud points on the approach.
    let g = top_down(0.5, 0.0, 0.1, 0.0);
    let wall: Vec<[f64; 3]> = (0..400)
        .map(|k| {
            [
                0.45 + 0.1 * (k % 20) as f64 / 20.0,
                -0.05 + 0.1 * (k / 20) as f64 / 20.0,
                0.25,
            ]
        })
        .collect();
    let e = plan_grasp(&arm, &READY, &g, Some(&wall), &cfg).unwrap_err();
    assert!(
        matches!(&e, RobotError::Refused(m) if m.contains("collides")),
        "{e}"
    );
    // Points between the fingers are the object: allowed.
    let object: Vec<[f64; 3]> = (0..50)
        .map(|k| [0.5, 0.0, 0.1 + 0.001 * k as f64 - 0.02])
        .collect();
    plan_grasp(&arm, &READY, &g, Some(&object), &cfg).unwrap();
}

#[test]
fn calibration_files_must_be_rigid() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cal.json");
    std::fs::write(&p, r#"{"type": "eye_to_hand", "base_from_camera": [[1,0,0,0.5],[0,1,0,0],[0,0,1,0.8],[0,0,0,1]]}"#).unwrap();
    let h = HandEye::from_file(&p).unwrap();
    assert!(
        (h.base_from_camera(&Fr3::default()).translation.vector - Vector3::new(0.5, 0.0, 0.8))
            .norm()
            < 1e-12
    );
    std::fs::write(&p, r#"{"type": "eye_to_hand", "base_from_camera": [[2,0,0,0.5],[0,1,0,0],[0,0,1,0.8],[0,0,0,1]]}"#).unwrap();
    let e = HandEye::from_file(&p).unwrap_err().to_string();
    assert!(
        e.contains("not orthonormal") && e.contains("cal.json"),
        "{e}"
    );
    std::fs::write(&p, r#"{"type": "eye_in_hand", "flange_from_camera": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], "capture_joints": [0,0,0,-1.5,0,1.5,0]}"#).unwrap();
    HandEye::from_file(&p).unwrap();
    assert!(isometry(
        &[
            [1.0, 0.0, 0.0, f64::NAN],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0]
        ],
        "pose"
    )
    .is_err());
}

#[test]
fn the_sim_executes_a_plan_and_the_episode_reads_back() {
    let arm = Fr3::default();
    let plan = plan_grasp(
        &arm,
        &READY,
        &top_down(0.5, 0.1, 0.05, 0.3),
        None,
        &PlanConfig::default(),
    )
    .unwrap();
    let mut robot = SimRobot::new(arm.clone(), READY);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let mut log = EpisodeLog::create(&path).unwrap();
    log.grasps(0, "base", &[plan.base_from_grasp], Some(0))
        .unwrap();
    let mut joint_msgs = 0;
    for step in &plan.steps {
        match step {
            Step::Move { trajectory, .. } => {
                let mut obs = |s: &graspmolmo_robot::RobotState| {
                    let t = (s.time * 1e9) as u64;
                    log.joints(t, s).unwrap();
                    joint_msgs += 1;
                };
                robot.execute(trajectory, &mut obs).unwrap();
            }
            Step::Gripper(c) => {
                robot.gripper(c).unwrap();
            }
        }
    }
    let end =
        arm.flange(&robot.state().unwrap().joints) * graspmolmo_robot::fr3::flange_from_grasp();
    assert!(
        (end.translation.vector.z - plan.base_from_grasp.translation.vector.z - 0.10).abs() < 1e-4,
        "lifted 10 cm"
    );
    log.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut counts = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(m.channel.message_encoding, "json");
        *counts
            .entry((m.channel.topic.clone(), schema.name.clone()))
            .or_insert(0) += 1;
    }
    let total: usize = plan
        .trajectories()
        .map(|(_, t)| t.positions.len() - 1)
        .sum();
    assert_eq!(
        counts[&(
            "/joint_states".to_string(),
            "graspmolmo.JointState".to_string()
        )],
        total
    );
    assert_eq!(joint_msgs, total);
    assert_eq!(
        counts[&("/grasps".to_string(), "foxglove.SceneUpdate".to_string())],
        1
    );
    assert!(TOPICS.iter().any(|(t, _)| *t == "/tf"));
    // A log in a missing folder is refused before anything happens.
    assert!(EpisodeLog::create(&dir.path().join("nope/run.mcap")).is_err());
}
