//! The matcher reproduces GraspMolmo's `depth_to_pc`, `get_grasp_points` and `pred_grasp` on every
//! case of `grasp-match/` (points within 1e-6, pixels within 1e-4, indices exact).

use graspmolmo_core::{parse_point, DepthImage};
use graspmolmo_predict::matcher::{match_grasp, CloudIndex, MatchOptions, PointSource};
use graspmolmo_tests::grasp_match::Fixture;
use graspmolmo_tests::read_json;

#[test]
fn depth_to_cloud_matches() {
    let c = Fixture::load();
    let dims = c.dims("depth");
    let depth = DepthImage {
        width: dims[1],
        height: dims[0],
        data: c.tensors["depth"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
    };
    let ours = depth.to_cloud(&c.intrinsics());
    let want = c.cloud();
    assert_eq!(ours.len(), want.len());
    for (a, b) in ours.points.iter().zip(&want.points) {
        for j in 0..3 {
            assert!((a[j] - b[j]).abs() <= 1e-6, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn grasp_points_and_pixels_match() {
    let c = Fixture::load();
    let index = CloudIndex::build(&c.cloud()).unwrap();
    let k = c.intrinsics();
    let want_pts = c.f64s("grasp_points");
    let want_px = c.f64s("grasp_points_px");
    let counts = c.f64s("in_volume_count");
    let fallback = c.f64s("fallback");
    let rows = c.f64s("chosen_pc_index");
    let grasps = c.grasps();
    assert!(!grasps.is_empty());
    for (i, g) in grasps.iter().enumerate() {
        let gp = index.grasp_point(g, &MatchOptions::default().gripper);
        for j in 0..3 {
            assert!(
                (gp.point[j] - want_pts[3 * i + j]).abs() <= 1e-6,
                "grasp {i} point {:?}",
                gp.point
            );
        }
        assert_eq!(gp.cloud_index as f64, rows[i], "grasp {i} cloud row");
        match gp.source {
            PointSource::InVolume { count } => {
                assert_eq!(fallback[i], 0.0, "grasp {i} should fall back");
                assert_eq!(count as f64, counts[i], "grasp {i} in-volume count");
            }
            PointSource::Fallback { .. } => {
                assert_eq!(
                    fallback[i], 1.0,
                    "grasp {i} should have points in its volume"
                );
                assert_eq!(counts[i], 0.0);
            }
        }
        let px = k.project(gp.point, 1e-6).unwrap();
        assert!(
            (px[0] - want_px[2 * i]).abs() <= 1e-4 && (px[1] - want_px[2 * i + 1]).abs() <= 1e-4,
            "grasp {i} pixel"
        );
    }
}

#[test]
fn predicted_points_choose_the_reference_grasp() {
    let c = Fixture::load();
    let (cloud, k, grasps) = (c.cloud(), c.intrinsics(), c.grasps());
    let pts = c.f64s("pred_points_px");
    let want = c.f64s("pred_grasp_idx");
    for (i, w) in want.iter().enumerate() {
        let r = match_grasp(
            &cloud,
            &k,
            &grasps,
            [pts[2 * i], pts[2 * i + 1]],
            &MatchOptions::default(),
        )
        .unwrap();
        assert_eq!(r.chosen as f64, *w, "prediction {i}");
    }

    // End to end from the model's text, as `pred_grasp` does it.
    let json = read_json("grasp-match/grasp_cases.json");
    let size = &json["pred_grasp_image_size_WxH"];
    let (w, h) = (
        size[0].as_u64().unwrap() as usize,
        size[1].as_u64().unwrap() as usize,
    );
    for case in json["pred_grasp"].as_array().unwrap() {
        let text = case["model_output"].as_str().unwrap();
        let point = parse_point(text)
            .point()
            .unwrap_or_else(|| panic!("{text}"));
        let (u, v) = point.to_pixels(w, h);
        let want_px = case["point_px"].as_array().unwrap();
        assert!(
            (u - want_px[0].as_f64().unwrap()).abs() < 1e-9
                && (v - want_px[1].as_f64().unwrap()).abs() < 1e-9
        );
        let r = match_grasp(&cloud, &k, &grasps, [u, v], &MatchOptions::default()).unwrap();
        assert_eq!(
            r.chosen as u64,
            case["grasp_idx"].as_u64().unwrap(),
            "{text}"
        );
        let d0 = r.ranking[0].pixel_distance.unwrap();
        let d1 = r.ranking[1].pixel_distance.unwrap();
        assert!(
            (d0 - case["dist_px_best"].as_f64().unwrap()).abs() <= 1e-4,
            "{text}: best distance {d0}"
        );
        assert!(
            (d1 - case["dist_px_second"].as_f64().unwrap()).abs() <= 1e-4,
            "{text}: second distance {d1}"
        );
    }
}
