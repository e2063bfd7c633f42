//! Contact-GraspNet parity with cgn-pytorch 0.4.3 on every case and variant of
//! `contact-graspnet/cases.json`: FPS, ball-query and 3-NN indices exact; features, heads,
//! confidences, widths and grasps within the fixture's tolerances; the package's selection and
//! the top-k set; the frame conversions of the top-k grasps. Skips without the checkpoint.

use std::collections::{BTreeSet, HashMap};

use candle_core::{DType, Device, Tensor};
use graspmolmo_core::geometry::{franka_hand_from_acronym, tcp_from_acronym, World};
use graspmolmo_core::{Intrinsics, Transform};
use graspmolmo_model::contact_graspnet::edge_table;
use graspmolmo_model::{CgnOutput, ContactGraspNet, FpsSampling};
use graspmolmo_tests::{
    assert_close, fixture, max_abs_diff_f32 as max_abs_diff, proposer_checkpoint, read_json,
};

struct Tensors(HashMap<String, Tensor>);

impl Tensors {
    fn load() -> Self {
        let path = fixture("contact-graspnet/cases.safetensors");
        Self(
            candle_core::safetensors::load(&path, &Device::Cpu)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        )
    }
    fn get(&self, case: &str, name: &str) -> &Tensor {
        self.0
            .get(&format!("{case}.{name}"))
            .unwrap_or_else(|| panic!("fixture tensor {case}.{name} missing"))
    }
    fn f32s(&self, case: &str, name: &str) -> Vec<f32> {
        let t = self.get(case, name);
        t.to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }
    fn f64s(&self, case: &str, name: &str) -> Vec<f64> {
        let t = self.get(case, name);
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }
    fn i64s(&self, case: &str, name: &str) -> Vec<i64> {
        let t = self.get(case, name);
        let t = match t.dtype() {
            DType::I16 | DType::I32 | DType::U8 => t
                .to_dtype(DType::F64)
                .unwrap()
                .to_dtype(DType::I64)
                .unwrap(),
            _ => t.to_dtype(DType::I64).unwrap(),
        };
        t.flatten_all().unwrap().to_vec1().unwrap()
    }
    fn dims(&self, case: &str, name: &str) -> Vec<usize> {
        self.get(case, name).dims().to_vec()
    }
    fn has(&self, case: &str, name: &str) -> bool {
        self.0.contains_key(&format!("{case}.{name}"))
    }
}

fn tensor_f32(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn points3(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Compares a raw ball-query table with the fixture's -1-padded [M, 64] table.
fn check_table(what: &str, ours: &[Vec<u32>], reference: &[i64], width: usize) {
    assert_eq!(ours.len() * width, reference.len(), "{what}: centre count");
    for (i, list) in ours.iter().enumerate() {
        let row = &reference[i * width..(i + 1) * width];
        let want: Vec<i64> = row.iter().copied().filter(|&j| j >= 0).collect();
        let got: Vec<i64> = list.iter().map(|&j| j as i64).collect();
        assert_eq!(got, want, "{what}: centre {i}");
    }
}

fn check_indices(what: &str, ours: &[u32], reference: &[i64]) {
    let got: Vec<i64> = ours.iter().map(|&j| j as i64).collect();
    assert_eq!(got, reference, "{what}");
}

/// The package's selection: slots with conf > threshold, in slot order.
fn selection(out: &CgnOutput, threshold: f32) -> Vec<i64> {
    (0..out.confidence.len())
        .filter(|&i| out.confidence[i] > threshold)
        .map(|i| i as i64)
        .collect()
}

fn check_heads(fx: &Tensors, case: &str, out: &CgnOutput, tol: f32) {
    assert_close(
        &format!("{case} conf_logit"),
        &out.conf_logit,
        &fx.f32s(case, "conf_logit"),
        tol,
    );
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    assert_close(
        &format!("{case} z1_raw"),
        &flat(&out.z1_raw),
        &fx.f32s(case, "z1_raw"),
        tol,
    );
    assert_close(
        &format!("{case} z2_raw"),
        &flat(&out.z2_raw),
        &fx.f32s(case, "z2_raw"),
        tol,
    );
    assert_close(
        &format!("{case} w_raw"),
        &out.width_raw,
        &fx.f32s(case, "w_raw"),
        tol,
    );
    let d = max_abs_diff(&out.confidence, &fx.f32s(case, "conf"));
    assert!(d <= 1e-4, "{case} conf: max |diff| {d:e} > 1e-4");
    let d = max_abs_diff(&out.width, &fx.f32s(case, "width"));
    assert!(d <= 1e-5, "{case} width: max |diff| {d:e} > 1e-5");
    if fx.has(case, "width_clamped") {
        let d = max_abs_diff(&out.width_clamped, &fx.f32s(case, "width_clamped"));
        assert!(d <= 1e-5, "{case} width_clamped: max |diff| {d:e} > 1e-5");
    }
    // Grasps: 5e-4 on the confident slots, 5e-3 on all (near-parallel z1/z2 amplify rounding).
    let reference = fx.f32s(case, "grasps");
    let conf = fx.f32s(case, "conf");
    for (slot, g) in out.grasps.iter().enumerate() {
        let ours: Vec<f32> = g.iter().flatten().copied().collect();
        let d = max_abs_diff(&ours, &reference[slot * 16..(slot + 1) * 16]);
        let tol = if conf[slot] > 0.5 { 5e-4 } else { 5e-3 };
        assert!(
            d <= tol,
            "{case} grasp slot {slot} (conf {}): max |diff| {d:e} > {tol:e}",
            conf[slot]
        );
    }
    let threshold = 0.5;
    assert_eq!(
        selection(out, threshold),
        fx.i64s(case, "inference_idx"),
        "{case} inference_idx"
    );
}

/// Own preprocessing: back-projection of the fixture's pixels and the world-frame centring.
fn check_preprocessing(fx: &Tensors, case: &str) {
    let k = fx.f64s(case, "K");
    let k =
        Intrinsics::from_k([[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]]).unwrap();
    let uv = fx.i64s(case, "pixel_uv");
    let depth = fx.f32s(case, "depth");
    let t = fx.f64s(case, "T_world_cam");
    let world_from_cam: Transform<World, graspmolmo_core::geometry::Camera> =
        Transform::from_matrix(
            [0, 1, 2, 3].map(|i| [t[4 * i], t[4 * i + 1], t[4 * i + 2], t[4 * i + 3]]),
        )
        .unwrap();
    let cam: Vec<[f64; 3]> = uv
        .chunks_exact(2)
        .zip(&depth)
        .map(|(p, &d)| k.back_project(p[0] as f64, p[1] as f64, d))
        .collect();
    let cam_f32: Vec<f32> = cam.iter().flatten().map(|&v| v as f32).collect();
    let d = max_abs_diff(&cam_f32, &fx.f32s(case, "points_cam"));
    assert!(d <= 1e-6, "{case} points_cam: {d:e}");
    let world: Vec<[f64; 3]> = cam.iter().map(|&p| world_from_cam.apply(p)).collect();
    let n = world.len() as f64;
    let mean = [0, 1, 2].map(|i| world.iter().map(|p| p[i]).sum::<f64>() / n);
    let want_mean = fx.f64s(case, "mean_world");
    for i in 0..3 {
        assert!(
            (mean[i] - want_mean[i]).abs() < 1e-9,
            "{case} mean_world[{i}]"
        );
    }
    let input: Vec<f32> = world
        .iter()
        .flat_map(|p| [0, 1, 2].map(|i| (p[i] - mean[i]) as f32))
        .collect();
    let d = max_abs_diff(&input, &fx.f32s(case, "input_points"));
    assert!(d <= 1e-6, "{case} input_points: {d:e}");
}

/// The top-k grasps (gathered at the reference's `topk_idx`) in the world, camera, TCP and
/// Franka-hand frames.
fn check_topk(fx: &Tensors, case: &str, out: &CgnOutput) {
    let idx = fx.i64s(case, "topk_idx");
    // As a set: the k best confidences.
    let mut order: Vec<usize> = (0..out.confidence.len()).collect();
    order.sort_by(|&a, &b| out.confidence[b].total_cmp(&out.confidence[a]));
    let ours: BTreeSet<i64> = order[..idx.len()].iter().map(|&i| i as i64).collect();
    let want: BTreeSet<i64> = idx.iter().copied().collect();
    assert_eq!(ours, want, "{case} topk_idx (as a set)");
    let mean = fx.f64s(case, "mean_world");
    let t = fx.f64s(case, "T_world_cam");
    let world_from_cam: graspmolmo_core::WorldFromCamera = Transform::from_matrix(
        [0, 1, 2, 3].map(|i| [t[4 * i], t[4 * i + 1], t[4 * i + 2], t[4 * i + 3]]),
    )
    .unwrap();
    let frames = [
        "topk_grasps_world",
        "topk_grasps_cam",
        "topk_tcp_world",
        "topk_franka_hand_world",
    ];
    let refs: Vec<Vec<f64>> = frames.iter().map(|f| fx.f64s(case, f)).collect();
    for (row, &slot) in idx.iter().enumerate() {
        let g = out.grasps[slot as usize];
        let mut m = [[0.0f64; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                m[i][j] = g[i][j] as f64;
            }
        }
        for i in 0..3 {
            m[i][3] += mean[i];
        }
        let world: graspmolmo_core::geometry::WorldFromGrasp = Transform::from_matrix_unchecked(m);
        let cam = graspmolmo_core::geometry::world_to_camera(&world_from_cam, &world);
        let mats = [
            world.m,
            cam.m,
            tcp_from_acronym(&world).m,
            franka_hand_from_acronym(&world).m,
        ];
        for (f, (ours, reference)) in frames.iter().zip(mats.iter().zip(&refs)) {
            let r = &reference[row * 16..(row + 1) * 16];
            let d = ours
                .iter()
                .flatten()
                .zip(r)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(d <= 5e-4, "{case} {f} row {row}: max |diff| {d:e} > 5e-4");
        }
    }
}

/// Edges of the debug centre (self-loop quirk included) and the per-layer MLP outputs on the
/// reference's messages.
fn check_debug(
    fx: &Tensors,
    case: &str,
    net: &ContactGraspNet,
    out: &CgnOutput,
    centres: &serde_json::Value,
) {
    let k = net.config().max_neighbours + 1;
    for level in 0..3 {
        let centre = centres[format!("level{level}_scale0")]
            .as_u64()
            .expect("debug centre") as usize;
        let name = format!("dbg_l{level}s0");
        let edges = edge_table(&out.neighbours[level][0], k);
        let mut ours: Vec<u32> = edges[centre * k..(centre + 1) * k].to_vec();
        // Drop the padding (repeats of the self edge at the end).
        while ours.len() > 1
            && ours[ours.len() - 1] == centre as u32
            && ours[ours.len() - 2] == centre as u32
        {
            ours.pop();
        }
        check_indices(
            &format!("{case} {name}_edges"),
            &ours,
            &fx.i64s(case, &format!("{name}_edges")),
        );
        let msg = fx
            .get(case, &format!("{name}_msg"))
            .to_dtype(DType::F32)
            .unwrap();
        let layers = net.debug_mlp(level, 0, &msg).unwrap();
        for (i, h) in layers.iter().enumerate() {
            let key = format!("{name}_h{}", i + 1);
            assert_close(
                &format!("{case} {key}"),
                &tensor_f32(h),
                &fx.f32s(case, &key),
                1e-4,
            );
        }
    }
}

#[test]
fn contact_graspnet_matches_the_package_on_every_case() {
    let Some(ckpt) = proposer_checkpoint() else {
        return;
    };
    let net = ContactGraspNet::from_pth(&ckpt, &Device::Cpu).expect("load checkpoint");
    let fx = Tensors::load();
    let index = read_json("contact-graspnet/cases.json");
    let cases = index["cases"].as_array().expect("cases");
    assert!(!cases.is_empty());
    let mut outputs: HashMap<String, CgnOutput> = HashMap::new();
    for case in cases {
        let name = case["name"].as_str().expect("case name");
        check_preprocessing(&fx, name);
        let input = points3(&fx.f32s(name, "input_points"));
        let out = net
            .forward(&input, &FpsSampling::Starts([0, 0, 0]))
            .expect("forward");
        check_indices(
            &format!("{name} fps0_idx"),
            &out.fps[0],
            &fx.i64s(name, "fps0_idx"),
        );
        check_indices(
            &format!("{name} fps1_idx"),
            &out.fps[1],
            &fx.i64s(name, "fps1_idx"),
        );
        check_indices(
            &format!("{name} fps2_idx"),
            &out.fps[2],
            &fx.i64s(name, "fps2_idx"),
        );
        for l in 0..3 {
            for s in 0..3 {
                let key = format!("nbr_l{l}_s{s}");
                let width = fx.dims(name, &key)[1];
                check_table(
                    &format!("{name} {key}"),
                    &out.neighbours[l][s],
                    &fx.i64s(name, &key),
                    width,
                );
            }
            let key = format!("sa{l}_feat");
            assert_close(
                &format!("{name} {key}"),
                &tensor_f32(&out.sa_features[l]),
                &fx.f32s(name, &key),
                1e-4,
            );
            let key = format!("fp{l}_knn");
            let flat: Vec<u32> = out.fp_knn[l].iter().flatten().copied().collect();
            check_indices(&format!("{name} {key}"), &flat, &fx.i64s(name, &key));
            let key = format!("fp{l}_out");
            assert_close(
                &format!("{name} {key}"),
                &tensor_f32(&out.fp_features[l]),
                &fx.f32s(name, &key),
                1e-4,
            );
        }
        check_heads(&fx, name, &out, 1e-4);
        check_topk(&fx, name, &out);
        check_debug(&fx, name, &net, &out, &case["debug_centres"]);
        outputs.insert(name.to_string(), out);
    }

    // Variants: the same input with other FPS starts.
    for variant in index["variants"].as_array().into_iter().flatten() {
        let name = variant["name"].as_str().expect("variant name");
        let base = variant["base_case"].as_str().expect("base_case");
        let starts: Vec<usize> = variant["fps_starts"]
            .as_array()
            .expect("fps_starts")
            .iter()
            .map(|v| v.as_u64().expect("start") as usize)
            .collect();
        let input = points3(&fx.f32s(base, "input_points"));
        let out = net
            .forward(
                &input,
                &FpsSampling::Starts([starts[0], starts[1], starts[2]]),
            )
            .expect("forward");
        let tensors = variant["tensors"].as_object().expect("variant tensors");
        for key in tensors.keys() {
            match key.as_str() {
                k if k.starts_with("fps") => {
                    let l: usize = k[3..4].parse().unwrap();
                    check_indices(&format!("{name} {k}"), &out.fps[l], &fx.i64s(name, k));
                }
                k if k.starts_with("nbr_l") => {
                    let l: usize = k[5..6].parse().unwrap();
                    let s: usize = k[8..9].parse().unwrap();
                    let width = fx.dims(name, k)[1];
                    check_table(
                        &format!("{name} {k}"),
                        &out.neighbours[l][s],
                        &fx.i64s(name, k),
                        width,
                    );
                }
                k if k.ends_with("_knn") => {
                    let l: usize = k[2..3].parse().unwrap();
                    let flat: Vec<u32> = out.fp_knn[l].iter().flatten().copied().collect();
                    check_indices(&format!("{name} {k}"), &flat, &fx.i64s(name, k));
                }
                k if k.starts_with("sa") && k.ends_with("_feat") => {
                    let l: usize = k[2..3].parse().unwrap();
                    assert_close(
                        &format!("{name} {k}"),
                        &tensor_f32(&out.sa_features[l]),
                        &fx.f32s(name, k),
                        1e-4,
                    );
                }
                k if k.starts_with("fp") && k.ends_with("_out") => {
                    let l: usize = k[2..3].parse().unwrap();
                    assert_close(
                        &format!("{name} {k}"),
                        &tensor_f32(&out.fp_features[l]),
                        &fx.f32s(name, k),
                        1e-4,
                    );
                }
                _ => {}
            }
        }
        check_heads(&fx, name, &out, 1e-4);
        // Level 0 does not depend on the later starts.
        let base_out = &outputs[base];
        assert_eq!(
            out.fps[0], base_out.fps[0],
            "{name}: fps0 differs from {base}"
        );
    }
}
