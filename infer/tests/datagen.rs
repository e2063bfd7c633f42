//! `graspmolmo datagen` (issue 21) through the binary: 20 scenes from the built-in assets, then
//! our matcher pointed exactly at each sample's `grasp_point_px` picks that sample's obs among
//! the view's candidates (at least 90%, the figure and failures printed), and
//! `graspmolmo eval prism --baseline random` runs on the output unchanged.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

use graspmolmo_data::datagen::render::renderer_for_tests;
use graspmolmo_data::datasets::prism::{Prism, Split, FAR_CLIP};
use graspmolmo_infer::matcher::{match_grasp, MatchOptions};

use crate::bin;

fn run_ok(c: &mut Command) -> std::process::Output {
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Runs as on a headless machine (no display variables), where Mesa's device-select layer
/// would print `error: XDG_RUNTIME_DIR is invalid ...` unless `quiet_headless_vulkan` ran.
fn datagen(out: &Path) -> serde_json::Value {
    let o = run_ok(
        bin()
            .env_remove("XDG_RUNTIME_DIR")
            .env_remove("WAYLAND_DISPLAY")
            .env_remove("DISPLAY")
            .env_remove("NODEVICE_SELECT")
            .args([
                "datagen", "--assets", "builtin", "--scenes", "20", "--seed", "3", "--jobs", "2",
                "--width", "320", "--height", "240", "--json", "--out",
            ])
            .arg(out),
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR") && !stderr.contains("error"),
        "a successful datagen printed an error:\n{stderr}"
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn pointing_at_a_sample_selects_it_and_eval_prism_runs_on_the_output() {
    if !renderer_for_tests() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("prism");
    let report = datagen(&data);
    assert_eq!(report["scenes_rendered"], 20);
    assert_eq!(report["views"], 200);
    let prism = Prism::open(&data).unwrap();
    let mut samples = BTreeSet::new();
    for split in [Split::Train, Split::Test] {
        for r in prism.rows(split).unwrap() {
            samples.insert((r.scene_path, r.view_id, r.obs_id));
        }
    }
    let (mut hit, mut failures) = (0, Vec::new());
    for (scene_path, view_id, obs_id) in &samples {
        let view = prism.scene(scene_path).unwrap().view(view_id).unwrap();
        let want = view.obs_index(obs_id).unwrap();
        let px = view.obs[want].grasp_point_px;
        let m = match_grasp(
            &view.cloud(FAR_CLIP),
            &view.intrinsics,
            &view.candidates(),
            px,
            &MatchOptions::default(),
        )
        .unwrap();
        if m.chosen == want {
            hit += 1;
        } else {
            let chosen = &m.ranking.iter().find(|c| c.index == m.chosen).unwrap();
            let ours = m.ranking.iter().find(|c| c.index == want).unwrap();
            failures.push(format!(
                "{scene_path} {view_id} {obs_id}: chose obs_{} ({:?} px away, {:?}); ours {:?} px away ({:?})",
                m.chosen, chosen.pixel_distance, chosen.source, ours.pixel_distance, ours.source
            ));
        }
    }
    let share = hit as f64 / samples.len() as f64;
    eprintln!(
        "matcher: {hit} of {} samples select their own obs ({:.1}%)",
        samples.len(),
        100.0 * share
    );
    for f in &failures {
        eprintln!("  {f}");
    }
    assert!(samples.len() >= 50, "{} samples", samples.len());
    assert!(share >= 0.9, "{share}");

    let out = dir.path().join("eval");
    run_ok(
        bin()
            .args(["eval", "prism", "--baseline", "random", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&out),
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    let lines = std::fs::read_to_string(out.join("results.jsonl")).unwrap();
    let test_rows = prism.rows(Split::Test).unwrap().len();
    assert_eq!(lines.lines().count(), test_rows, "{summary}");
    eprintln!("eval prism --baseline random: {summary}");
}

/// `--assets DIR` reads a processed library in the original's layout: the one `datagen assets`
/// writes generates scenes whose obs carry that library's annotations and tasks.
#[test]
fn a_library_folder_generates_scenes_with_its_annotations() {
    if !renderer_for_tests() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("library");
    run_ok(
        bin()
            .args(["datagen", "assets", "--seed", "2", "--json", "--out"])
            .arg(&lib),
    );
    let data = dir.path().join("prism");
    let o = run_ok(
        bin()
            .args(["datagen", "--assets"])
            .arg(&lib)
            .args([
                "--scenes",
                "2",
                "--views",
                "3",
                "--width",
                "160",
                "--height",
                "120",
                "--seed",
                "2",
                "--test-every",
                "2",
                "--json",
                "--out",
            ])
            .arg(&data),
    );
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["views"], 6, "{report}");
    let prism = Prism::open(&data).unwrap();
    let annotations: BTreeSet<String> = std::fs::read_dir(lib.join("annotations"))
        .unwrap()
        .map(|e| {
            let v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(e.unwrap().path()).unwrap()).unwrap();
            v["grasp_description"].as_str().unwrap().to_string()
        })
        .collect();
    let rows = prism.rows(Split::Train).unwrap();
    assert!(!rows.is_empty());
    for r in rows {
        assert!(annotations.contains(&r.matching_grasp_desc), "{r:?}");
    }
    // A folder without a library is named in the error.
    let o = bin()
        .args(["datagen", "--assets"])
        .arg(dir.path().join("nothing"))
        .args(["--scenes", "1", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("nothing"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The curriculum flags (`--objects`, `--camera-distance`, `--fov`, `--palette`) reach the
/// scenes: every view's field of view within `--fov`, one object per view; bad ranges and an
/// unknown palette are refused naming the flag (exit 2) before anything is written.
#[test]
fn curriculum_flags_shape_the_scenes_and_bad_values_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (flag, value) in [
        ("--fov", "50-200"),
        ("--fov", "65-45"),
        ("--camera-distance", "0-1"),
        ("--palette", "rainbow"),
    ] {
        let out = dir.path().join("refused");
        let o = bin()
            .args([
                "datagen", "--assets", "builtin", "--scenes", "1", flag, value, "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {stderr}");
        assert!(stderr.contains(&flag[2..]), "{flag} {value}: {stderr}");
        assert!(!out.exists(), "{flag} {value} wrote {}", out.display());
    }
    if !renderer_for_tests() {
        return;
    }
    let data = dir.path().join("prism");
    run_ok(
        bin()
            .args([
                "datagen",
                "--assets",
                "builtin",
                "--scenes",
                "3",
                "--views",
                "2",
                "--width",
                "160",
                "--height",
                "120",
                "--objects",
                "1-1",
                "--camera-distance",
                "0.3-0.6",
                "--fov",
                "40-60",
                "--palette",
                "category",
                "--seed",
                "5",
                "--test-every",
                "1000",
                "--json",
                "--out",
            ])
            .arg(&data),
    );
    let prism = Prism::open(&data).unwrap();
    let rows = prism.rows(Split::Train).unwrap();
    let views: BTreeSet<(String, String)> = rows
        .iter()
        .map(|r| (r.scene_path.clone(), r.view_id.clone()))
        .collect();
    assert!(!views.is_empty());
    for (scene, view) in views {
        let v = prism.scene(&scene).unwrap().view(&view).unwrap();
        let f = v.intrinsics.k[0][0];
        let dfov = 2.0 * (100.0 / f).atan().to_degrees();
        assert!(
            (40.0 - 1e-6..=60.0 + 1e-6).contains(&dfov),
            "{scene} {view}: {dfov} degrees"
        );
        let categories: BTreeSet<String> = v
            .obs
            .iter()
            .map(|o| o.annotation.object_category.clone())
            .collect();
        assert_eq!(categories.len(), 1, "{scene} {view}: {categories:?}");
    }
}
