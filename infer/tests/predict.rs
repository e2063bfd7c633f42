//! `graspmolmo predict` / `demo` end to end on the pointer fixture (a tiny Molmo whose greedy answer
//! is a constant GraspMolmo-style point), resolved by repo id from a hub-cache layout offline; the
//! `NoPoint` outcome of the random tiny model; offline errors; one encoding for several tasks.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device};
use graspmolmo_data::npy::encode_f64;
use graspmolmo_data::RgbImage;
use graspmolmo_infer::matcher::{match_grasp, MatchOptions};
use graspmolmo_infer::{FrameRef, GraspPredictor, PredictOptions};
use graspmolmo_tests::grasp_match::Fixture;
use graspmolmo_tests::{fixture, read_json};
use graspmolmo_weights::hub::ModelSource;

use crate::bin;

/// A hub cache holding `model_dir` as `allenai/GraspMolmo` at a fake commit, like the Python tools lay it out.
fn hub_cache(model_dir: &Path) -> tempfile::TempDir {
    let home = tempfile::tempdir().unwrap();
    let repo = home.path().join("hub/models--allenai--GraspMolmo");
    let commit = "0123456789abcdef0123456789abcdef01234567";
    let snap = repo.join("snapshots").join(commit);
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), commit).unwrap();
    for e in std::fs::read_dir(model_dir).unwrap() {
        let e = e.unwrap();
        let name = e.file_name();
        if name.to_string_lossy().ends_with(".json")
            || name.to_string_lossy().ends_with(".safetensors")
        {
            std::fs::copy(e.path(), snap.join(&name)).unwrap();
        }
    }
    home
}

/// The grasp-match scene as files: rgb.png, depth.npy (metres), K.json, grasps.npy.
struct Scene {
    dir: tempfile::TempDir,
    fx: Fixture,
}

impl Scene {
    fn new() -> Self {
        let s = Self {
            dir: tempfile::tempdir().unwrap(),
            fx: Fixture::load(),
        };
        for key in ["depth", "grasps"] {
            s.fx.write_npy(s.dir.path(), key);
        }
        std::fs::write(s.path("K.json"), s.fx.intrinsics_json()).unwrap();
        std::fs::copy(fixture("grasp-match/rgb.png"), s.path("rgb.png")).unwrap();
        s
    }
    fn path(&self, n: &str) -> PathBuf {
        self.dir.path().join(n)
    }
    fn predict(&self, model: &str, task: &str) -> Command {
        self.predict_with(
            model,
            task,
            &self.path("rgb.png"),
            &self.path("depth.npy"),
            &self.path("grasps.npy"),
        )
    }
    fn predict_with(
        &self,
        model: &str,
        task: &str,
        rgb: &Path,
        depth: &Path,
        grasps: &Path,
    ) -> Command {
        let mut c = bin();
        c.args([
            "predict",
            "--model",
            model,
            "--task",
            task,
            "--depth-scale",
            "1",
            "--json",
        ]);
        c.arg("--rgb").arg(rgb).arg("--depth").arg(depth);
        c.arg("--intrinsics")
            .arg(self.path("K.json"))
            .arg("--grasps")
            .arg(grasps);
        c
    }
}

/// The pointer fixture's case on `grasp-match/rgb.png`.
fn pointer_case() -> serde_json::Value {
    let out = read_json("molmo-tiny-pointer/outputs.json");
    out["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["image"] == "grasp-match/rgb.png")
        .expect("grasp-match case")
        .clone()
}

/// `out` (predict --json) is the pointer fixture's reference answer for `case`: text, tokens,
/// description, point, pixel and the matcher's grasp.
fn assert_reference_answer(scene: &Scene, out: &std::process::Output, case: &serde_json::Value) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let p: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(p["text"], case["greedy_text"]);
    let want_tokens: Vec<u64> = case["greedy_new_tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let got_tokens: Vec<u64> = p["token_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(got_tokens, want_tokens);
    let text = case["greedy_text"].as_str().unwrap();
    let before_point = text[..text.find("<point").unwrap()].trim();
    assert_eq!(p["description"].as_str(), Some(before_point));
    let (x, y) = (
        p["point"]["x"].as_f64().unwrap(),
        p["point"]["y"].as_f64().unwrap(),
    );
    assert_eq!(
        [x, y],
        [
            case["point_0_100"][0].as_f64().unwrap(),
            case["point_0_100"][1].as_f64().unwrap()
        ]
    );
    let px = [
        p["point"]["pixel"][0].as_f64().unwrap(),
        p["point"]["pixel"][1].as_f64().unwrap(),
    ];
    assert_eq!(
        px,
        [
            case["point_px"][0].as_f64().unwrap(),
            case["point_px"][1].as_f64().unwrap()
        ]
    );
    // The chosen index is the matcher's answer on that point, computed here independently.
    let independent = match_grasp(
        &scene.fx.cloud(),
        &scene.fx.intrinsics(),
        &scene.fx.grasps(),
        px,
        &MatchOptions::default(),
    )
    .unwrap();
    assert_eq!(p["outcome"]["status"], "chosen");
    assert_eq!(
        p["outcome"]["index"].as_u64().unwrap() as usize,
        independent.chosen
    );
    assert_eq!(p["outcome"]["index"], case["grasp_match"]["grasp_idx"]);
}

#[test]
fn predict_by_repo_id_from_the_hub_cache_offline() {
    let case = pointer_case();
    let scene = Scene::new();
    let home = hub_cache(&fixture("molmo-tiny-pointer"));
    let out = scene
        .predict("allenai/GraspMolmo", case["task"].as_str().unwrap())
        .env("HF_HOME", home.path())
        .env_remove("HF_HUB_CACHE")
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert_reference_answer(&scene, &out, &case);
}

/// `graspmolmo quantize --model MODEL --to TO --out OUT`.
fn quantize(model: &Path, to: &str, out: &Path) -> Command {
    let mut c = bin();
    c.arg("quantize").arg("--model").arg(model);
    c.args(["--to", to]).arg("--out").arg(out);
    c
}

/// The pointer fixture's answer is unchanged with the weights in bf16 and with a q8 or q4
/// decoder, quantized while loading (`--dtype`) or read from a `quantize` folder.
#[test]
fn the_pointer_answer_is_unchanged_in_bf16_q8_and_q4() {
    let case = pointer_case();
    let task = case["task"].as_str().unwrap();
    let scene = Scene::new();
    let model = fixture("molmo-tiny-pointer");
    let model = model.to_str().unwrap();
    for dtype in ["bf16", "q8", "q4"] {
        let out = scene
            .predict(model, task)
            .args(["--dtype", dtype])
            .output()
            .unwrap();
        assert_reference_answer(&scene, &out, &case);
    }
    for to in ["q8", "q4"] {
        let dir = scene.path(&format!("pointer-{to}"));
        let o = quantize(Path::new(model), to, &dir)
            .arg("--json")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let quantized = if to == "q8" { "Q8_0" } else { "Q4_0" };
        assert!(
            report["tensors"][quantized].as_u64().unwrap() >= 2,
            "{report}"
        );
        assert!(dir.join("model.gguf").is_file() && dir.join("tokenizer.json").is_file());
        assert!(!dir.join("model.safetensors").exists());
        let out = scene.predict(dir.to_str().unwrap(), task).output().unwrap();
        assert_reference_answer(&scene, &out, &case);
    }
}

/// A quantized folder is validated like any checkpoint: another quantization than the stored
/// one, a truncated file and a config that does not match are typed errors (exit 2) naming what
/// is wrong; an existing --out is refused.
#[test]
fn quantized_folders_are_validated() {
    let scene = Scene::new();
    let model = fixture("molmo-tiny-pointer");
    let q8 = scene.path("q8");
    let o = quantize(&model, "q8", &q8).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run = |dir: &Path, extra: &[&str]| {
        let o = scene
            .predict(dir.to_str().unwrap(), "pour me some tea")
            .args(extra)
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (code, err) = run(&q8, &["--dtype", "q4"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("holds q8 weights") && err.contains("q4"),
        "{err}"
    );

    let copy = |name: &str| {
        let d = scene.path(name);
        std::fs::create_dir(&d).unwrap();
        for e in std::fs::read_dir(&q8).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
        }
        d
    };
    let cut = copy("cut");
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(cut.join("model.gguf"))
        .unwrap();
    let len = f.metadata().unwrap().len();
    f.set_len(len * 2 / 3).unwrap();
    let (code, err) = run(&cut, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("truncated: tensor model."), "{err}");

    // A config that declares one layer fewer than the file holds: the last block's tensors are
    // named as unexpected (the layer count is the fixture's, read from its config).
    let fewer = copy("fewer-layers");
    let mut cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fewer.join("config.json")).unwrap()).unwrap();
    let layers = cfg["num_hidden_layers"]
        .as_u64()
        .expect("num_hidden_layers");
    assert!(layers >= 1, "the fixture model needs at least one layer");
    cfg["num_hidden_layers"] = (layers - 1).into();
    std::fs::write(
        fewer.join("config.json"),
        serde_json::to_vec_pretty(&cfg).unwrap(),
    )
    .unwrap();
    let (code, err) = run(&fewer, &[]);
    assert_eq!(code, Some(2), "{err}");
    let last = layers - 1;
    assert!(
        err.contains(&format!(
            "unexpected tensor model.transformer.blocks.{last}.att_proj.weight"
        )),
        "{err}"
    );

    let o = quantize(&model, "q4", &q8).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already exists"));
}

#[test]
fn random_model_reports_no_point() {
    let scene = Scene::new();
    let out = scene
        .predict(fixture("molmo-tiny").to_str().unwrap(), "pour me some tea")
        .args(["--max-new-tokens", "8"])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let p: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(p["outcome"]["status"], "no_point");
    assert_eq!(p["outcome"]["raw_text"], p["text"]);
    assert!(!p["text"].as_str().unwrap().is_empty());
}

#[test]
fn offline_without_cache_is_a_clear_error_and_writes_nothing() {
    let scene = Scene::new();
    let home = tempfile::tempdir().unwrap();
    let out_dir = home.path().join("out");
    let out = scene
        .predict("allenai/GraspMolmo", "pour me some tea")
        .arg("--out")
        .arg(&out_dir)
        .env("HF_HOME", home.path())
        .env_remove("HF_HUB_CACHE")
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    for needle in [
        "allenai/GraspMolmo",
        "config.json",
        "HF_HUB_OFFLINE",
        "HF_HOME",
        "HF_HUB_CACHE",
    ] {
        assert!(err.contains(needle), "{needle} not in: {err}");
    }
    assert!(!out_dir.exists());
}

#[test]
fn bad_inputs_exit_with_code_2() {
    let scene = Scene::new();
    let model = fixture("molmo-tiny-pointer");
    let model = model.to_str().unwrap();
    // Every size comes from the fixture: the depth is [H, W] (the RGB's size).
    let (h, w) = match scene.fx.dims("depth")[..] {
        [h, w] => (h, w),
        ref d => panic!("grasp-match depth has shape {d:?}, expected [H, W]"),
    };
    // RGB and depth of different sizes (one column more).
    let big = scene.path("big.png");
    std::fs::write(
        &big,
        RgbImage::from_raw(w + 1, h, vec![0; (w + 1) * h * 3])
            .unwrap()
            .encode_png()
            .unwrap(),
    )
    .unwrap();
    let out = scene
        .predict_with(
            model,
            "pour me some tea",
            &big,
            &scene.path("depth.npy"),
            &scene.path("grasps.npy"),
        )
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("same size"));
    // Depth all zero, of the RGB's size.
    let zero = scene.path("zero.npy");
    std::fs::write(
        &zero,
        encode_f64(&zero, &[h, w], &vec![0.0; h * w]).unwrap(),
    )
    .unwrap();
    let out = scene
        .predict_with(
            model,
            "pour me some tea",
            &scene.path("rgb.png"),
            &zero,
            &scene.path("grasps.npy"),
        )
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("cloud"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Grasps of the wrong shape.
    let bad = scene.path("bad_grasps.npy");
    std::fs::write(&bad, encode_f64(&bad, &[3, 4], &[0.0; 12]).unwrap()).unwrap();
    let out = scene
        .predict_with(
            model,
            "pour me some tea",
            &scene.path("rgb.png"),
            &scene.path("depth.npy"),
            &bad,
        )
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("[N, 4, 4]"));
    // An empty task and a task of 10,000 characters (rejected, documented).
    for task in ["   ".to_string(), "a".repeat(10_000)] {
        let out = scene.predict(model, &task).output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&out.stderr).contains("task"));
    }
}

#[test]
fn predict_many_encodes_once_and_equals_single_predictions() {
    let scene = Scene::new();
    let source = ModelSource::Dir(fixture("molmo-tiny-pointer"));
    let opts = PredictOptions {
        generation: graspmolmo_model::GenerationConfig {
            max_new_tokens: 64,
            ..Default::default()
        },
        ..Default::default()
    };
    let predictor = GraspPredictor::load(&source, DType::F32, &Device::Cpu, opts).unwrap();
    let rgb = RgbImage::open(scene.path("rgb.png")).unwrap();
    let (cloud, k, grasps) = (scene.fx.cloud(), scene.fx.intrinsics(), scene.fx.grasps());
    let frame = FrameRef {
        rgb: &rgb,
        cloud: &cloud,
        intrinsics: &k,
    };
    let tasks = ["hold the bottle", "open the bottle"];
    let before = predictor.runner.model.vision_encodings();
    let both = predictor
        .predict_many(frame, &tasks, &[&grasps, &grasps[..grasps.len() / 2]])
        .unwrap();
    assert_eq!(predictor.runner.model.vision_encodings() - before, 1);
    assert!(both.iter().all(|p| !p.timings.prefix_cached));
    // The same frame again: its prefix comes from the cache (no vision encoding), the answers
    // are the same, and each equals the one-pass run of its whole prompt (no prefix).
    for (task, (p, set)) in tasks
        .iter()
        .zip(both.iter().zip([&grasps[..], &grasps[..grasps.len() / 2]]))
    {
        let single = predictor.predict(frame, task, set).unwrap();
        assert_eq!(&single, p);
        assert!(single.timings.prefix_cached);
        assert_eq!(single.timings.vision_ms, 0.0);
        assert!(p.chosen().is_some());
        let one_pass = predictor
            .runner
            .generate(Some(&rgb), &p.prompt, &predictor.options.generation)
            .unwrap();
        assert_eq!(one_pass.token_ids, p.token_ids, "{task}");
    }
    // Two singles and the two generate calls: one encoding each for the latter only.
    assert_eq!(predictor.runner.model.vision_encodings() - before, 3);
    let stats = predictor.prefixes.stats();
    assert_eq!((stats.entries, stats.hits, stats.misses), (1, 2, 1));
    // Without a cache every call encodes the frame again, with the same answers.
    let uncached =
        GraspPredictor::load(&source, DType::F32, &Device::Cpu, predictor.options.clone())
            .unwrap()
            .with_prefix_cache(0);
    for _ in 0..2 {
        let again = uncached.predict(frame, tasks[0], &grasps).unwrap();
        assert_eq!(again, both[0]);
        assert!(!again.timings.prefix_cached);
    }
    assert_eq!(uncached.runner.model.vision_encodings(), 2);

    // Speculative decoding (drafts from the prompt, then from the earlier answers): the same
    // predictions, call after call.
    let mut drafting = predictor.options.clone();
    drafting.generation.draft = Some(Default::default());
    let speculative = GraspPredictor::load(&source, DType::F32, &Device::Cpu, drafting).unwrap();
    for _ in 0..2 {
        let again = speculative
            .predict_many(frame, &tasks, &[&grasps, &grasps[..grasps.len() / 2]])
            .unwrap();
        assert_eq!(again, both);
    }
}

#[test]
fn demo_writes_the_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .arg("demo")
        .arg("--model")
        .arg(fixture("molmo-tiny-pointer"))
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let p: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("prediction.json")).unwrap())
            .unwrap();
    let chosen = p["outcome"]["index"].as_u64().expect("a chosen grasp") as usize;
    // The sample scene is plausible: no warning.
    assert_eq!(p["outcome"]["warnings"], serde_json::json!([]));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("warning"));
    let overlay = RgbImage::open(dir.path().join("overlay.png")).unwrap();
    let scene = graspmolmo_data::sample_scene::generate();
    assert_eq!(
        (overlay.width, overlay.height),
        (scene.rgb.width, scene.rgb.height)
    );
    // The predicted point's ring is drawn (green) and the chosen grasp's fingers (blue).
    let px = [
        p["point"]["pixel"][0].as_f64().unwrap(),
        p["point"]["pixel"][1].as_f64().unwrap(),
    ];
    let at = |x: usize, y: usize| {
        &overlay.data[(y * overlay.width + x) * 3..(y * overlay.width + x) * 3 + 3]
    };
    assert_eq!(
        at(px[0].round() as usize + 6, px[1].round() as usize),
        [40, 220, 60]
    );
    assert!(
        overlay.data.chunks_exact(3).any(|c| c == [40, 90, 255]),
        "chosen grasp {chosen} not drawn"
    );
}

#[test]
fn committed_sample_scene_is_what_the_generator_makes() {
    let scene = graspmolmo_data::sample_scene::generate();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/sample-scene");
    for (name, bytes) in graspmolmo_data::sample_scene::files(&scene).unwrap() {
        let committed = std::fs::read(root.join(name)).unwrap();
        assert!(
            committed == bytes,
            "assets/sample-scene/{name} differs from the generator's output"
        );
    }
    // The built-in copy (what demo and the service read) decodes to the generator's scene.
    let built_in = graspmolmo_data::sample_scene::SAMPLE_SCENE
        .decode()
        .unwrap();
    assert_eq!(built_in.rgb, scene.rgb);
    let mm: Vec<u16> = built_in
        .depth
        .data
        .iter()
        .map(|&d| (d as f64 * 1000.0).round() as u16)
        .collect();
    assert_eq!(mm, scene.depth_mm);
    assert_eq!(built_in.intrinsics, scene.intrinsics);
    assert_eq!(built_in.grasps.len(), scene.grasps.len());
    for (a, b) in built_in.grasps.iter().zip(&scene.grasps) {
        for (ra, rb) in a.m.iter().zip(&b.m) {
            for (x, y) in ra.iter().zip(rb) {
                assert!(
                    (x - y).abs() < 1e-12,
                    "a built-in grasp differs: {x} vs {y}"
                );
            }
        }
    }
    // Candidates are rigid and lie on the objects: most have cloud points in their finger volume.
    let cloud = scene.depth().to_cloud(&scene.intrinsics);
    let index = graspmolmo_infer::matcher::CloudIndex::build(&cloud).unwrap();
    let in_volume = scene
        .grasps
        .iter()
        .filter(|g| {
            g.check_rigid().is_ok()
                && matches!(
                    index.grasp_point(g, &Default::default()).source,
                    graspmolmo_infer::matcher::PointSource::InVolume { .. }
                )
        })
        .count();
    assert!(
        in_volume * 10 >= scene.grasps.len() * 7,
        "only {in_volume} of {} grasps touch the scene",
        scene.grasps.len()
    );
}

/// A wrong `--model` folder is reported as such, not as the first file a loader opens.
#[test]
fn a_missing_or_non_model_folder_is_named_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nonexistent");
    let not_a_model = dir.path().join("empty");
    std::fs::create_dir(&not_a_model).unwrap();
    std::fs::copy(
        fixture("molmo-tiny-pointer/tokenizer.json"),
        not_a_model.join("tokenizer.json"),
    )
    .unwrap();
    for (model, needle) in [
        (&missing, "does not exist"),
        (&not_a_model, "is not a model: it has no config.json"),
    ] {
        for sub in ["demo", "generate"] {
            let mut c = bin();
            c.arg(sub).arg("--model").arg(model);
            if sub == "generate" {
                c.args(["--prompt", "hello"]);
            } else {
                c.arg("--out").arg(dir.path().join("out"));
            }
            let out = c.output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{sub}: {err}");
            assert!(
                err.contains(&format!("model folder {}", model.display())) && err.contains(needle),
                "{sub}: {err}"
            );
            assert!(!err.contains("file not found"), "{sub}: {err}");
        }
    }
    assert!(!dir.path().join("out").exists());
}

/// `bad_inputs_exit_with_code_2` takes every size from the fixture files: run it (in a child
/// process of this test binary) on a same-layout fixture set whose frame is 80x60 instead.
#[test]
fn bad_inputs_follow_another_fixture_set() {
    const CHILD: &str = "GRASPMOLMO_TEST_ALT_FIXTURES_CHILD";
    if std::env::var_os(CHILD).is_some() {
        return;
    }
    let alt = tempfile::tempdir().unwrap();
    let model = alt.path().join("molmo-tiny-pointer");
    std::fs::create_dir_all(&model).unwrap();
    for e in std::fs::read_dir(fixture("molmo-tiny-pointer")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
    }
    // The grasp-match frame resampled (nearest) to 80x60: depth and RGB.
    let (w, h) = (80usize, 60usize);
    let fx = Fixture::load();
    let (h0, w0) = (fx.dims("depth")[0], fx.dims("depth")[1]);
    let src = |x: usize, y: usize| (y * h0 / h, x * w0 / w);
    let depth0 = fx.f64s("depth");
    let depth: Vec<f64> = (0..h * w)
        .map(|i| {
            let (y, x) = src(i % w, i / w);
            depth0[y * w0 + x]
        })
        .collect();
    let mut tensors = fx.tensors.clone();
    tensors.insert(
        "depth".into(),
        candle_core::Tensor::from_vec(depth, (h, w), &Device::Cpu).unwrap(),
    );
    let gm = alt.path().join("grasp-match");
    std::fs::create_dir_all(&gm).unwrap();
    candle_core::safetensors::save(&tensors, gm.join("grasp_cases.safetensors")).unwrap();
    let rgb0 = RgbImage::open(fixture("grasp-match/rgb.png")).unwrap();
    let mut rgb = vec![0u8; w * h * 3];
    for (i, px) in rgb.chunks_exact_mut(3).enumerate() {
        let (y, x) = src(i % w, i / w);
        let s = (y * rgb0.width + x) * 3;
        px.copy_from_slice(&rgb0.data[s..s + 3]);
    }
    let png = RgbImage::from_raw(w, h, rgb).unwrap().encode_png().unwrap();
    std::fs::write(gm.join("rgb.png"), png).unwrap();
    // The test's name inside the one integration binary: `predict::bad_inputs_exit_with_code_2`.
    let name = module_path!().split_once("::").map_or("", |(_, m)| m);
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            &format!("{name}::bad_inputs_exit_with_code_2"),
            "--exact",
            "--nocapture",
        ])
        .env("GRASPMOLMO_FIXTURES", alt.path())
        .env(CHILD, "1")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && log.contains("1 passed"),
        "{log}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A depth in millimetres read as metres (no `--depth-scale`): `predict` answers, and warns that
/// the cloud and the candidates are probably in different units, in its output and its JSON.
#[test]
fn predict_warns_when_the_cloud_is_in_other_units() {
    let case = pointer_case();
    let scene = Scene::new();
    let depth = scene.fx.f64s("depth");
    let mm = scene.path("depth_mm.npy");
    let scaled: Vec<f64> = depth.iter().map(|v| v * 1000.0).collect();
    std::fs::write(
        &mm,
        encode_f64(&mm, &scene.fx.dims("depth"), &scaled).unwrap(),
    )
    .unwrap();
    let model = fixture("molmo-tiny-pointer");
    let out = scene
        .predict_with(
            model.to_str().unwrap(),
            case["task"].as_str().unwrap(),
            &scene.path("rgb.png"),
            &mm,
            &scene.path("grasps.npy"),
        )
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("warning") && err.contains("--depth-scale"),
        "{err}"
    );
    let p: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(p["outcome"]["status"], "chosen");
    assert_eq!(
        p["outcome"]["warnings"][0]["kind"],
        "cloud_far_from_candidates"
    );
}
