//! The PRISM and TaskGrasp-Image readers against the fixture index (`datasets/datasets.json`):
//! training prompts and targets, evaluation labels, candidate counts and failures, the depth
//! correction, evaluation triples and TaskGrasp training examples. Every case, path and expected
//! value comes from the index; the datasets are read from a temporary copy (the tar index cache
//! is written beside the data).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use graspmolmo_data::datasets::prism::{self, Prism, Split, FAR_CLIP};
use graspmolmo_data::datasets::taskgrasp::{Positives, TaskGraspImage};
use graspmolmo_data::grasp_points::{CloudIndex, PointSource, MIN_Z};
use graspmolmo_data::GripperGeometry;
use graspmolmo_predict::matcher::{match_grasp, MatchOptions};
use graspmolmo_tests::{copy_dir, fixture, read_json};

fn index() -> serde_json::Value {
    read_json("datasets/datasets.json")
}

/// A writable copy of a fixture folder.
fn copy_of(rel: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join(Path::new(rel).file_name().unwrap());
    copy_dir(&fixture(rel), &dst);
    (dir, dst)
}

fn f64s(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn close(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= 1e-9, "{what}: {a:?} vs {b:?}");
    }
}

#[test]
fn prism_training_prompts_and_targets_equal_the_index() {
    let idx = index();
    let (_tmp, root) = copy_of("datasets/prism");
    let data = Prism::open(&root).unwrap();
    let rows = data.rows(Split::Train).unwrap();
    let want = idx["prism"]["train_rows"].as_array().unwrap();
    assert_eq!(rows.len(), want.len());
    for (row, w) in rows.iter().zip(want) {
        assert_eq!(row.row as u64, w["row"].as_u64().unwrap());
        assert_eq!(row.row.to_string(), w["id"].as_str().unwrap());
        for key in ["scene_path", "scene_id", "view_id", "obs_id", "task"] {
            let got = serde_json::to_value(row).unwrap()[key].clone();
            assert_eq!(got, w[key], "row {} {key}", row.row);
        }
        assert_eq!(row.prompt(), w["prompt"].as_str().unwrap());
        let scene = data.scene(&row.scene_path).unwrap();
        let view = scene.view(&row.view_id).unwrap();
        assert_eq!(view.rgb.width as u64, w["width"].as_u64().unwrap());
        assert_eq!(view.rgb.height as u64, w["height"].as_u64().unwrap());
        let obs = &view.obs[view.obs_index(&row.obs_id).unwrap()];
        close(
            &obs.grasp_point_px,
            &f64s(&w["grasp_point_px"]),
            "grasp_point_px",
        );
        let p = prism::percent_point(obs.grasp_point_px, view.rgb.width, view.rgb.height);
        close(&[p.x, p.y], &f64s(&w["point_percent"]), "point_percent");
        let (wd, ht) = (view.rgb.width, view.rgb.height);
        assert_eq!(
            prism::training_target(row, obs, wd, ht, prism::PrismTarget::Cot),
            w["target_cot"].as_str().unwrap()
        );
        assert_eq!(
            prism::training_target(row, obs, wd, ht, prism::PrismTarget::Point),
            w["target_plain"].as_str().unwrap()
        );
        assert_eq!(
            format!("images/{}-{}.png", row.scene_id, row.view_id),
            w["image"].as_str().unwrap()
        );
    }
}

#[test]
fn prism_scenes_views_and_obs_equal_the_index() {
    let idx = index();
    let (_tmp, root) = copy_of("datasets/prism");
    let data = Prism::open(&root).unwrap();
    // Every tar member is indexed under its base name.
    let tars = idx["prism"]["tars"].as_array().unwrap();
    let n_members: usize = tars
        .iter()
        .map(|t| t["members"].as_array().unwrap().len())
        .sum();
    assert_eq!(data.index.len(), n_members);
    for t in tars {
        for m in t["members"].as_array().unwrap() {
            let member = data.index.get(m.as_str().unwrap()).unwrap();
            assert_eq!(member.tar, Path::new(t["path"].as_str().unwrap()));
        }
    }
    assert!(data.index.cache_path.as_ref().unwrap().starts_with(&root));
    for s in idx["prism"]["scenes"].as_array().unwrap() {
        let path = s["scene_path"].as_str().unwrap();
        let member = data.index.get(path).unwrap();
        assert_eq!(member.size, s["n_bytes"].as_u64().unwrap());
        if s["corrupt"].as_bool() == Some(true) {
            // An unreadable scene (the index lists no views): a typed error naming the scene.
            let err = data
                .scene(path)
                .and_then(|scene| scene.view_ids())
                .expect_err(path);
            assert_eq!(err.code(), "corrupt_hdf5", "{path}: {err}");
            assert!(err.to_string().contains(path), "{err}");
            continue;
        }
        let scene = data.scene(path).unwrap();
        let views = s["views"].as_array().unwrap();
        let ids: Vec<String> = views
            .iter()
            .map(|v| v["view_id"].as_str().unwrap().into())
            .collect();
        assert_eq!(scene.view_ids().unwrap(), ids);
        for v in views {
            let view = scene.view(v["view_id"].as_str().unwrap()).unwrap();
            assert_eq!(view.obs.len() as u64, v["n_obs"].as_u64().unwrap());
            assert_eq!(view.rgb.width as u64, v["width"].as_u64().unwrap());
            let names: Vec<String> = serde_json::from_value(v["object_names"].clone()).unwrap();
            assert_eq!(view.object_names, names);
            assert!((view.intrinsics.k[0][0] - v["fx"].as_f64().unwrap()).abs() < 1e-9);
            assert_eq!(
                view.cloud(FAR_CLIP).len() as u64,
                v["n_cloud_points"].as_u64().unwrap()
            );
            let zero = view.xyz.iter().filter(|p| p[2] == 0.0).count();
            assert_eq!(zero as u64, v["n_zero_depth_pixels"].as_u64().unwrap());
            for (o, w) in view.obs.iter().zip(v["obs"].as_array().unwrap()) {
                assert_eq!(o.obs_id, w["obs_id"].as_str().unwrap());
                assert_eq!(
                    o.annotation.annotation_id,
                    w["annotation_id"].as_str().unwrap()
                );
                assert_eq!(
                    o.annotation.grasp_description,
                    w["grasp_description"].as_str().unwrap()
                );
                close(&o.grasp_point_px, &f64s(&w["grasp_point_px"]), "obs px");
            }
        }
    }
}

#[test]
fn prism_test_rows_labels_candidates_and_failures_equal_the_index() {
    let idx = index();
    let (_tmp, root) = copy_of("datasets/prism");
    let data = Prism::open(&root).unwrap();
    let rows = data.rows(Split::Test).unwrap();
    let want = idx["prism"]["test_rows"].as_array().unwrap();
    assert_eq!(rows.len(), want.len());
    for (row, w) in rows.iter().zip(want) {
        assert_eq!(row.prompt(), w["prompt"].as_str().unwrap());
        assert_eq!(
            row.matching_grasp_desc,
            w["matching_grasp_desc"].as_str().unwrap()
        );
        let view = data
            .scene(&row.scene_path)
            .and_then(|s| s.view(&row.view_id));
        if let Some(reason) = w["expected_failure"].as_str() {
            let code = match &view {
                Err(e) => e.code(),
                Ok(v) if v.obs_index(&row.obs_id).is_none() => "missing_obs",
                Ok(_) => "none",
            };
            assert_eq!(code, reason, "row {}", row.row);
            continue;
        }
        let view = view.unwrap();
        let label = view.obs_index(&row.obs_id).unwrap();
        assert_eq!(label as u64, w["label"].as_u64().unwrap());
        assert_eq!(view.obs.len() as u64, w["n_candidates"].as_u64().unwrap());
        assert_eq!(
            view.obs[label].annotation.object_category,
            w["category"].as_str().unwrap()
        );
        // Pointing exactly at the label's grasp point selects the label.
        let px = f64s(&w["label_grasp_point_px"]);
        let m = match_grasp(
            &view.cloud(FAR_CLIP),
            &view.intrinsics,
            &view.candidates(),
            [px[0], px[1]],
            &MatchOptions::default(),
        )
        .unwrap();
        assert_eq!(
            m.chosen as u64,
            w["matcher_choice_at_label_px"].as_u64().unwrap()
        );
        let lp = m
            .ranking
            .iter()
            .find(|c| c.index == label)
            .unwrap()
            .pixel
            .unwrap();
        close(
            &lp,
            &f64s(&w["label_matcher_point_px"]),
            "label matcher point",
        );
    }
    // Failures of the summary, by row.
    let failures: Vec<u64> = idx["prism"]["test_summary"]["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["row"].as_u64().unwrap())
        .collect();
    let flagged: Vec<u64> = want
        .iter()
        .filter(|w| !w["expected_failure"].is_null())
        .map(|w| w["row"].as_u64().unwrap())
        .collect();
    assert_eq!(failures, flagged);
}

#[test]
fn taskgrasp_views_depth_correction_and_grasp_points_equal_the_index() {
    let idx = index();
    let t = &idx["taskgrasp_image"];
    let data = TaskGraspImage::open(&fixture("datasets/taskgrasp-image")).unwrap();
    for o in t["objects"].as_array().unwrap() {
        let obj = data.object_of(o["object_id"].as_str().unwrap()).unwrap();
        assert_eq!(obj.name, o["object_name"].as_str().unwrap());
        let views: Vec<String> = obj.views.iter().map(|v| v.0.clone()).collect();
        let want: Vec<String> = serde_json::from_value(o["views"].clone()).unwrap();
        assert_eq!(views, want);
    }
    let skipped: Vec<(String, String)> = t["skipped_views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["object_id"].as_str().unwrap().into(),
                s["view_id"].as_str().unwrap().into(),
            )
        })
        .collect();
    assert_eq!(data.unregistered_views(), skipped);
    let gripper = GripperGeometry::default();
    for v in t["views"].as_array().unwrap() {
        if !v["registered"].as_bool().unwrap() {
            continue;
        }
        let (o, k) = (
            v["object_id"].as_str().unwrap(),
            v["view_id"].as_str().unwrap(),
        );
        let view = data.view(o, k).unwrap();
        assert_eq!(view.rgb.width as u64, v["width"].as_u64().unwrap());
        let cloud = view.cloud();
        assert_eq!(
            cloud.len() as u64,
            v["n_scene_cloud_points"].as_u64().unwrap(),
            "{o}/{k}"
        );
        // The reference matches on the cloud cast to float32.
        let index = CloudIndex::build(&cloud.rounded_to_f32()).unwrap();
        let want = v["scene_grasp_points_px"].as_array().unwrap();
        let fallback = v["scene_grasp_fallback"].as_array().unwrap();
        assert_eq!(view.grasps.len(), want.len());
        for (i, g) in view.grasps.iter().enumerate() {
            let gp = index.grasp_point(g, &gripper);
            let px = view.intrinsics.project(gp.point, MIN_Z).unwrap();
            close(&px, &f64s(&want[i]), &format!("{o}/{k} grasp {i}"));
            assert_eq!(
                matches!(gp.source, PointSource::Fallback { .. }),
                fallback[i].as_bool().unwrap()
            );
        }
    }
}

#[test]
fn taskgrasp_eval_triples_and_training_examples_equal_the_index() {
    let idx = index();
    let t = &idx["taskgrasp_image"];
    let data = TaskGraspImage::open(&fixture("datasets/taskgrasp-image")).unwrap();
    let mode = t["split"]["mode"].as_str().unwrap();
    let fold = t["split"]["fold"].as_u64().unwrap() as u32;
    let split = data.split(mode, fold).unwrap();
    for (key, got) in [
        ("train_tasks", &split.train_tasks),
        ("test_tasks", &split.test_tasks),
        ("val_tasks", &split.val_tasks),
    ] {
        let want: Vec<String> = serde_json::from_value(t["split"][key].clone()).unwrap();
        assert_eq!(got, &want, "{key}");
    }
    let (triples, dropped) = data.eval_triples(&split).unwrap();
    let want = t["eval_triples"].as_array().unwrap();
    assert_eq!(triples.len(), want.len());
    for (got, w) in triples.iter().zip(want) {
        let g = serde_json::to_value(got).unwrap();
        for key in [
            "object_id",
            "view_id",
            "task",
            "task_split",
            "task_text",
            "positives",
            "n_candidates",
        ] {
            assert_eq!(g[key], w[key], "{key} of {w}");
        }
        assert_eq!(got.prompt(), w["prompt"].as_str().unwrap());
        let random = got.positives.len() as f64 / got.n_candidates as f64;
        assert!((random - w["random_expected"].as_f64().unwrap()).abs() < 1e-12);
    }
    let dropped: Vec<serde_json::Value> = dropped
        .iter()
        .map(|d| serde_json::to_value(d).unwrap())
        .collect();
    let want_dropped = t["dropped_pairs"].as_array().unwrap();
    assert_eq!(dropped.len(), want_dropped.len());
    for w in want_dropped {
        assert!(dropped.contains(w), "{w} not dropped: {dropped:?}");
    }
    // Training examples: the whitelist's pairs, last positive wins; compared by id.
    let whitelist = data.split(mode, fold).unwrap().train_pairs;
    let examples = data.training_examples(&whitelist, Positives::Last).unwrap();
    let want = t["training_examples"].as_array().unwrap();
    assert_eq!(examples.len(), want.len());
    let ids: HashSet<&str> = examples.iter().map(|e| e.id.as_str()).collect();
    for w in want {
        assert!(ids.contains(w["id"].as_str().unwrap()), "{w}");
        let e = examples
            .iter()
            .find(|e| e.id == w["id"].as_str().unwrap())
            .unwrap();
        assert_eq!(
            e.image,
            Path::new("scans")
                .join(&e.object_id)
                .join(format!("{}_color.png", e.view_id))
        );
        assert_eq!(e.grasp_id as u64, w["grasp_id"].as_u64().unwrap());
        let pos: Vec<usize> = serde_json::from_value(w["positives_in_file_order"].clone()).unwrap();
        assert_eq!(e.positives_in_file_order, pos);
        assert_eq!(e.prompt, w["prompt"].as_str().unwrap());
        assert_eq!(e.target, w["target"].as_str().unwrap());
        close(&e.grasp_point, &f64s(&w["grasp_point"]), "grasp_point");
        close(
            &e.grasp_point_px,
            &f64s(&w["grasp_point_px"]),
            "grasp_point_px",
        );
        close(
            &e.point_percent,
            &f64s(&w["point_percent"]),
            "point_percent",
        );
        assert_eq!(e.fallback, w["fallback"].as_bool().unwrap());
    }
    // Every positive, on request: one example per positive of each pair.
    let all = data.training_examples(&whitelist, Positives::All).unwrap();
    let n_all: usize = want
        .iter()
        .map(|w| w["positives_in_file_order"].as_array().unwrap().len())
        .sum();
    assert_eq!(all.len(), n_all);
}
