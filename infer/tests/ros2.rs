//! `graspmolmo ros2` against a real ROS 2 peer: ROS 2 Jazzy's rclpy with Fast DDS (the PyPI
//! wheels `tests/ros2/setup.sh` installs) and the node, both inside a network namespace the test
//! makes (`unshare -n`, multicast on its loopback), so no DDS traffic leaves it. The peer
//! (`tests/ros2/peer.py`) publishes the sample scene as a RealSense driver would, with the scene's
//! stored grasps as the candidates; the reference is `graspmolmo predict --json` on the same
//! files. Checked: the chosen pose (within 1e-6), rclpy's view of the node's graph, three tasks in
//! a row, each bad input of issue #34 answered with its error and the next good request answered,
//! the ranking, description, overlay and markers, and a clean exit on SIGTERM. `round_trip` is
//! the ROS overhead benchmark (ignored by default; docs/benchmarks.md).

use std::path::{Path, PathBuf};
use std::process::Command;

use graspmolmo_data::sample_scene::SAMPLE_SCENE;
use graspmolmo_ros2::convert::{grasp_from_pose, pose_from_grasp};
use graspmolmo_ros2::msgs::geometry_msgs::{Point, Pose, Quaternion};
use graspmolmo_tests::{fixture, sample_scene};
use serde_json::Value;

use crate::bin;

/// The peer's venv: `GRASPMOLMO_ROS2_PEER`, else the default of `tests/ros2/setup.sh`.
const ENV: &str = "GRASPMOLMO_ROS2_PEER";
const FRAME_ID: &str = "camera_color_optical_frame";

/// The venv's python, or `None` (with a SKIPPED line) where none is installed or no network
/// namespace can be made. A venv named by the environment but unusable is a broken setup.
fn peer_python() -> Option<PathBuf> {
    let (dir, named) = match std::env::var_os(ENV).filter(|v| !v.is_empty()) {
        Some(d) => (PathBuf::from(d), true),
        None => (
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/graspmolmo/ros2-jazzy-peer"),
            false,
        ),
    };
    let python = dir.join("bin/python");
    let ok = dir.join(".complete").is_file() && python.is_file();
    if !ok {
        assert!(
            !named,
            "{ENV}={} is not a finished venv: run tests/ros2/setup.sh",
            dir.display()
        );
        eprintln!(
            "SKIPPED: no rclpy peer (run `export {ENV}=$(bash tests/ros2/setup.sh | tail -n1)`)"
        );
        return None;
    }
    let netns = Command::new("unshare")
        .args(["-n", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !netns {
        assert!(
            !named,
            "{ENV} is set but `unshare -n` fails: the ROS 2 test needs a network namespace (root \
             or CAP_SYS_ADMIN)"
        );
        eprintln!("SKIPPED: the ROS 2 test needs `unshare -n` (root or CAP_SYS_ADMIN)");
        return None;
    }
    Some(python)
}

/// Writes the sample scene as the peer publishes it (rgb.raw, depth.raw in millimetres,
/// frame.json, candidates.json as position + quaternion).
fn write_frame(dir: &Path) {
    let f = SAMPLE_SCENE.decode().unwrap();
    std::fs::write(dir.join("rgb.raw"), &f.rgb.data).unwrap();
    let mm: Vec<u8> = f
        .depth
        .data
        .iter()
        .flat_map(|&d| ((d as f64 * 1000.0).round() as u16).to_le_bytes())
        .collect();
    std::fs::write(dir.join("depth.raw"), mm).unwrap();
    let k: Vec<f64> = f.intrinsics.k.iter().flatten().copied().collect();
    let frame = serde_json::json!({
        "width": f.rgb.width, "height": f.rgb.height, "k": k, "frame_id": FRAME_ID,
    });
    std::fs::write(dir.join("frame.json"), frame.to_string()).unwrap();
    let cands: Vec<[f64; 7]> = f
        .grasps
        .iter()
        .map(|g| {
            let p = pose_from_grasp(g);
            let (t, q) = (p.position, p.orientation);
            [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
        })
        .collect();
    std::fs::write(
        dir.join("candidates.json"),
        serde_json::to_string(&cands).unwrap(),
    )
    .unwrap();
}

/// `graspmolmo predict --json` on the sample scene's files: the reference answer.
fn reference(model: &Path) -> Value {
    let out = bin()
        .arg("predict")
        .arg("--model")
        .arg(model)
        .args(graspmolmo_tests::sample_scene_frame_args())
        .arg("--grasps")
        .arg(sample_scene("grasps.npy"))
        .args(["--task", "pour me some tea", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "predict failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn as_matrix(g: &[f64]) -> [[f64; 4]; 4] {
    let pose = Pose {
        position: Point {
            x: g[0],
            y: g[1],
            z: g[2],
        },
        orientation: Quaternion {
            x: g[3],
            y: g[4],
            z: g[5],
            w: g[6],
        },
    };
    grasp_from_pose(&pose).unwrap().m
}

fn assert_pose(got: &Value, want: &[[f64; 4]; 4], step: &str) {
    let g: Vec<f64> = serde_json::from_value(got.clone()).unwrap();
    let m = as_matrix(&g);
    for i in 0..4 {
        for j in 0..4 {
            assert!(
                (m[i][j] - want[i][j]).abs() <= 1e-6,
                "{step}: pose[{i}][{j}] = {} from ROS, {} from predict",
                m[i][j],
                want[i][j]
            );
        }
    }
}

/// Runs the node and the peer in one new network namespace; returns the peer's report.
fn run_in_netns(python: &Path, dir: &Path, model: &Path, peer_args: &[&str]) -> Value {
    let peer = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/ros2/peer.py");
    let script = format!(
        r#"ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo || exit 90
"$GM_BIN" ros2 --model "$GM_MODEL" --candidates topic --max-frame-age 60 > "$GM_DIR/node.log" 2>&1 &
node=$!
"$GM_PY" "$GM_PEER" "$GM_DIR" {} ; rc=$?
kill -TERM $node; wait $node; echo "node exit $?" >> "$GM_DIR/node.log"
exit $rc"#,
        peer_args.join(" ")
    );
    let out = Command::new("unshare")
        .args(["-n", "bash", "-c", &script])
        .env("GM_BIN", env!("CARGO_BIN_EXE_graspmolmo"))
        .env("GM_MODEL", model)
        .env("GM_DIR", dir)
        .env("GM_PY", python)
        .env("GM_PEER", &peer)
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .env("ROS_DOMAIN_ID", "0")
        .env("RUST_LOG", "graspmolmo_ros2=info,warn")
        .output()
        .unwrap();
    let node_log = std::fs::read_to_string(dir.join("node.log")).unwrap_or_default();
    assert!(
        out.status.success(),
        "the peer failed ({:?}):\n{}\n--- node log ---\n{node_log}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        node_log.trim_end().ends_with("node exit 0"),
        "the node did not stop cleanly on SIGTERM:\n{node_log}"
    );
    let text = std::fs::read_to_string(dir.join("peer.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_node_answers_rclpy_as_predict_does_and_survives_every_bad_input() {
    let Some(python) = peer_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    write_frame(dir.path());
    let model = fixture("molmo-tiny-pointer");
    let want = reference(&model);
    let want_pose: [[f64; 4]; 4] = serde_json::from_value(want["outcome"]["pose"].clone()).unwrap();
    let report = run_in_netns(&python, dir.path(), &model, &[]);

    // rclpy's graph: the node, its subscriptions and publications with their types.
    let graph = &report["graph"];
    assert!(
        graph["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n == &serde_json::json!(["graspmolmo", "/"])),
        "{graph}"
    );
    let has = |kind: &str, topic: &str, ty: &str| {
        graph[kind]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e[0] == topic && e[1].as_array().unwrap().iter().any(|t| t == ty))
    };
    for (topic, ty) in [
        ("/camera/color/image_raw", "sensor_msgs/msg/Image"),
        (
            "/camera/aligned_depth_to_color/image_raw",
            "sensor_msgs/msg/Image",
        ),
        ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
        ("/graspmolmo/task", "std_msgs/msg/String"),
        ("/graspmolmo/candidates", "geometry_msgs/msg/PoseArray"),
    ] {
        assert!(
            has("subscriptions", topic, ty),
            "no subscription {topic} [{ty}]: {graph}"
        );
    }
    for (topic, ty) in [
        ("/graspmolmo/grasp", "geometry_msgs/msg/PoseStamped"),
        ("/graspmolmo/ranked", "geometry_msgs/msg/PoseArray"),
        ("/graspmolmo/description", "std_msgs/msg/String"),
        ("/graspmolmo/overlay", "sensor_msgs/msg/Image"),
        ("/graspmolmo/markers", "visualization_msgs/msg/MarkerArray"),
        ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    ] {
        assert!(
            has("publishers", topic, ty),
            "no publisher {topic} [{ty}]: {graph}"
        );
    }

    let log = report["log"].as_array().unwrap();
    let step = |name: &str| -> &Value {
        log.iter()
            .find(|e| e["step"] == name)
            .unwrap_or_else(|| panic!("no step {name} in {log:?}"))
    };
    let answered = |name: &str, n: usize| {
        let e = step(name);
        assert_eq!(e["levels"], serde_json::json!(vec![0; n]), "{name}: {e}");
        let grasps = e["grasps"].as_array().unwrap();
        assert_eq!(grasps.len(), n, "{name}: {e}");
        for (g, frame) in grasps.iter().zip(e["grasp_frames"].as_array().unwrap()) {
            assert_pose(g, &want_pose, name);
            assert_eq!(frame, FRAME_ID, "{name}");
        }
    };
    let refused = |name: &str, needle: &str| {
        let e = step(name);
        assert_eq!(e["levels"], serde_json::json!([2]), "{name}: {e}");
        let msg = e["messages"][0].as_str().unwrap();
        assert!(msg.contains(needle), "{name}: {msg:?} lacks {needle:?}");
        assert!(e["grasps"].as_array().unwrap().is_empty(), "{name}: {e}");
        answered(&format!("good-after-{name}"), 1);
    };
    let e = step("missing-camera-info");
    assert_eq!(e["levels"], serde_json::json!([2]), "{e}");
    assert!(
        e["messages"][0]
            .as_str()
            .unwrap()
            .contains("no camera info on /camera/color/camera_info"),
        "{e}"
    );
    answered("good", 1);
    answered("three-in-a-row", 3);
    refused("colour-encoding", "unsupported colour encoding \"yuv422\"");
    refused("depth-encoding", "unsupported depth encoding \"8UC3\"");
    refused("size-mismatch", "/camera/aligned_depth_to_color/image_raw");
    refused("stale-frame", "s old");
    refused("no-valid-depth", "no valid pixel");
    refused("empty-candidates", "the candidate set is empty");

    let last = &report["last"];
    let n_cands = SAMPLE_SCENE.decode().unwrap().grasps.len();
    assert_eq!(last["ranked"]["count"], n_cands, "{last}");
    assert_eq!(last["ranked"]["frame_id"], FRAME_ID);
    let description = want["description"]
        .as_str()
        .or(want["text"].as_str())
        .unwrap();
    assert_eq!(last["description"], description);
    assert_eq!(last["overlay"]["encoding"], "rgb8");
    assert_eq!(last["overlay"]["width"], 640);
    assert_eq!(last["overlay"]["bytes"], 640 * 480 * 3);
    assert_eq!(
        last["overlay"]["differs"], true,
        "the overlay draws nothing"
    );
    let markers = &last["markers"];
    assert_eq!(
        markers["actions"][0], 3,
        "the first marker clears the last answer's"
    );
    assert_eq!(markers["frame_id"], FRAME_ID);
    assert_eq!(markers["text"], description);
}

/// The ROS overhead: the time from the task's publication to the grasp's arrival in the peer,
/// minus the node's own vision + prefill + decode + match time for that answer, on the 640x480
/// sample scene, median of 20 (after one warm-up round). A benchmark, not a check:
/// `cargo test --release -p graspmolmo-infer --test integration ros2::round_trip -- --ignored --nocapture`.
#[test]
#[ignore = "a benchmark: run it with --release -- --ignored --nocapture"]
fn round_trip() {
    let Some(python) = peer_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    write_frame(dir.path());
    let report = run_in_netns(
        &python,
        dir.path(),
        &fixture("molmo-tiny-pointer"),
        &["--bench", "20"],
    );
    let median = |key: &str| {
        let mut v: Vec<f64> = report["bench"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r[key].as_f64().unwrap())
            .collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[0], v[v.len() - 1])
    };
    println!("| ms (median, min, max of 20) | median | min | max |\n|---|---|---|---|");
    for key in ["round_trip_ms", "predict_ms", "overhead_ms"] {
        let (m, lo, hi) = median(key);
        println!("| {key} | {m:.1} | {lo:.1} | {hi:.1} |");
    }
}
