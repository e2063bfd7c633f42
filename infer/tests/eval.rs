//! `graspmolmo eval prism` and `eval taskgrasp-image` on the fixture datasets: with the pointer
//! model every chosen index equals the matcher run independently on the reported point, and
//! `correct` and every aggregate follow from the lines; the random baseline's expectation equals
//! the index; a SIGKILLed run resumes to the same summary; bad input is a typed error or a
//! counted failure naming the file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use graspmolmo_data::datasets::prism::{Prism, FAR_CLIP};
use graspmolmo_data::datasets::taskgrasp::TaskGraspImage;
use graspmolmo_infer::matcher::{match_grasp, MatchOptions};
use graspmolmo_tests::{copy_dir, fixture, read_json};

use crate::bin;

/// A writable copy of the fixture datasets (the tar index is cached beside the data).
fn datasets() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("datasets");
    copy_dir(&fixture("datasets"), &root);
    (dir, root)
}

fn eval(args: &[&str], data: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("eval")
        .args(args)
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out);
    c
}

fn pointer() -> String {
    fixture("molmo-tiny-pointer").display().to_string()
}

fn lines(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("results.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

fn run_ok(mut c: Command) -> std::process::Output {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

#[test]
fn prism_with_the_pointer_model_follows_the_matcher_and_the_index() {
    let idx = read_json("datasets/datasets.json");
    let (_tmp, root) = datasets();
    let out = root.parent().unwrap().join("out-prism");
    let data_dir = root.join("prism");
    let o = run_ok({
        let mut c = eval(&["prism", "--model", &pointer()], &data_dir, &out);
        c.args(["--max-new-tokens", "64", "--json"]);
        c
    });
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(printed, summary(&out));
    let results = lines(&out);
    let want = idx["prism"]["test_rows"].as_array().unwrap();
    assert_eq!(results.len(), want.len());
    let data = Prism::open(&data_dir).unwrap();
    let mut correct = 0;
    let mut by_cat: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (l, w) in results.iter().zip(want) {
        assert_eq!(l["row"], w["row"]);
        assert_eq!(l["task"], w["task"]);
        if let Some(reason) = w["expected_failure"].as_str() {
            assert!(l["error"].as_str().unwrap().starts_with(reason), "{l}");
            assert_eq!(l["correct"], false);
            *by_cat.entry("unknown".into()).or_default() = {
                let e = by_cat.get("unknown").copied().unwrap_or_default();
                (e.0 + 1, e.1)
            };
            continue;
        }
        assert!(l["error"].is_null(), "{l}");
        assert_eq!(l["label"], w["label"]);
        assert_eq!(l["candidates"], w["n_candidates"]);
        // The matcher, run here on the reported point, picks the reported candidate.
        let view = data
            .scene(w["scene_path"].as_str().unwrap())
            .unwrap()
            .view(w["view_id"].as_str().unwrap())
            .unwrap();
        let p = &l["point"];
        let px = [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()];
        let m = match_grasp(
            &view.cloud(FAR_CLIP),
            &view.intrinsics,
            &view.candidates(),
            px,
            &MatchOptions::default(),
        )
        .unwrap();
        assert_eq!(l["chosen"].as_u64().unwrap() as usize, m.chosen, "{l}");
        let ok = m.chosen as u64 == w["label"].as_u64().unwrap();
        assert_eq!(l["correct"], ok);
        correct += ok as usize;
        let e = by_cat
            .entry(w["category"].as_str().unwrap().into())
            .or_default();
        e.0 += 1;
        e.1 += ok as usize;
    }
    let s = summary(&out);
    let ts = &idx["prism"]["test_summary"];
    assert_eq!(s["samples"], ts["n_rows"]);
    assert_eq!(s["correct"].as_u64().unwrap() as usize, correct);
    assert!((s["top1"].as_f64().unwrap() - correct as f64 / want.len() as f64).abs() < 1e-12);
    assert!(
        (s["random_expected"].as_f64().unwrap() - ts["random_expected_all_rows"].as_f64().unwrap())
            .abs()
            < 1e-12
    );
    // Failures counted by reason, as the index lists them (missing_scene, corrupt_hdf5, ...).
    let mut by_reason: BTreeMap<String, u64> = BTreeMap::new();
    for f in ts["failures"].as_array().unwrap() {
        *by_reason
            .entry(f["reason"].as_str().unwrap().into())
            .or_default() += 1;
    }
    assert_eq!(
        by_reason.values().sum::<u64>(),
        ts["n_failures"].as_u64().unwrap()
    );
    let reported: BTreeMap<String, u64> = s["failures"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
                .filter(|(_, n)| *n > 0)
                .collect()
        })
        .unwrap_or_default();
    assert_eq!(reported, by_reason, "{s}");
    for (cat, (n, c)) in by_cat {
        assert_eq!(
            s["groups"][&cat]["samples"].as_u64().unwrap() as usize,
            n,
            "{cat}"
        );
        assert_eq!(
            s["groups"][&cat]["correct"].as_u64().unwrap() as usize,
            c,
            "{cat}"
        );
    }
    let chart = graspmolmo_data::RgbImage::open(out.join("chart.png")).unwrap();
    assert!(chart.width > 0 && chart.data.iter().any(|&v| v != 255));
}

#[test]
fn taskgrasp_with_the_pointer_model_follows_the_matcher_and_the_index() {
    let idx = read_json("datasets/datasets.json");
    let t = &idx["taskgrasp_image"];
    let (_tmp, root) = datasets();
    let out = root.parent().unwrap().join("out-tg");
    let data_dir = root.join("taskgrasp-image");
    run_ok({
        let mut c = eval(&["taskgrasp-image", "--model", &pointer()], &data_dir, &out);
        c.args(["--max-new-tokens", "64"]);
        c
    });
    let results = lines(&out);
    let want = t["eval_triples"].as_array().unwrap();
    assert_eq!(results.len(), want.len());
    let data = TaskGraspImage::open(&data_dir).unwrap();
    let mut per_task: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    let mut correct = 0;
    for (l, w) in results.iter().zip(want) {
        assert_eq!(l["object"], w["object_id"]);
        assert_eq!(l["view"], w["view_id"]);
        assert_eq!(l["task"], w["task"]);
        assert_eq!(l["positives"], w["positives"]);
        assert_eq!(l["candidates"], w["n_candidates"]);
        let view = data
            .view(
                w["object_id"].as_str().unwrap(),
                w["view_id"].as_str().unwrap(),
            )
            .unwrap();
        let p = &l["point"];
        let px = [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()];
        let m = match_grasp(
            &view.cloud(),
            &view.intrinsics,
            &view.grasps,
            px,
            &MatchOptions::default(),
        )
        .unwrap();
        assert_eq!(l["chosen"].as_u64().unwrap() as usize, m.chosen);
        let ok = w["positives"]
            .as_array()
            .unwrap()
            .iter()
            .any(|g| g.as_u64() == Some(m.chosen as u64));
        assert_eq!(l["correct"], ok);
        correct += ok as usize;
        let e = per_task
            .entry(w["task"].as_str().unwrap().into())
            .or_default();
        e.0 += 1.0;
        e.1 += ok as u8 as f64;
    }
    let s = summary(&out);
    let es = &t["eval_summary"];
    assert_eq!(s["samples"], es["n_triples"]);
    let micro = correct as f64 / want.len() as f64;
    assert!((s["top1_micro"].as_f64().unwrap() - micro).abs() < 1e-12);
    let mean = per_task.values().map(|(n, c)| c / n).sum::<f64>() / per_task.len() as f64;
    assert!((s["top1_task_mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    assert!(
        (s["random_expected"].as_f64().unwrap() - es["random_expected_micro"].as_f64().unwrap())
            .abs()
            < 1e-12
    );
    assert!(
        (s["random_expected_task_mean"].as_f64().unwrap()
            - es["random_expected_per_task_mean"].as_f64().unwrap())
        .abs()
            < 1e-12
    );
    for (task, w) in es["per_task"].as_object().unwrap() {
        assert_eq!(s["groups"][task]["samples"], w["n_triples"]);
        assert!(
            (s["groups"][task]["random_expected"].as_f64().unwrap()
                - w["random_expected"].as_f64().unwrap())
            .abs()
                < 1e-12
        );
    }
}

#[test]
fn the_random_baseline_draws_from_the_candidates_and_reports_the_analytic_expectation() {
    let idx = read_json("datasets/datasets.json");
    let (_tmp, root) = datasets();
    for (bench, sub, key) in [
        ("prism", "prism", "random_expected_all_rows"),
        (
            "taskgrasp-image",
            "taskgrasp-image",
            "random_expected_micro",
        ),
    ] {
        let out = root.parent().unwrap().join(format!("out-random-{bench}"));
        run_ok(eval(
            &[bench, "--baseline", "random", "--seed", "3"],
            &root.join(sub),
            &out,
        ));
        let s = summary(&out);
        let want = if bench == "prism" {
            idx["prism"]["test_summary"][key].as_f64().unwrap()
        } else {
            idx["taskgrasp_image"]["eval_summary"][key]
                .as_f64()
                .unwrap()
        };
        assert!(
            (s["random_expected"].as_f64().unwrap() - want).abs() < 1e-12,
            "{bench}"
        );
        for l in lines(&out) {
            if l["error"].is_null() {
                assert!(l["chosen"].as_u64().unwrap() < l["candidates"].as_u64().unwrap());
                assert!(l["point"].is_null());
            }
        }
        // Existing results are never overwritten without --resume.
        let o = eval(&[bench, "--baseline", "random"], &root.join(sub), &out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    }
}

/// Pointing exactly at each label's grasp point selects the label wherever the index says so.
#[test]
fn the_oracle_reaches_the_index_oracle_accuracy() {
    let idx = read_json("datasets/datasets.json");
    let (_tmp, root) = datasets();
    for (bench, sub, want) in [
        (
            "prism",
            "prism",
            &idx["prism"]["test_summary"]["label_px_oracle_correct"],
        ),
        (
            "taskgrasp-image",
            "taskgrasp-image",
            &idx["taskgrasp_image"]["eval_summary"]["oracle_correct"],
        ),
    ] {
        let out = root.parent().unwrap().join(format!("out-oracle-{bench}"));
        run_ok(eval(
            &[bench, "--baseline", "oracle"],
            &root.join(sub),
            &out,
        ));
        assert_eq!(&summary(&out)["correct"], want, "{bench}");
    }
}

#[test]
fn a_killed_run_resumes_to_the_same_summary() {
    let (_tmp, root) = datasets();
    let data_dir = root.join("prism");
    let whole = root.parent().unwrap().join("whole");
    let args = ["prism", "--model", &pointer(), "--max-new-tokens", "64"];
    run_ok(eval(&args, &data_dir, &whole));
    let killed = root.parent().unwrap().join("killed");
    let mut child = eval(&args, &data_dir, &killed)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let results = killed.join("results.jsonl");
    let start = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(&results).map_or(0, |t| t.lines().count());
        if n >= 3 || start.elapsed().as_secs() > 120 {
            break;
        }
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    // SIGKILL (no chance to clean up), then a torn line as a kill mid-write leaves.
    let _ = child.kill();
    let _ = child.wait();
    let before = std::fs::read_to_string(&results).unwrap();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&results)
        .unwrap();
    std::io::Write::write_all(&mut f, br#"{"row": 17, "scene_id": "ab"#).unwrap();
    drop(f);
    let n_rows = read_json("datasets/datasets.json")["prism"]["test_rows"]
        .as_array()
        .unwrap()
        .len();
    assert!(!killed.join("summary.json").exists() || before.lines().count() == n_rows);
    let mut resume = eval(&args, &data_dir, &killed);
    resume.arg("--resume");
    run_ok(resume);
    assert_eq!(
        std::fs::read(killed.join("summary.json")).unwrap(),
        std::fs::read(whole.join("summary.json")).unwrap()
    );
    let text = std::fs::read_to_string(&results).unwrap();
    let rows: Vec<u64> = text
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["row"]
                .as_u64()
                .unwrap()
        })
        .collect();
    let mut unique = rows.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), rows.len(), "duplicate rows: {rows:?}");
    assert_eq!(rows.len(), lines(&whole).len());
    // The same lines as the uninterrupted run, in the same order.
    assert_eq!(
        text,
        std::fs::read_to_string(whole.join("results.jsonl")).unwrap()
    );
}

#[test]
fn bad_input_is_a_typed_error_or_a_counted_failure_naming_the_file() {
    let (_tmp, root) = datasets();
    let prism = root.join("prism");
    let out = |n: &str| root.parent().unwrap().join(n);
    let run = |data: &Path, o: &Path| {
        eval(&["prism", "--baseline", "random"], data, o)
            .output()
            .unwrap()
    };
    // A folder without test.csv.
    let empty = root.parent().unwrap().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run(&empty, &out("o1"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("test.csv") && err.contains("does not exist"),
        "{err}"
    );
    // A CSV with a missing column.
    let csv = prism.join("test.csv");
    let original = std::fs::read_to_string(&csv).unwrap();
    std::fs::write(
        &csv,
        original.replacen("matching_grasp_desc", "matching_desc", 1),
    )
    .unwrap();
    let o = run(&prism, &out("o2"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("test.csv") && err.contains("matching_grasp_desc"),
        "{err}"
    );
    std::fs::write(&csv, &original).unwrap();
    // A tar that is not a tar.
    let bogus = prism.join("PRISM-test/bogus_shard.tar");
    std::fs::write(&bogus, vec![b'x'; 1500]).unwrap();
    let o = run(&prism, &out("o3"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("bogus_shard.tar") && err.contains("not a tar"),
        "{err}"
    );
    std::fs::remove_file(&bogus).unwrap();
    // A truncated HDF5 inside a tar: that scene's rows fail as corrupt_hdf5, named; others run.
    let idx = read_json("datasets/datasets.json");
    let scene = &idx["prism"]["scenes"][0];
    let tar = prism.join(scene["tar"].as_str().unwrap());
    let data = Prism::open(&prism).unwrap();
    let member = data
        .index
        .get(scene["scene_path"].as_str().unwrap())
        .unwrap()
        .clone();
    drop(data);
    let mut bytes = std::fs::read(&tar).unwrap();
    // Zero everything after the member's first 48 bytes (the superblock signature survives, the
    // object headers do not: as a truncated, zero-filled file reads).
    let (a, b) = (
        member.offset as usize + 48,
        (member.offset + member.size) as usize,
    );
    bytes[a..b].iter_mut().for_each(|v| *v = 0);
    std::fs::write(&tar, &bytes).unwrap();
    let o = run(&prism, &out("o4"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let results = lines(&out("o4"));
    let bad: Vec<&serde_json::Value> = results
        .iter()
        .filter(|l| l["scene_id"] == scene["scene_id"])
        .collect();
    assert!(!bad.is_empty());
    for l in &bad {
        let e = l["error"].as_str().unwrap();
        assert!(e.starts_with("corrupt_hdf5"), "{e}");
        assert!(e.contains(scene["scene_path"].as_str().unwrap()), "{e}");
        assert_eq!(l["correct"], false);
    }
    assert!(results.iter().any(|l| l["error"].is_null()));
    // A tar cut off in the middle of a member (an interrupted download): that scene fails,
    // saying where the tar ends.
    let cut = member.offset as usize + member.size as usize / 2;
    std::fs::write(&tar, &bytes[..cut]).unwrap();
    let o = run(&prism, &out("o5"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let results = lines(&out("o5"));
    let cut_rows: Vec<&serde_json::Value> = results
        .iter()
        .filter(|l| l["scene_id"] == scene["scene_id"])
        .collect();
    assert!(!cut_rows.is_empty());
    for l in cut_rows {
        let e = l["error"].as_str().unwrap();
        assert!(
            e.starts_with("corrupt_hdf5") && e.contains("the tar ends"),
            "{e}"
        );
    }
}
