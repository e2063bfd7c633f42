//! The `graspmolmo` binary against the reference fixtures: `generate` reproduces the greedy
//! tokens, `inputs` reproduces the processor outputs, and errors exit with code 2.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use graspmolmo_tests::{fixture, read_json};

use crate::bin;

/// The PNG of a preprocess fixture named by its safetensors path (via preprocess_cases.json).
fn png_of(preprocess_fixture: &str) -> PathBuf {
    let stem = Path::new(preprocess_fixture)
        .file_stem()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    let cases = read_json("preprocess/preprocess_cases.json");
    fixture("preprocess").join(
        cases["images"][&stem]["png"]
            .as_str()
            .expect("png of the fixture image"),
    )
}

/// The first image of the preprocess fixture's index.
fn any_preprocess_png() -> PathBuf {
    let cases = read_json("preprocess/preprocess_cases.json");
    let (_, first) = cases["images"]
        .as_object()
        .and_then(|m| m.iter().next())
        .expect("preprocess_cases.json lists images");
    fixture("preprocess").join(first["png"].as_str().expect("png of the fixture image"))
}

#[test]
fn generate_prints_the_reference_greedy_tokens() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let case = &outputs["image_prompt"];
    let want: Vec<u64> = case["greedy_new_tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let logits_file = dir.path().join("logits.safetensors");
    let out = bin()
        .args(["generate", "--model"])
        .arg(fixture("molmo-tiny"))
        .arg("--image")
        .arg(png_of(case["preprocess_fixture"].as_str().unwrap()))
        .args([
            "--prompt",
            case["prompt"].as_str().unwrap(),
            "--max-new-tokens",
            &want.len().to_string(),
            "--json",
            "--logits",
        ])
        .arg(&logits_file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let got: Vec<u64> = json["token_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(got, want);
    assert!(json["text"].is_string() && json["points"].is_array());

    // --logits: one row per new token, row 0 the reference's logits at the prompt's last position.
    let written = candle_core::safetensors::load(&logits_file, &Device::Cpu).unwrap();
    let ids: Vec<u32> = written["token_ids"].to_vec1().unwrap();
    assert_eq!(ids.iter().map(|&i| i as u64).collect::<Vec<_>>(), want);
    let logits = &written["logits"];
    assert_eq!(logits.dims(), &[want.len(), 152064]);
    let refs = graspmolmo_tests::load_safetensors("molmo-tiny/image_prompt_outputs.safetensors");
    let positions: Vec<i64> = refs["logits_positions"].to_vec1().unwrap();
    let n_prompt = refs["input_ids"].dim(0).unwrap() as i64;
    let last = positions.iter().position(|&p| p == n_prompt - 1).unwrap();
    graspmolmo_tests::assert_close(
        "--logits row 0",
        &logits.get(0).unwrap().to_vec1::<f32>().unwrap(),
        &refs["logits_at_positions"]
            .get(last)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        1e-4,
    );
}

#[test]
fn inputs_reproduces_every_fixture_file() {
    let cases = read_json("preprocess/preprocess_cases.json");
    let prompt = cases["prompt"].as_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, case) in cases["images"].as_object().unwrap() {
        let out = dir.path().join(format!("{name}.safetensors"));
        let status = bin()
            .args(["inputs", "--model"])
            .arg(fixture("molmo-tiny"))
            .arg("--image")
            .arg(fixture("preprocess").join(case["png"].as_str().unwrap()))
            .args(["--prompt", prompt, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "{}",
            String::from_utf8_lossy(&status.stderr)
        );
        let ours: HashMap<String, Tensor> =
            candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
        let want: HashMap<String, Tensor> = candle_core::safetensors::load(
            fixture(format!("preprocess/{name}.safetensors")),
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(ours.len(), want.len());
        for (key, w) in &want {
            let o = &ours[key];
            assert_eq!((o.dtype(), o.dims()), (w.dtype(), w.dims()), "{name} {key}");
            let diff = (o.to_dtype(DType::F64).unwrap() - w.to_dtype(DType::F64).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            let tol = if key == "images" { 1e-5 } else { 0.0 };
            assert!(diff <= tol, "{name} {key} differs by {diff}");
        }
    }
}

#[test]
fn missing_model_exits_with_code_2() {
    let out = bin()
        .args([
            "generate",
            "--model",
            "/nonexistent/model",
            "--prompt",
            "hi",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/model"));
    let out = bin()
        .args(["inputs", "--model"])
        .arg(fixture("molmo-tiny"))
        .args([
            "--image",
            "/nonexistent/a.png",
            "--prompt",
            "hi",
            "--out",
            "/tmp/x.safetensors",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    // A folder that does not exist for the output: nothing is written, exit 2.
    let out = bin()
        .args(["inputs", "--model"])
        .arg(fixture("molmo-tiny"))
        .arg("--image")
        .arg(any_preprocess_png())
        .args(["--prompt", "hi", "--out", "/nonexistent/dir/x.safetensors"])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `graspmolmo match` on the grasp-match fixture: the reference's chosen index for every
/// predicted pixel, from a cloud file and from a depth file, and an overlay PNG.
#[test]
fn match_reproduces_the_reference_choices() {
    let fx = graspmolmo_tests::grasp_match::Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let cloud = fx.write_npy(dir.path(), "pc");
    let grasps = fx.write_npy(dir.path(), "grasps");
    let depth = fx.write_npy(dir.path(), "depth");
    std::fs::write(p("K.json"), fx.intrinsics_json()).unwrap();
    let f64s = |k: &str| fx.f64s(k);
    let pts = f64s("pred_points_px");
    let want = f64s("pred_grasp_idx");
    for (i, w) in want.iter().enumerate() {
        let point = format!("{},{}", pts[2 * i], pts[2 * i + 1]);
        for source in [
            ["--cloud", cloud.to_str().unwrap()],
            ["--depth", depth.to_str().unwrap()],
        ] {
            let mut cmd = bin();
            cmd.arg("match")
                .args(source)
                .args(["--depth-scale", "1"])
                .arg("--intrinsics")
                .arg(p("K.json"));
            cmd.arg("--grasps")
                .arg(&grasps)
                .args(["--point", &point, "--json"]);
            let out = cmd.output().unwrap();
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(
                json["chosen"].as_f64().unwrap(),
                *w,
                "prediction {i} via {}",
                source[0]
            );
            assert_eq!(
                json["ranking"].as_array().unwrap().len(),
                fx.dims("grasps")[0]
            );
        }
    }
    // The overlay: a new PNG of the RGB's size, drawn on.
    let overlay = p("overlay.png");
    let out = bin()
        .arg("match")
        .arg("--cloud")
        .arg(&cloud)
        .arg("--intrinsics")
        .arg(p("K.json"))
        .arg("--grasps")
        .arg(&grasps)
        .args(["--point", &format!("{},{}", pts[0], pts[1])])
        .arg("--rgb")
        .arg(fixture("grasp-match/rgb.png"))
        .arg("--overlay")
        .arg(&overlay)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let before = graspmolmo_data::RgbImage::open(fixture("grasp-match/rgb.png")).unwrap();
    let after = graspmolmo_data::RgbImage::open(&overlay).unwrap();
    assert_eq!((after.width, after.height), (before.width, before.height));
    assert_ne!(after.data, before.data);
    // Bad input: exit code 2 and nothing written.
    std::fs::write(p("K0.json"), r#"{"fx": 0, "fy": 1, "cx": 0, "cy": 0}"#).unwrap();
    let out = bin()
        .arg("match")
        .arg("--cloud")
        .arg(&cloud)
        .arg("--intrinsics")
        .arg(p("K0.json"))
        .arg("--grasps")
        .arg(&grasps)
        .args(["--point", "1,1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}

/// A cloud in millimetres against candidates in metres: `match` still answers (exactly, quickly)
/// but warns, in its output and its JSON; the fixture's own scene gives no warning.
#[test]
fn match_warns_when_the_cloud_is_far_from_every_candidate() {
    let fx = graspmolmo_tests::grasp_match::Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let grasps = fx.write_npy(dir.path(), "grasps");
    std::fs::write(dir.path().join("K.json"), fx.intrinsics_json()).unwrap();
    let pc = fx.f64s("pc");
    let mm = dir.path().join("pc_mm.npy");
    let scaled: Vec<f64> = pc.iter().map(|v| v * 1000.0).collect();
    std::fs::write(
        &mm,
        graspmolmo_data::npy::encode_f64(&mm, &fx.dims("pc"), &scaled).unwrap(),
    )
    .unwrap();
    let metres = fx.write_npy(dir.path(), "pc");
    let pts = fx.f64s("pred_points_px");
    let run = |cloud: &Path, json: bool| {
        let mut c = bin();
        c.arg("match").arg("--cloud").arg(cloud);
        c.arg("--intrinsics").arg(dir.path().join("K.json"));
        c.arg("--grasps").arg(&grasps);
        c.args(["--point", &format!("{},{}", pts[0], pts[1])]);
        if json {
            c.arg("--json");
        }
        c.output().unwrap()
    };
    for json in [false, true] {
        let out = run(&mm, json);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert!(
            err.contains("warning:") && err.contains("different units"),
            "{err}"
        );
        if json {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(v["warnings"][0]["kind"], "cloud_far_from_candidates");
            assert!(v["warnings"][0]["nearest_distance"].as_f64().unwrap() > 0.5);
        }
        let out = run(&metres, json);
        assert!(out.status.success());
        assert!(!String::from_utf8_lossy(&out.stderr).contains("warning"));
        if json {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(v["warnings"], serde_json::json!([]));
        }
    }
}

/// An 8-bit PNG given as depth is refused (exit 2, naming the file and what a depth input must
/// be); `--depth-8bit` reads its values as they are (129 -> 0.129 m at 0.001, not 33 m).
#[test]
fn an_8bit_depth_png_is_refused_unless_asked_for() {
    let fx = graspmolmo_tests::grasp_match::Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let grasps = fx.write_npy(dir.path(), "grasps");
    std::fs::write(dir.path().join("K.json"), fx.intrinsics_json()).unwrap();
    let (h, w) = (fx.dims("depth")[0], fx.dims("depth")[1]);
    let png = dir.path().join("depth8.png");
    image::GrayImage::from_pixel(w as u32, h as u32, image::Luma([129u8]))
        .save(&png)
        .unwrap();
    let run = |extra: &[&str]| {
        bin()
            .arg("match")
            .arg("--depth")
            .arg(&png)
            .arg("--intrinsics")
            .arg(dir.path().join("K.json"))
            .arg("--grasps")
            .arg(&grasps)
            .args(["--point", "10,10", "--json"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    for needle in [
        png.to_str().unwrap(),
        "8-bit",
        "16-bit",
        ".npy",
        "--depth-8bit",
    ] {
        assert!(err.contains(needle), "{needle} not in: {err}");
    }
    let out = run(&["--depth-8bit"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let z = v["ranking"][0]["grasp_point"][2].as_f64().unwrap();
    assert!((z - 0.129).abs() < 1e-6, "depth read as {z} m");
}

/// `bench write-model` streams a synthetic model: every tensor the config asks for, in the
/// requested dtype, with the synthetic backend's values, and the folder loads as a model.
#[test]
fn write_model_streams_every_tensor_in_the_requested_dtype() {
    use candle_nn::var_builder::SimpleBackend;
    let tiny = fixture("molmo-tiny");
    let cfg = graspmolmo_model::Config::from_file(tiny.join("config.json")).unwrap();
    for (arg, dtype) in [("bf16", DType::BF16), ("f32", DType::F32)] {
        let out = tempfile::tempdir().unwrap();
        let st = bin()
            .args(["bench", "write-model", "--tokenizer"])
            .arg(&tiny)
            .arg("--config")
            .arg(tiny.join("config.json"))
            .args(["--dtype", arg, "--out"])
            .arg(out.path())
            .status()
            .unwrap();
        assert!(st.success(), "write-model --dtype {arg}");
        let file = out.path().join("model.safetensors");
        let stored = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
        let expected = graspmolmo_model::loading::expected_tensors(&cfg).unwrap();
        assert_eq!(stored.len(), expected.len(), "tensor count ({arg})");
        let backend = graspmolmo_weights::SyntheticBackend::new(7, 0.02);
        for spec in &expected {
            let got = &stored[&spec.name];
            assert_eq!(got.dims(), spec.shape.as_slice(), "{}", spec.name);
            assert_eq!(got.dtype(), dtype, "{}", spec.name);
            let want = backend
                .get(
                    spec.shape.clone().into(),
                    &spec.name,
                    candle_nn::Init::Const(0.0),
                    dtype,
                    &Device::Cpu,
                )
                .unwrap();
            let diff = graspmolmo_tests::max_abs_diff(got, &want);
            assert_eq!(diff, 0.0, "{} differs from the synthetic values", spec.name);
        }
        graspmolmo_model::Molmo::from_dir(out.path(), DType::F32, &Device::Cpu)
            .expect("the written folder loads");
    }
    let out = tempfile::tempdir().unwrap();
    let refused = bin()
        .args(["bench", "write-model", "--tokenizer"])
        .arg(&tiny)
        .args(["--dtype", "q8", "--out"])
        .arg(out.path())
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("graspmolmo quantize"), "{err}");
}

/// `datagen assets` writes the procedural asset library: one JSON line per object, its mesh,
/// ACRONYM file and annotations on disk.
#[test]
fn datagen_assets_writes_the_procedural_library() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .args([
            "datagen",
            "assets",
            "--candidates",
            "400",
            "--grasps",
            "10",
            "--json",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 8);
    for r in &rows {
        assert!(r["grasps"].as_u64().unwrap() > 0, "{r}");
        assert!(Path::new(r["h5"].as_str().unwrap()).is_file(), "{r}");
        let cat = r["category"].as_str().unwrap();
        assert!(dir.path().join("meshes").join(cat).is_dir(), "{r}");
    }
    assert!(
        std::fs::read_dir(dir.path().join("annotations"))
            .unwrap()
            .count()
            >= 8
    );
}
