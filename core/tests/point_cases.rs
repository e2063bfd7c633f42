//! Point parsing equals GraspMolmo's `parse_point` on every case of `grasp-match/grasp_cases.json`.

use graspmolmo_core::points::{
    grasp_description, graspmolmo_target, parse_points, points_to_text_escaped,
};
use graspmolmo_core::{parse_point, Point, PointParse};
use graspmolmo_tests::{json_f64, read_json, same_f64};

#[test]
fn parse_cases_match_the_reference() {
    let cases = read_json("grasp-match/grasp_cases.json");
    let list = cases["parse_point_cases"]
        .as_array()
        .expect("parse_point_cases");
    assert!(!list.is_empty());
    for case in list {
        let text = case["text"].as_str().unwrap();
        let got = parse_point(text);
        let want = &case["normalized"];
        if want.is_null() {
            assert!(
                matches!(got, PointParse::NoPoint | PointParse::Malformed { .. }),
                "{text:?}: {got:?}"
            );
        } else if let Some(raises) = want.get("raises") {
            match raises.as_str().unwrap() {
                "TypeError" => assert!(
                    matches!(got, PointParse::MissingCoordinate { .. }),
                    "{text:?}: {got:?}"
                ),
                "ValueError" => assert!(
                    matches!(got, PointParse::BadNumber { .. }),
                    "{text:?}: {got:?}"
                ),
                other => panic!("unknown exception {other}"),
            }
        } else {
            // Expected values may be non-finite (written "nan" / "inf" in the fixture JSON).
            let p = got.point().unwrap_or_else(|| panic!("{text:?}: {got:?}"));
            let (wx, wy) = (json_f64(&want[0]), json_f64(&want[1]));
            assert!(
                same_f64(p.x, wx) && same_f64(p.y, wy),
                "{text:?}: {:?} vs {:?}",
                [p.x, p.y],
                [wx, wy]
            );
            let px = &case["pixels_640x480"];
            let (u, v) = p.to_pixels(640, 480);
            let (wu, wv) = (json_f64(&px[0]), json_f64(&px[1]));
            assert!(
                same_f64(u, wu) && same_f64(v, wv),
                "{text:?} pixels: {:?} vs {:?}",
                [u, v],
                [wu, wv]
            );
        }
    }
}

#[test]
fn formatting_round_trips() {
    let target = graspmolmo_target(
        "pour me some tea",
        "The grasp is on the handle",
        Point { x: 61.54, y: 40.6 },
    );
    assert!(target.ends_with(
        "\n\n<point x=\"61.5\" y=\"40.6\" alt=\"Where to grasp the object\">Where to grasp the object</point>"
    ));
    assert_eq!(
        grasp_description(&target).as_deref(),
        Some("The grasp is on the handle")
    );
    assert_eq!(
        parse_point(&target).point(),
        Some(Point { x: 61.5, y: 40.6 })
    );
    let multi = points_to_text_escaped(
        &[Point { x: 30.1, y: 44.4 }, Point { x: 10.0, y: 20.5 }],
        "mugs",
        "mugs",
    );
    assert_eq!(
        multi,
        "<points x1=\"10.0\" y1=\"20.5\" x2=\"30.1\" y2=\"44.4\" alt=\"mugs\">mugs</points>"
    );
    assert_eq!(parse_points(&multi).len(), 2);
    assert_eq!(
        parse_point(&points_to_text_escaped(
            &[Point { x: 1.0, y: 2.0 }],
            "a & <b>",
            "x"
        ))
        .point(),
        Some(Point { x: 1.0, y: 2.0 })
    );
}

#[test]
fn truncated_and_odd_outputs_never_panic() {
    let full = "In order to ... <point x=\"61.5\" y=\"40.6\" alt=\"Where\">Where</point>";
    for end in 0..=full.len() {
        if full.is_char_boundary(end) {
            let _ = parse_point(&full[..end]);
        }
    }
    assert!(matches!(
        parse_point("<point x=\"1\" y=\"2\"></point>"),
        PointParse::Found { .. }
    ));
    assert!(matches!(
        parse_point("<point x=\"1\" x=\"2\" y=\"3\"></point>"),
        PointParse::Malformed { .. }
    ));
    assert!(matches!(
        parse_point("<point x=\"1\" y=\"2\" alt=\"&bogus;\"></point>"),
        PointParse::Malformed { .. }
    ));
    let out_of_range = parse_point("<point x=\"150\" y=\"-3\"></point>")
        .point()
        .unwrap();
    assert!(!out_of_range.in_range());
}
