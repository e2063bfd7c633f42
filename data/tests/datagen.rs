//! PRISM data generation (issue 21) end to end on the built-in assets: 20 generated scenes read
//! back by our PRISM reader (and by h5py when `GRASPMOLMO_CHECK_PYTHON` names a Python with h5py,
//! as CI does); every sample re-checked against the composed scene (projection, grasp point on
//! the mesh and in the finger box or at its fallback, frustum, marker collision, visibility),
//! seg and depth against rays cast through pixel centres; byte-identical output per seed and
//! for `jobs = 2`; a resumed run; the LLM matcher against a stub server on 127.0.0.1.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use graspmolmo_data::datagen::assets::builtin_assets;
use graspmolmo_data::datagen::llm::{llm_matches, LlmConfig};
use graspmolmo_data::datagen::mesh::MeshCollider;
use graspmolmo_data::datagen::pipeline::{
    annotated_library, builtin_scene_assets, builtin_tasks, generate, obs_path, read_labels,
    rule_based_matches, DatagenConfig, Matching, Tasks,
};
use graspmolmo_data::datagen::render::renderer_for_tests;
use graspmolmo_data::datagen::scene::{
    compose, marker_collides, SceneAsset, SceneConfig, GRASP_LOCAL_POINTS,
};
use graspmolmo_data::datasets::prism::{Prism, Split};
use graspmolmo_data::vec3::{length, sub};

const SEED: u64 = 7;

fn set_config() -> DatagenConfig {
    DatagenConfig {
        scenes: 20,
        seed: SEED,
        jobs: 2,
        scene: SceneConfig {
            width: 320,
            height: 240,
            ..SceneConfig::default()
        },
        ..DatagenConfig::default()
    }
}

/// The built-in assets (grasps sampled with `seed`) and their tasks.
fn builtin(seed: u64) -> (Vec<SceneAsset>, Tasks) {
    let procedural = builtin_assets();
    (
        builtin_scene_assets(&procedural, seed).unwrap(),
        builtin_tasks(&procedural),
    )
}

/// The 20-scene set, generated once for this file's tests.
fn generated() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let t = std::time::Instant::now();
        let (assets, tasks) = builtin(SEED);
        let r = generate(
            dir.path(),
            &assets,
            &tasks,
            &set_config(),
            &Matching::RuleBased,
            &|| {},
        )
        .unwrap();
        eprintln!("generated: {r:?} in {:?}", t.elapsed());
        assert_eq!(r.scenes_rendered, 20);
        assert!(r.train_samples > 0 && r.test_samples > 0, "{r:?}");
        dir
    })
    .path()
}

#[test]
fn the_set_reads_back_through_the_prism_reader_and_h5py() {
    if !renderer_for_tests() {
        return;
    }
    let root = generated();
    let prism = Prism::open(root).unwrap();
    let mut samples = 0;
    for split in [Split::Train, Split::Test] {
        let rows = prism.rows(split).unwrap();
        assert!(!rows.is_empty());
        for r in rows {
            let scene = prism.scene(&r.scene_path).unwrap();
            let view = scene.view(&r.view_id).unwrap();
            let k = view.obs_index(&r.obs_id).unwrap();
            let obs = &view.obs[k];
            assert_eq!(obs.annotation.grasp_description, r.matching_grasp_desc);
            assert_eq!((view.rgb.width, view.rgb.height), (320, 240));
            // The task's object is visible in the view.
            let name = format!(
                "{}_{}",
                obs.annotation.object_category, obs.annotation.object_id
            );
            assert!(view.object_names.contains(&name), "{name} not visible");
            samples += 1;
        }
    }
    assert!(samples >= 20, "{samples} samples");
    match std::env::var("GRASPMOLMO_CHECK_PYTHON") {
        Ok(python) if !python.is_empty() => {
            let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_prism_h5.py");
            let o = std::process::Command::new(python)
                .arg(script)
                .arg(root)
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "h5py check failed:\n{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
            eprintln!("{}", String::from_utf8_lossy(&o.stdout));
        }
        _ => eprintln!("GRASPMOLMO_CHECK_PYTHON not set: the h5py check runs in CI only"),
    }
}

fn mat(d: &hdf5_pure::Dataset) -> [[f64; 4]; 4] {
    let v = d.read_f64().unwrap();
    std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]))
}

fn apply(m: &[[f64; 4]; 4], p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
}

fn project(k: &[f64], p: [f64; 3]) -> [f64; 2] {
    [
        (k[0] * p[0] + k[1] * p[1] + k[2] * p[2]) / p[2],
        (k[4] * p[1] + k[5] * p[2]) / p[2],
    ]
}

/// Our own restatement of the visibility rule: the first hit on the way to `p` is not nearer.
fn seen(world: &MeshCollider, eye: [f64; 3], p: [f64; 3]) -> bool {
    let d = sub(p, eye);
    let n = length(d);
    world
        .cast(eye, d.map(|c| c / n), n + 1.0)
        .is_some_and(|h| h.distance >= n - 1e-5)
}

#[test]
fn every_sample_passes_the_geometry_checks_of_its_composed_scene() {
    if !renderer_for_tests() {
        return;
    }
    let root = generated();
    let cfg = set_config();
    let (assets, _) = builtin(SEED);
    let (w, h) = (cfg.scene.width, cfg.scene.height);
    let (mut obs_checked, mut by_ray, mut pixels, mut pixel_mismatch) = (0, 0, 0, 0);
    let mut worst_depth = 0f64;
    for i in 0..cfg.scenes {
        let scene = compose(&assets, &cfg.scene, SEED, i).unwrap();
        let file = hdf5_pure::File::open(obs_path(root, SEED, i)).unwrap();
        for (vi, sv) in scene.views.iter().enumerate() {
            let g = |n: &str| file.dataset(&format!("view_{vi}/{n}")).unwrap();
            let view_pose = mat(&g("view_pose"));
            assert_eq!(view_pose, sv.world_from_camera.m);
            let k = g("cam_params").read_f64().unwrap();
            let eye = [view_pose[0][3], view_pose[1][3], view_pose[2][3]];
            let names = g("object_names").read_string().unwrap();
            let seg = g("seg").read_u32().unwrap();
            let xyz = g("xyz").read_f32().unwrap();
            assert_eq!(seg.len(), w * h);
            // seg is 1-based into object_names, every name has pixels.
            let mut count = vec![0usize; names.len() + 1];
            for &s in &seg {
                count[s as usize] += 1;
            }
            assert!(count[1..].iter().all(|&c| c > 0), "{names:?} {count:?}");
            for n in &names {
                assert!(scene.nodes.iter().any(|node| &node.name == n), "{n}");
            }
            // Sampled pixels, away from silhouettes: the node and the z-depth of the ray
            // through the pixel centre.
            let r = sv.world_from_camera.rotation();
            for v in (2..h - 2).step_by(7) {
                for u in (2..w - 2).step_by(7) {
                    let s = seg[v * w + u];
                    let same = (-1i64..=1).all(|dv| {
                        (-1i64..=1).all(|du| {
                            seg[((v as i64 + dv) as usize) * w + (u as i64 + du) as usize] == s
                        })
                    });
                    if !same || s == 0 {
                        continue;
                    }
                    let dc = [
                        (u as f64 + 0.5 - k[2]) / k[0],
                        (v as f64 + 0.5 - k[5]) / k[4],
                        1.0,
                    ];
                    let dw: [f64; 3] =
                        std::array::from_fn(|a| (0..3).map(|b| r[a][b] * dc[b]).sum());
                    let n = length(dw);
                    let hit = scene
                        .nodes
                        .iter()
                        .filter_map(|node| {
                            node.collider
                                .cast(eye, dw.map(|c| c / n), 200.0)
                                .map(|hh| (hh.distance, node.name.clone()))
                        })
                        .min_by(|a, b| a.0.total_cmp(&b.0));
                    pixels += 1;
                    match hit {
                        Some((t, name)) if name == names[s as usize - 1] => {
                            let z = t / n;
                            let dz = (z - xyz[3 * (v * w + u) + 2] as f64).abs();
                            worst_depth = worst_depth.max(dz);
                            assert!(
                                dz < 1e-3,
                                "scene {i} view {vi} ({u},{v}): depth off by {dz}"
                            );
                        }
                        _ => pixel_mismatch += 1,
                    }
                }
            }
            for (j, &ai) in sv.annotations.iter().enumerate() {
                let a = &scene.annotations[ai];
                let o = |n: &str| g(&format!("obs_{j}/{n}"));
                let pose = mat(&o("grasp_pose"));
                let p = o("grasp_point").read_f64().unwrap();
                let p = [p[0], p[1], p[2]];
                let px = o("grasp_point_px").read_f64().unwrap();
                // The pixel is the projection of the point.
                let want = project(&k, p);
                assert!((px[0] - want[0]).abs() < 1e-9 && (px[1] - want[1]).abs() < 1e-9);
                // The point is on the grasped object's mesh, in the finger box or at the
                // fallback (the surface point nearest the palm point).
                let world_point = apply(&view_pose, p);
                let node = &scene.nodes[a.node];
                assert!(node.collider.distance(world_point) < 2e-5, "{}", a.annot_id);
                let world_grasp: [[f64; 4]; 4] = std::array::from_fn(|r| {
                    std::array::from_fn(|c| (0..4).map(|x| view_pose[r][x] * pose[x][c]).sum())
                });
                let t = [world_grasp[0][3], world_grasp[1][3], world_grasp[2][3]];
                let q: [f64; 3] = std::array::from_fn(|c| {
                    (0..3)
                        .map(|rr| world_grasp[rr][c] * (world_point[rr] - t[rr]))
                        .sum()
                });
                let in_box = q[0].abs() <= 1e-4
                    && q[1].abs() <= 1e-4
                    && (0.066 - 1e-5..=0.112).contains(&q[2]);
                let palm = apply(&world_grasp, [0.0, 0.0, 0.066]);
                let fallback = length(sub(node.collider.closest(palm), world_point)) < 2e-5;
                assert!(
                    in_box || fallback,
                    "{}: grasp frame point {q:?}",
                    a.annot_id
                );
                by_ray += in_box as usize;
                // Frustum, collision and visibility, re-checked.
                let tc = [pose[0][3], pose[1][3], pose[2][3]];
                assert!(length(tc) <= 1.0);
                for lp in GRASP_LOCAL_POINTS {
                    let c = apply(&pose, lp);
                    let [pu, pv] = project(&k, c);
                    assert!(
                        c[2] > 0.0
                            && (0.0..w as f64).contains(&pu)
                            && (0.0..h as f64).contains(&pv)
                    );
                }
                let wg =
                    graspmolmo_data::geometry::WorldFromGrasp::from_matrix_unchecked(world_grasp);
                assert!(
                    !marker_collides(&scene.nodes, &wg),
                    "{} collides",
                    a.annot_id
                );
                let visible = GRASP_LOCAL_POINTS
                    .iter()
                    .filter(|&&lp| seen(&scene.world, eye, apply(&world_grasp, lp)))
                    .count();
                assert!(visible >= 3 && seen(&scene.world, eye, world_point));
                obs_checked += 1;
            }
        }
    }
    eprintln!(
        "{obs_checked} obs checked ({by_ray} points in the finger box); {pixels} pixels, \
         {pixel_mismatch} on another node; worst depth error {worst_depth:.2e} m"
    );
    assert!(obs_checked >= 20 * 10 * 2);
    // Interior pixels see the node the ray hits; a few may graze an edge between two nodes.
    assert!(
        pixel_mismatch * 1000 <= pixels,
        "{pixel_mismatch} of {pixels}"
    );
}

fn files_under(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn the_same_seed_gives_the_same_bytes_with_one_job_or_two_and_a_rerun_resumes() {
    if !renderer_for_tests() {
        return;
    }
    let cfg = |jobs| DatagenConfig {
        scenes: 3,
        seed: 11,
        jobs,
        scene: SceneConfig {
            width: 160,
            height: 120,
            views: 4,
            ..SceneConfig::default()
        },
        test_every: 2,
        scenes_per_tar: 2,
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (assets, tasks) = builtin(11);
    generate(
        a.path(),
        &assets,
        &tasks,
        &cfg(1),
        &Matching::RuleBased,
        &|| {},
    )
    .unwrap();
    generate(
        b.path(),
        &assets,
        &tasks,
        &cfg(2),
        &Matching::RuleBased,
        &|| {},
    )
    .unwrap();
    let (fa, fb) = (files_under(a.path()), files_under(b.path()));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(
            v == &fb[k],
            "{} differs between jobs 1 and jobs 2",
            k.display()
        );
    }
    assert!(
        fa.keys().any(|k| k.starts_with("PRISM-train")) && fa.contains_key(Path::new("test.csv"))
    );
    assert!(!fa.keys().any(|k| k.to_string_lossy().contains(".tmp")));
    // A killed run: one scene's file gone; the rerun renders it alone, the rest are kept.
    std::fs::remove_file(obs_path(a.path(), 11, 1)).unwrap();
    let calls = AtomicUsize::new(0);
    let r = generate(
        a.path(),
        &assets,
        &tasks,
        &cfg(1),
        &Matching::RuleBased,
        &|| {
            calls.fetch_add(1, Ordering::SeqCst);
        },
    )
    .unwrap();
    assert_eq!(
        (r.scenes_rendered, r.scenes_skipped, calls.into_inner()),
        (1, 2, 3)
    );
    assert_eq!(files_under(a.path()), fa);
}

/// A chat-completions stub: answers each query with the offered descriptions that share the
/// candidate's part word ("handle", "body", ...), and once with a paraphrase that must be
/// dropped. Counts requests.
fn stub_server() -> (String, Arc<AtomicUsize>) {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let count = Arc::new(AtomicUsize::new(0));
    let c = count.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let c = c.clone();
            std::thread::spawn(move || {
                let mut reader = BufReader::new(stream.try_clone().unwrap());
                let mut len = 0;
                let mut line = String::new();
                loop {
                    line.clear();
                    if reader.read_line(&mut line).unwrap_or(0) == 0 {
                        return;
                    }
                    let l = line.trim_end().to_ascii_lowercase();
                    if let Some(v) = l.strip_prefix("content-length:") {
                        len = v.trim().parse().unwrap();
                    }
                    if l.is_empty() {
                        break;
                    }
                }
                let mut body = vec![0; len];
                reader.read_exact(&mut body).unwrap();
                let n = c.fetch_add(1, Ordering::SeqCst);
                let req: serde_json::Value = serde_json::from_slice(&body).unwrap();
                let user = req["messages"][1]["content"].as_str().unwrap().to_string();
                let candidate = user.split('"').nth(1).unwrap().to_string();
                let part = candidate
                    .split("on the ")
                    .nth(1)
                    .and_then(|s| s.split(" of ").next())
                    .unwrap_or("")
                    .to_string();
                let mut matches: Vec<String> = user
                    .lines()
                    .filter_map(|l| l.strip_prefix("- "))
                    .filter(|d| {
                        d.split("on the ")
                            .nth(1)
                            .and_then(|s| s.split(" of ").next())
                            == Some(part.as_str())
                    })
                    .map(str::to_string)
                    .collect();
                if n == 0 {
                    matches.push("a paraphrase of the candidate".into());
                }
                let content = serde_json::json!({
                    "candidate_grasp_desc": candidate,
                    "matching_grasp_descs": matches,
                })
                .to_string();
                let reply = serde_json::json!({
                    "choices": [{"message": {"role": "assistant", "content": content}}]
                })
                .to_string();
                let _ = write!(
                    stream,
                    "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                    reply.len()
                );
            });
        }
    });
    (url, count)
}

#[test]
fn the_llm_matcher_asks_once_per_object_and_candidate_caches_and_validates() {
    if !renderer_for_tests() {
        return;
    }
    let root = generated();
    let scenes: Vec<_> = (0..20)
        .map(|i| read_labels(&obs_path(root, SEED, i)).unwrap())
        .collect();
    let library = annotated_library(&scenes);
    let (_, tasks) = builtin(SEED);
    let (url, count) = stub_server();
    let dir = tempfile::tempdir().unwrap();
    let cfg = LlmConfig {
        url,
        model: "stub".into(),
        api_key: Some("test-key".into()),
        batch: 4,
        cache: dir.path().join("llm_matches.jsonl"),
        timeout_s: 30,
    };
    let (matches, sent) = llm_matches(&cfg, &tasks, &library).unwrap();
    let queries: usize = library
        .keys()
        .map(|(c, _)| tasks.get(c).map_or(0, Vec::len))
        .sum();
    assert_eq!((sent, count.load(Ordering::SeqCst)), (queries, queries));
    // The stub's part rule equals the rule-based matcher; the paraphrase was dropped.
    assert_eq!(matches, rule_based_matches(&tasks, &library));
    // A rerun reads the cache and asks nothing.
    let (again, sent) = llm_matches(&cfg, &tasks, &library).unwrap();
    assert_eq!((sent, count.load(Ordering::SeqCst)), (0, queries));
    assert_eq!(again, matches);
}

/// `--assets DIR`: the library `datagen assets` writes reads back with its annotations; a plain
/// ACRONYM file (no `grasps/points`, as downloaded) gets the same grasp points from the §5.1
/// ray on the mesh.
#[test]
fn a_library_folder_reads_back_and_plain_acronym_files_get_their_grasp_points() {
    use graspmolmo_data::datagen::acronym::write_library;
    use graspmolmo_data::datagen::antipodal::AntipodalConfig;
    use graspmolmo_data::datagen::library::{read_library, read_tasks};
    let dir = tempfile::tempdir().unwrap();
    let procedural = builtin_assets();
    let cfg = AntipodalConfig {
        candidates: 2000,
        max_grasps: 100,
        ..AntipodalConfig::default()
    };
    let objects = write_library(dir.path(), &procedural, &cfg, 3).unwrap();
    let read = read_library(dir.path()).unwrap();
    assert_eq!(read.len(), procedural.len());
    assert_eq!(
        read_tasks(&dir.path().join("tasks.json")).unwrap(),
        builtin_tasks(&procedural)
    );
    // The library is read in file-name order.
    for asset in &read {
        let obj = objects
            .iter()
            .find(|o| o.category == asset.category)
            .unwrap();
        assert_eq!(asset.object_id, obj.object_id);
        let ids: Vec<usize> = asset.annotations.iter().map(|a| a.grasp_id).collect();
        assert_eq!(ids, obj.sampled);
        // Rewrite the grasp file as ACRONYM ships it: transforms, object file and scale only.
        let f = hdf5_pure::File::open(&obj.h5).unwrap();
        let transforms = f.dataset("grasps/transforms").unwrap().read_f64().unwrap();
        let mesh_file = f.dataset("object/file").unwrap().read_string().unwrap();
        let mut b = hdf5_pure::FileBuilder::new();
        let mut g = b.create_group("grasps");
        g.create_dataset("transforms")
            .with_f64_data(&transforms)
            .with_shape(&[(transforms.len() / 16) as u64, 4, 4]);
        b.add_group(g.finish());
        let mut o = b.create_group("object");
        o.create_dataset("file")
            .with_vlen_strings(&[mesh_file[0].as_str()])
            .with_shape(&[]);
        o.create_dataset("scale")
            .with_f64_data(&[1.0])
            .with_shape(&[]);
        b.add_group(o.finish());
        drop(f);
        std::fs::write(&obj.h5, b.finish().unwrap()).unwrap();
    }
    let plain = read_library(dir.path()).unwrap();
    for (a, b) in read.iter().zip(&plain) {
        for (x, y) in a.annotations.iter().zip(&b.annotations) {
            assert_eq!(x.pose, y.pose);
            assert!(
                length(sub(x.point, y.point)) < 1e-5,
                "{} {}",
                a.name(),
                x.grasp_id
            );
        }
    }
    // A mesh named by a grasp file but missing is an error naming it.
    std::fs::remove_dir_all(dir.path().join("meshes/Mug")).unwrap();
    let e = read_library(dir.path()).unwrap_err().to_string();
    assert!(e.contains("Mug"), "{e}");
}

#[test]
fn a_one_object_config_composes_scenes_of_one_object_with_one_grasp_per_view() {
    // `datagen --objects 1-1`: the original rejects arrangements of fewer than two objects and
    // views of fewer than two visible grasps; a one-object config asks for one of each.
    let (assets, _) = builtin(SEED);
    let cfg = SceneConfig {
        objects: (1, 2),
        min_annotations_per_view: 1,
        views: 3,
        ..SceneConfig::default()
    };
    for i in 0..4 {
        let scene = compose(&assets, &cfg, SEED, i).unwrap();
        let objects = scene
            .nodes
            .iter()
            .filter(|n| matches!(n.kind, graspmolmo_data::datagen::scene::NodeKind::Object(_)))
            .count();
        assert_eq!(objects, 1, "scene {i}");
        assert_eq!(scene.views.len(), 3);
        for v in &scene.views {
            assert!(!v.annotations.is_empty(), "scene {i}");
            let node = scene.annotations[v.annotations[0]].node;
            assert!(v
                .annotations
                .iter()
                .all(|&a| scene.annotations[a].node == node));
        }
    }
}
