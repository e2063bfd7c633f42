//! Frame conventions of docs/design/graspmolmo-pipeline.md §1.4-1.5 and the training token format of
//! docs/design/molmo-model.md §12.2.

use graspmolmo_core::geometry::{
    from_taskgrasp, opengl_to_opencv, world_to_camera, Camera, TaskGraspFrame, Transform, World,
};
use graspmolmo_core::prompt::training_tokens;
use graspmolmo_core::{Intrinsics, MolmoTokenizer};
use graspmolmo_tests::fixture;

fn close(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> bool {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .all(|(x, y)| (x - y).abs() < 1e-12)
}

#[test]
fn taskgrasp_conversion_is_the_spec_matrix() {
    let c = [
        [0.0, 0.0, 1.0, -0.09],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let c_inv = [
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 0.0],
        [1.0, 0.0, 0.0, 0.09],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let id: Transform<Camera, TaskGraspFrame> = Transform::identity();
    let g = from_taskgrasp(&id);
    assert!(close(&g.m, &c));
    assert!(close(&g.inverse().m, &c_inv));
    g.check_rigid().unwrap();
    // ACRONYM z (approach) is TaskGrasp x; the ACRONYM origin is 0.09 m behind along it.
    assert_eq!(g.axis(2), [1.0, 0.0, 0.0]);
    assert_eq!(g.translation(), [-0.09, 0.0, 0.0]);
}

#[test]
fn world_grasps_come_into_the_camera_frame() {
    let gl = [
        [1.0, 0.0, 0.0, 0.1],
        [0.0, 0.0, -1.0, -0.5],
        [0.0, 1.0, 0.0, 0.4],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let cam = opengl_to_opencv(&gl);
    cam.check_rigid().unwrap();
    // OpenCV y (down) and z (forward) are the negated OpenGL y and z.
    assert_eq!(cam.axis(1), [0.0, 0.0, -1.0]);
    assert_eq!(cam.axis(2), [0.0, 1.0, 0.0]);
    let g_world: Transform<World, graspmolmo_core::geometry::Grasp> = Transform::from_parts(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [0.1, 0.5, 0.4],
    );
    let g_cam = world_to_camera(&cam, &g_world);
    // The grasp sits 1 m straight ahead of the camera.
    let t = g_cam.translation();
    assert!(
        t[0].abs() < 1e-12 && t[1].abs() < 1e-12 && (t[2] - 1.0).abs() < 1e-12,
        "{t:?}"
    );
    assert!(close(&cam.compose(&g_cam).m, &g_world.m));
    let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0).unwrap();
    let p = k.back_project(100.0, 50.0, 2.0);
    let uv = k.project(p, 1e-6).unwrap();
    assert!((uv[0] - 100.0).abs() < 1e-9 && (uv[1] - 50.0).abs() < 1e-9);
    assert!(k.project([0.0, 0.0, -1.0], 1e-6).is_none());
}

#[test]
fn training_tokens_shift_and_mask_as_the_original() {
    let tok = MolmoTokenizer::from_file(fixture("tokenizer/tokenizer.json")).unwrap();
    let prefix = [
        tok.special().bos(),
        tok.special().im_start,
        tok.special().im_end,
    ];
    let t = training_tokens(
        &tok,
        &prefix[1..],
        "Point to the mug",
        "<point x=\"1.0\" y=\"2.0\" alt=\"m\">m</point>",
    )
    .unwrap();
    let user = tok.encode(" User: Point to the mug Assistant:").unwrap();
    let answer = tok
        .encode(" <point x=\"1.0\" y=\"2.0\" alt=\"m\">m</point>")
        .unwrap();
    let mut labels = prefix[1..].to_vec();
    labels.extend(&user);
    labels.extend(&answer);
    labels.push(151643);
    assert_eq!(t.labels, labels);
    assert_eq!(t.input_ids[0], 151643);
    assert_eq!(&t.input_ids[1..], &labels[..labels.len() - 1]);
    let n_prompt = 2 + user.len();
    assert!(t.loss_mask[..n_prompt].iter().all(|&m| m == 0));
    assert!(t.loss_mask[n_prompt..].iter().all(|&m| m == 1));
    assert_eq!(t.loss_mask.len(), t.labels.len());
    assert!(training_tokens(&tok, &[], "x", "").is_err());
}
