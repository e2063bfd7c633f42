//! The PRISM and TaskGrasp-Image sources: `graspmolmo-train inspect` shows, in sampling order,
//! the prompts and targets the fixture index gives for those samples, the images' sizes and the
//! sha256 of their decoded bytes; a short run on both sources trains and checkpoints.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use graspmolmo_tests::{copy_dir, fixture, read_json};

use crate::bin;

fn config(dir: &Path, data: &Path) -> PathBuf {
    let text = format!(
        r#"
[model]
base = "{base}"

[data]
seed = 5
sources = [
  {{ name = "prism", kind = "prism", weight = 1.0, path = "{prism}", split = "train" }},
  {{ name = "tg", kind = "taskgrasp-image", weight = 1.0, path = "{tg}", split = "t", fold = 0 }},
]

[optim]
warmup_steps = 1

[run]
out = "{out}"
max_steps = 2
batch_size = 1
checkpoint_every = 2
"#,
        base = fixture("molmo-tiny").display(),
        prism = data.join("prism").display(),
        tg = data.join("taskgrasp-image").display(),
        out = dir.join("out").display(),
    );
    let p = dir.join("run.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// `graspmolmo-train inspect --count N --json`: its rows, checked to be `count`.
fn inspect(config: &Path, count: usize) -> Vec<serde_json::Value> {
    inspect_with(config, count, &[])
}

/// `inspect --count COUNT --json --config CONFIG` with `extra` arguments, one row per example.
fn inspect_with(config: &Path, count: usize, extra: &[&std::ffi::OsStr]) -> Vec<serde_json::Value> {
    let o = bin()
        .args(["inspect", "--count", &count.to_string(), "--json"])
        .args(extra)
        .arg("--config")
        .arg(config)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), count);
    rows
}

use graspmolmo_data::hash::sha256_hex;

#[test]
fn inspect_shows_the_index_samples_and_a_short_run_trains_on_them() {
    let idx = read_json("datasets/datasets.json");
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("datasets");
    copy_dir(&fixture("datasets"), &data);
    let cfg = config(dir.path(), &data);
    let rows = inspect(&cfg, 24);
    // The index's samples, by prompt + target.
    let mut prism: HashMap<(String, String), &serde_json::Value> = HashMap::new();
    for r in idx["prism"]["train_rows"].as_array().unwrap() {
        prism.insert(
            (
                r["prompt"].as_str().unwrap().into(),
                r["target_cot"].as_str().unwrap().into(),
            ),
            r,
        );
    }
    let mut tg: HashMap<(String, String), &serde_json::Value> = HashMap::new();
    for e in idx["taskgrasp_image"]["training_examples"]
        .as_array()
        .unwrap()
    {
        tg.insert(
            (
                e["prompt"].as_str().unwrap().into(),
                e["target"].as_str().unwrap().into(),
            ),
            e,
        );
    }
    let mut seen = [0, 0];
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r["draw"].as_u64().unwrap() as usize, i);
        assert!(r["error"].is_null(), "{r}");
        let key = (
            r["prompt"].as_str().unwrap().to_string(),
            r["target"].as_str().unwrap().to_string(),
        );
        match r["source"].as_str().unwrap() {
            "prism" => {
                let w = prism
                    .get(&key)
                    .unwrap_or_else(|| panic!("not a PRISM train sample: {r}"));
                assert_eq!(r["width"], w["width"]);
                assert_eq!(r["height"], w["height"]);
                // The decoded bytes are the view's RGB, as the reader gives it.
                let p = graspmolmo_data::datasets::prism::Prism::open(&data.join("prism")).unwrap();
                let view = p
                    .scene(w["scene_path"].as_str().unwrap())
                    .unwrap()
                    .view(w["view_id"].as_str().unwrap())
                    .unwrap();
                assert_eq!(
                    r["rgb_sha256"].as_str().unwrap(),
                    sha256_hex(&view.rgb.data)
                );
                seen[0] += 1;
            }
            "tg" => {
                let w = tg
                    .get(&key)
                    .unwrap_or_else(|| panic!("not a TaskGrasp-Image sample: {r}"));
                let png = data
                    .join("taskgrasp-image/scans")
                    .join(w["object_id"].as_str().unwrap())
                    .join(format!("{}_color.png", w["view_id"].as_str().unwrap()));
                let img = graspmolmo_data::RgbImage::open(&png).unwrap();
                assert_eq!(r["width"].as_u64().unwrap() as usize, img.width);
                assert_eq!(r["rgb_sha256"].as_str().unwrap(), sha256_hex(&img.data));
                seen[1] += 1;
            }
            other => panic!("unknown source {other}"),
        }
    }
    assert!(seen[0] > 0 && seen[1] > 0, "both sources drawn: {seen:?}");
    // The same order again (the sampler is seeded).
    assert_eq!(inspect(&cfg, 24), rows);
    // Two steps on the two sources; the checkpoint is written.
    let o = bin()
        .arg("--config")
        .arg(&cfg)
        .args(["--quiet", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["steps"], 2);
    assert_eq!(s["skipped_examples"], 0);
    assert!(s["last_checkpoint"].as_str().is_some());
    // `plot` draws the run's metrics (the losses the run logged) as curves.png beside them.
    let run = cfg.parent().unwrap().join("out");
    let o = bin().arg("plot").arg(&run).arg("--json").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(p["steps"], 2);
    let logged: Vec<f64> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["ce_loss"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(p["first_loss"].as_f64(), logged.first().copied());
    assert_eq!(p["last_loss"].as_f64(), logged.last().copied());
    let png = graspmolmo_data::RgbImage::open(run.join("curves.png")).unwrap();
    assert!(png.width > 0 && png.height > 0);
    // A folder without metrics is exit code 2, naming the file.
    let o = bin()
        .arg("plot")
        .arg(cfg.parent().unwrap())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("metrics.jsonl"));
}

/// Issue 21, acceptance 5: `inspect` reads a generated PRISM set unchanged; every sample it shows
/// is one of the generated rows, with the target our PRISM reader builds from that row's obs.
#[test]
fn inspect_reads_a_generated_prism_set() {
    if !graspmolmo_data::datagen::render::renderer_for_tests() {
        return;
    }
    use graspmolmo_data::datagen::{assets, pipeline, scene::SceneConfig};
    use graspmolmo_data::datasets::prism::{training_target, Prism, PrismTarget, Split};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("generated");
    let cfg = pipeline::DatagenConfig {
        scenes: 3,
        seed: 4,
        scene: SceneConfig {
            width: 160,
            height: 120,
            views: 3,
            ..SceneConfig::default()
        },
        ..pipeline::DatagenConfig::default()
    };
    let procedural = assets::builtin_assets();
    pipeline::generate(
        &data,
        &pipeline::builtin_scene_assets(&procedural, 4).unwrap(),
        &pipeline::builtin_tasks(&procedural),
        &cfg,
        &pipeline::Matching::RuleBased,
        &|| {},
    )
    .unwrap();
    let prism = Prism::open(&data).unwrap();
    let mut want = std::collections::HashSet::new();
    for r in prism.rows(Split::Train).unwrap() {
        let view = prism
            .scene(&r.scene_path)
            .unwrap()
            .view(&r.view_id)
            .unwrap();
        let obs = &view.obs[view.obs_index(&r.obs_id).unwrap()];
        want.insert((
            r.prompt(),
            training_target(&r, obs, 160, 120, PrismTarget::Cot),
        ));
    }
    assert!(!want.is_empty());
    let text = format!(
        r#"
[model]
base = "{base}"

[data]
seed = 2
sources = [{{ name = "prism", kind = "prism", weight = 1.0, path = "{prism}", split = "train" }}]

[run]
out = "{out}"
max_steps = 1
"#,
        base = fixture("molmo-tiny").display(),
        prism = data.display(),
        out = dir.path().join("out").display(),
    );
    let config = dir.path().join("run.toml");
    std::fs::write(&config, text).unwrap();
    for r in &inspect(&config, 8) {
        assert!(r["error"].is_null(), "{r}");
        assert_eq!(
            (r["width"].as_u64(), r["height"].as_u64()),
            (Some(160), Some(120))
        );
        let key = (
            r["prompt"].as_str().unwrap().to_string(),
            r["target"].as_str().unwrap().to_string(),
        );
        assert!(want.contains(&key), "not a generated sample: {r}");
    }

    // --images: each example's picture, its target's point drawn where the target says.
    let pics = dir.path().join("pictures");
    let rows = inspect_with(&config, 4, &["--images".as_ref(), pics.as_os_str()]);
    for r in &rows {
        let path = r["picture"].as_str().expect("a picture per loaded example");
        let pic = graspmolmo_data::RgbImage::open(Path::new(path)).unwrap();
        assert_eq!((pic.width, pic.height), (160, 120));
        let points = graspmolmo_data::points::parse_points(r["target"].as_str().unwrap());
        assert_eq!(points.len(), 1, "{r}");
        let (x, y) = points[0].to_pixels(160, 120);
        let i = (y as usize * 160 + x as usize) * 3;
        assert_eq!(
            &pic.data[i..i + 3],
            &[0, 230, 0],
            "the point of {r} is not drawn"
        );
    }
}
