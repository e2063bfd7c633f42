//! The indexed matcher against a brute-force implementation of the reference algorithm on random
//! clouds and grasps, with points placed exactly on box faces and duplicated points (ties); and
//! the matcher's typed errors.

use graspmolmo_core::geometry::{read_grasps, CameraFromGrasp, GripperGeometry};
use graspmolmo_core::{DataError, DepthImage, Intrinsics, PointCloud, RgbImage, RgbdFrame};
use graspmolmo_predict::matcher::{match_grasp, CloudIndex, MatchError, MatchOptions, PointSource};
use proptest::prelude::*;

/// The reference's `get_grasp_points` + `pred_grasp`, point by point (f64, first index on ties).
fn brute_force(
    cloud: &[[f64; 3]],
    k: &Intrinsics,
    grasps: &[CameraFromGrasp],
    px: [f64; 2],
) -> usize {
    let g = GripperGeometry::default();
    let (lo, hi) = g.volume();
    let valid: Vec<usize> = (0..cloud.len())
        .filter(|&i| cloud[i].iter().all(|v| v.is_finite()) && cloud[i][2] > 1e-6)
        .collect();
    let mut best = (f64::INFINITY, usize::MAX);
    for (gi, grasp) in grasps.iter().enumerate() {
        let r = grasp.rotation();
        let t = grasp.translation();
        let z = grasp.axis(2);
        let refp = [0, 1, 2].map(|i| t[i] + g.palm_depth * z[i]);
        let d2 = |p: &[f64; 3]| (0..3).map(|i| (p[i] - refp[i]).powi(2)).sum::<f64>();
        let inside = |p: &[f64; 3]| {
            let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
            (0..3).all(|j| {
                let q = r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2];
                q >= lo[j] && q <= hi[j]
            })
        };
        let pick = |filter: &dyn Fn(&[f64; 3]) -> bool| {
            let mut b: Option<(f64, usize)> = None;
            for &i in &valid {
                if filter(&cloud[i]) {
                    let d = d2(&cloud[i]);
                    if b.is_none_or(|(bd, _)| d < bd) {
                        b = Some((d, i));
                    }
                }
            }
            b
        };
        let chosen = pick(&inside).or_else(|| pick(&|_| true)).unwrap().1;
        if let Some(p) = k.project(cloud[chosen], 1e-6) {
            let d = ((p[0] - px[0]).powi(2) + (p[1] - px[1]).powi(2)).sqrt();
            if d < best.0 {
                best = (d, gi);
            }
        }
    }
    best.1
}

fn rotation(a: f64, b: f64, c: f64) -> [[f64; 3]; 3] {
    let (ca, sa, cb, sb, cc, sc) = (a.cos(), a.sin(), b.cos(), b.sin(), c.cos(), c.sin());
    let rz = [[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]];
    let ry = [[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cc, -sc], [0.0, sc, cc]];
    let mul = |x: [[f64; 3]; 3], y: [[f64; 3]; 3]| {
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| x[i][k] * y[k][j]).sum()))
    };
    mul(mul(rz, ry), rx)
}

fn scene() -> impl Strategy<Value = (Vec<[f64; 3]>, Vec<CameraFromGrasp>, [f64; 2])> {
    let point = (-0.3f64..0.3, -0.3f64..0.3, 0.3f64..1.2).prop_map(|(x, y, z)| [x, y, z]);
    let grasp = (
        -0.25f64..0.25,
        -0.25f64..0.25,
        0.2f64..1.0,
        0.0f64..6.3,
        -1.0f64..1.0,
        -1.0f64..1.0,
    );
    (
        prop::collection::vec(point, 1..300),
        prop::collection::vec(grasp, 1..25),
        (0.0f64..640.0, 0.0f64..480.0),
        any::<u64>(),
    )
        .prop_map(|(mut pts, gs, px, seed)| {
            let grasps: Vec<CameraFromGrasp> = gs
                .iter()
                .map(|&(x, y, z, a, b, c)| {
                    CameraFromGrasp::from_parts(rotation(a, b, c), [x, y, z])
                })
                .collect();
            // Points exactly on faces of some volumes, and duplicates (exact ties).
            for (i, g) in grasps.iter().enumerate().take(5) {
                let local = match (seed >> i) % 3 {
                    0 => [0.041, 0.0, 0.08],
                    1 => [0.0, -0.005, 0.07],
                    _ => [0.01, 0.0, 0.066],
                };
                pts.push(g.apply(local));
            }
            for g in grasps.iter().skip(5).take(5) {
                pts.push(g.apply([0.02, 0.001, 0.09]));
                pts.push(g.apply([-0.03, -0.004, 0.07]));
            }
            let dup = pts[(seed % pts.len() as u64) as usize];
            pts.push(dup);
            pts.insert(0, [f64::NAN, 0.0, 1.0]);
            pts.push([0.0, 0.0, 0.0]);
            (pts, grasps, [px.0, px.1])
        })
}

/// The indexed matcher's answer on a scene, and brute force's (`usize::MAX`: no answer).
fn both(
    pts: &[[f64; 3]],
    grasps: &[CameraFromGrasp],
    px: [f64; 2],
) -> (
    Result<graspmolmo_predict::matcher::MatchResult, MatchError>,
    usize,
) {
    let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0).unwrap();
    let cloud = PointCloud {
        points: pts.to_vec(),
        pixels: vec![],
    };
    (
        match_grasp(&cloud, &k, grasps, px, &MatchOptions::default()),
        brute_force(pts, &k, grasps, px),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]
    #[test]
    fn indexed_matcher_equals_brute_force((pts, grasps, px) in scene()) {
        let (ours, want) = both(&pts, &grasps, px);
        if want == usize::MAX {
            prop_assert!(ours.is_err());
        } else {
            let r = ours.unwrap();
            prop_assert_eq!(r.chosen, want);
            // A warning only when no candidate touches the cloud.
            let touching = r.ranking.iter().any(|c| matches!(c.source, PointSource::InVolume { .. }));
            prop_assert!(r.warnings.is_empty() || !touching);
            // The ranking is sorted and holds every candidate once.
            prop_assert_eq!(r.ranking.len(), grasps.len());
            let d: Vec<f64> = r.ranking.iter().filter_map(|c| c.pixel_distance).collect();
            prop_assert!(d.windows(2).all(|w| w[0] <= w[1]));
        }
    }
}

/// The cloud in other units (x1000, millimetres read as metres) or another frame (100 m away
/// along one axis) than the candidates: every candidate takes the nearest-point fallback far from
/// the cloud, the case the shell search alone made unbounded. Still exact.
fn far_scene() -> impl Strategy<Value = (Vec<[f64; 3]>, Vec<CameraFromGrasp>, [f64; 2])> {
    (
        scene(),
        prop::collection::vec((-0.3f64..0.3, -0.3f64..0.3, 0.3f64..1.2), 0..2000),
        0usize..4,
    )
        .prop_map(|((mut pts, grasps, px), extra, how)| {
            pts.extend(extra.into_iter().map(|(x, y, z)| [x, y, z]));
            for p in pts.iter_mut() {
                match how {
                    0 => *p = p.map(|v| v * 1000.0),
                    1 => p[0] += 100.0,
                    2 => p[2] += 100.0,
                    _ => p[1] -= 100.0,
                }
            }
            (pts, grasps, px)
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]
    #[test]
    fn far_clouds_match_like_brute_force_and_warn((pts, grasps, px) in far_scene()) {
        let (ours, want) = both(&pts, &grasps, px);
        let cloud = PointCloud { points: pts.clone(), pixels: vec![] };
        if want == usize::MAX {
            prop_assert!(ours.is_err());
        } else {
            let r = ours.unwrap();
            prop_assert_eq!(r.chosen, want);
            prop_assert_eq!(r.warnings.len(), 1);
        }
        // Every candidate's nearest point, against brute force (the k-d tree and shells both).
        let index = CloudIndex::build(&cloud).unwrap();
        for g in &grasps {
            let palm = g.apply([0.0, 0.0, GripperGeometry::default().palm_depth]);
            prop_assert_eq!(index.nearest_point(&palm), index.nearest_point_brute_force(&palm));
        }
    }
}

fn one_grasp() -> CameraFromGrasp {
    CameraFromGrasp::from_parts(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [0.0, 0.0, 0.5],
    )
}

#[test]
fn matcher_errors_are_typed() {
    let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0).unwrap();
    let cloud = PointCloud {
        points: vec![[0.0, 0.0, 0.58]],
        pixels: vec![],
    };
    let g = one_grasp();
    let opts = MatchOptions::default();
    assert_eq!(
        match_grasp(&PointCloud::default(), &k, &[g], [1.0, 1.0], &opts).unwrap_err(),
        MatchError::EmptyCloud
    );
    assert_eq!(
        match_grasp(&cloud, &k, &[], [1.0, 1.0], &opts).unwrap_err(),
        MatchError::NoCandidates
    );
    let invalid = PointCloud {
        points: vec![[f64::NAN, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]],
        pixels: vec![],
    };
    assert_eq!(
        match_grasp(&invalid, &k, &[g], [1.0, 1.0], &opts).unwrap_err(),
        MatchError::NoValidPoints { total: 3 }
    );
    let mut bent = g;
    bent.m[0][0] = 2.0;
    let err = match_grasp(&cloud, &k, &[g, bent], [1.0, 1.0], &opts).unwrap_err();
    assert!(
        matches!(err, MatchError::NonRigidGrasp { index: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("grasp 1"));
    let mut nan = g;
    nan.m[1][3] = f64::NAN;
    assert!(matches!(
        match_grasp(&cloud, &k, &[nan], [1.0, 1.0], &opts).unwrap_err(),
        MatchError::NonRigidGrasp { index: 0, .. }
    ));
    let mut mirror = g;
    mirror.m[2][2] = -1.0;
    assert!(matches!(
        match_grasp(&cloud, &k, &[mirror], [1.0, 1.0], &opts).unwrap_err(),
        MatchError::NonRigidGrasp { index: 0, .. }
    ));
    assert!(matches!(
        match_grasp(&cloud, &k, &[g], [f64::NAN, 1.0], &opts).unwrap_err(),
        MatchError::BadPixel { .. }
    ));

    // A far fallback is dropped when asked.
    let far = PointCloud {
        points: vec![[0.5, 0.5, 2.0]],
        pixels: vec![],
    };
    let strict = MatchOptions {
        max_fallback_distance: Some(0.03),
        ..opts
    };
    assert!(matches!(
        match_grasp(&far, &k, &[g], [1.0, 1.0], &strict).unwrap_err(),
        MatchError::NoMatchableCandidate { dropped_far: 1 }
    ));
    assert_eq!(
        match_grasp(&far, &k, &[g], [1.0, 1.0], &opts)
            .unwrap()
            .chosen,
        0
    );
}

#[test]
fn input_errors_are_typed() {
    assert!(matches!(
        Intrinsics::new(0.0, 500.0, 1.0, 1.0).unwrap_err(),
        DataError::Intrinsics(_)
    ));
    assert!(Intrinsics::from_json(r#"{"fx": 0, "fy": 1, "cx": 0, "cy": 0}"#).is_err());
    assert!(Intrinsics::from_json(r#"{"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}"#).is_ok());
    assert!(Intrinsics::from_json(r#"{"fx": 1}"#).is_err());

    let rgb = RgbImage::from_raw(4, 3, vec![0; 36]).unwrap();
    let depth = DepthImage {
        width: 3,
        height: 4,
        data: vec![1.0; 12],
    };
    let err = RgbdFrame::new(rgb, depth, Intrinsics::new(1.0, 1.0, 0.0, 0.0).unwrap()).unwrap_err();
    assert!(matches!(err, DataError::SizeMismatch { .. }), "{err}");

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("grasps.npy");
    std::fs::write(&bad, b"\x93NUMPY garbage").unwrap();
    let err = read_grasps(&bad).unwrap_err();
    assert!(
        matches!(err, DataError::Npy { .. }) && err.to_string().contains("grasps.npy"),
        "{err}"
    );
    // A valid .npy of the wrong shape.
    let bytes = graspmolmo_core::npy::encode_f64(&bad, &[2, 3], &[0.0; 6]).unwrap();
    std::fs::write(&bad, bytes).unwrap();
    let err = read_grasps(&bad).unwrap_err();
    assert!(err.to_string().contains("[N, 4, 4]"), "{err}");
    // Truncated data.
    let mut bytes = graspmolmo_core::npy::encode_f64(&bad, &[1, 4, 4], &[0.0; 16]).unwrap();
    bytes.truncate(bytes.len() - 8);
    std::fs::write(&bad, bytes).unwrap();
    assert!(matches!(
        read_grasps(&bad).unwrap_err(),
        DataError::Npy { .. }
    ));
    // A non-rigid grasp in a file names its index.
    let mut m = [0.0; 32];
    for i in 0..4 {
        m[5 * i] = 1.0;
        m[16 + 5 * i] = 1.0;
    }
    m[16] = 3.0;
    std::fs::write(
        &bad,
        graspmolmo_core::npy::encode_f64(&bad, &[2, 4, 4], &m).unwrap(),
    )
    .unwrap();
    let err = read_grasps(&bad).unwrap_err();
    assert!(err.to_string().contains("grasp 1"), "{err}");
}
