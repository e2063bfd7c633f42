//! Between ROS 2 messages and the predictor's types: `sensor_msgs/Image` (rgb8, bgr8, rgba8,
//! bgra8 colour; 16UC1 millimetre or 32FC1 metre depth, as RealSense and Azure Kinect drivers
//! publish) to [`RgbImage`] / [`DepthImage`], `CameraInfo`'s `k` to [`Intrinsics`], `Pose`s to
//! [`CameraFromGrasp`] and back, the overlay to an rgb8 `Image`, and the grasps as RViz markers.
//! Every check names the topic and the field at fault.

use graspmolmo_core::{CameraFromGrasp, DepthImage, GripperGeometry, Intrinsics, RgbImage};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion};

use crate::error::{Result, Ros2Error};
use crate::msgs::geometry_msgs::{Point, Pose, PoseArray, Quaternion as QuatMsg};
use crate::msgs::sensor_msgs::{CameraInfo, Image};
use crate::msgs::std_msgs::{ColorRGBA, Header};
use crate::msgs::visualization_msgs::{
    Marker, MarkerArray, ADD, DELETEALL, LINE_STRIP, TEXT_VIEW_FACING,
};

/// How far a pose's quaternion may be from unit length before it is refused.
pub const QUATERNION_TOLERANCE: f64 = 1e-3;

/// Checks an image's size fields against its data: `bytes_per_pixel` bytes a pixel.
fn check_layout(msg: &Image, topic: &str, bytes_per_pixel: usize) -> Result<(usize, usize, usize)> {
    let (w, h, step) = (msg.width as usize, msg.height as usize, msg.step as usize);
    if w == 0 || h == 0 {
        return Err(Ros2Error::input(
            topic,
            format!("the image is empty ({w}x{h})"),
        ));
    }
    if step < w * bytes_per_pixel {
        return Err(Ros2Error::input(
            topic,
            format!(
                "step {step} is shorter than a row of {w} {} pixels ({} bytes)",
                msg.encoding,
                w * bytes_per_pixel
            ),
        ));
    }
    let need = step * (h - 1) + w * bytes_per_pixel;
    if msg.data.len() < need {
        return Err(Ros2Error::input(
            topic,
            format!(
                "data has {} bytes; a {w}x{h} {} image with step {step} needs {need}",
                msg.data.len(),
                msg.encoding
            ),
        ));
    }
    Ok((w, h, step))
}

/// A colour image: rgb8, bgr8, rgba8 or bgra8 (alpha dropped).
pub fn rgb_from_image(msg: &Image, topic: &str) -> Result<RgbImage> {
    let (channels, order): (usize, [usize; 3]) = match msg.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        other => {
            return Err(Ros2Error::input(
                topic,
                format!("unsupported colour encoding {other:?} (rgb8, bgr8, rgba8 or bgra8)"),
            ))
        }
    };
    let (w, h, step) = check_layout(msg, topic, channels)?;
    let mut data = Vec::with_capacity(w * h * 3);
    for row in msg.data.chunks(step).take(h) {
        for px in row[..w * channels].chunks_exact(channels) {
            data.extend(order.iter().map(|&c| px[c]));
        }
    }
    RgbImage::from_raw(w, h, data).map_err(|e| Ros2Error::input(topic, e.to_string()))
}

/// A depth image: 16UC1 (or mono16) in millimetres, or 32FC1 in metres; 0 and NaN are "no depth".
pub fn depth_from_image(msg: &Image, topic: &str) -> Result<DepthImage> {
    let big = msg.is_bigendian != 0;
    let depth = match msg.encoding.as_str() {
        "16UC1" | "mono16" => {
            let (w, h, step) = check_layout(msg, topic, 2)?;
            let values = msg.data.chunks(step).take(h).flat_map(|row| {
                row[..w * 2].chunks_exact(2).map(move |b| {
                    let b = [b[0], b[1]];
                    if big {
                        u16::from_be_bytes(b)
                    } else {
                        u16::from_le_bytes(b)
                    }
                })
            });
            DepthImage::from_u16(w, h, values, 0.001)
        }
        "32FC1" => {
            let (w, h, step) = check_layout(msg, topic, 4)?;
            let data = msg
                .data
                .chunks(step)
                .take(h)
                .flat_map(|row| {
                    row[..w * 4].chunks_exact(4).map(move |b| {
                        let b = [b[0], b[1], b[2], b[3]];
                        if big {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        }
                    })
                })
                .collect();
            DepthImage {
                width: w,
                height: h,
                data,
            }
        }
        other => {
            return Err(Ros2Error::input(
                topic,
                format!(
                    "unsupported depth encoding {other:?} (16UC1 in millimetres or 32FC1 in metres)"
                ),
            ))
        }
    };
    if !depth.data.iter().any(|&d| d > 0.0 && d.is_finite()) {
        return Err(Ros2Error::input(
            topic,
            format!(
                "the {}x{} depth image has no valid pixel (all 0, NaN or infinite)",
                depth.width, depth.height
            ),
        ));
    }
    Ok(depth)
}

/// The pinhole intrinsics of `CameraInfo.k` (the distortion model is not applied: give the
/// rectified or the driver's aligned image, as GraspMolmo assumes a pinhole camera).
pub fn intrinsics_from_info(msg: &CameraInfo, topic: &str) -> Result<Intrinsics> {
    if msg.k.iter().all(|&v| v == 0.0) {
        return Err(Ros2Error::input(
            topic,
            "k is all zero (an uncalibrated camera): no intrinsics",
        ));
    }
    let k = [
        [msg.k[0], msg.k[1], msg.k[2]],
        [msg.k[3], msg.k[4], msg.k[5]],
        [msg.k[6], msg.k[7], msg.k[8]],
    ];
    Intrinsics::from_k(k).map_err(|e| Ros2Error::input(topic, format!("k: {e}")))
}

/// A pose as a camera-from-grasp transform; the quaternion must be of unit length (within
/// [`QUATERNION_TOLERANCE`]) and finite.
pub fn grasp_from_pose(p: &Pose) -> std::result::Result<CameraFromGrasp, String> {
    let q = &p.orientation;
    let t = &p.position;
    if ![q.x, q.y, q.z, q.w, t.x, t.y, t.z]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err("the pose has a non-finite value".into());
    }
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = quat.norm();
    if (n - 1.0).abs() > QUATERNION_TOLERANCE {
        return Err(format!("the orientation has norm {n:.4}, not 1"));
    }
    let r = UnitQuaternion::from_quaternion(quat).to_rotation_matrix();
    let m = r.matrix();
    let rot = [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ];
    Ok(CameraFromGrasp::from_parts(rot, [t.x, t.y, t.z]))
}

/// A camera-from-grasp transform as a pose (its rotation as a unit quaternion).
pub fn pose_from_grasp(g: &CameraFromGrasp) -> Pose {
    let r = g.rotation();
    let m = Matrix3::new(
        r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
    );
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    let t = g.translation();
    Pose {
        position: Point {
            x: t[0],
            y: t[1],
            z: t[2],
        },
        orientation: QuatMsg {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// The candidates of a `PoseArray`; an empty array or a bad pose is refused (naming its index).
pub fn grasps_from_pose_array(msg: &PoseArray, topic: &str) -> Result<Vec<CameraFromGrasp>> {
    if msg.poses.is_empty() {
        return Err(Ros2Error::input(
            topic,
            "the candidate set is empty: nothing to choose from",
        ));
    }
    msg.poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            grasp_from_pose(p).map_err(|why| Ros2Error::input(topic, format!("poses[{i}]: {why}")))
        })
        .collect()
}

/// An RGB image as an rgb8 `Image` with `header`.
pub fn image_from_rgb(rgb: &RgbImage, header: &Header) -> Image {
    Image {
        header: header.clone(),
        height: rgb.height as u32,
        width: rgb.width as u32,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: (rgb.width * 3) as u32,
        data: rgb.data.clone(),
    }
}

const CHOSEN: ColorRGBA = ColorRGBA {
    r: 0.16,
    g: 0.35,
    b: 1.0,
    a: 1.0,
};
const RANKED: ColorRGBA = ColorRGBA {
    r: 0.9,
    g: 0.16,
    b: 0.16,
    a: 0.6,
};

/// RViz markers of a prediction, in the camera frame of `header`: one DELETEALL (the previous
/// answer's markers go), the chosen grasp's gripper "U" (blue, 4 mm lines), the next `ranked`
/// candidates' (red, 2 mm, translucent) in ranking order, and `text` above the chosen grasp.
pub fn grasp_markers(
    header: &Header,
    chosen: &CameraFromGrasp,
    ranked: &[CameraFromGrasp],
    gripper: &GripperGeometry,
    text: &str,
) -> MarkerArray {
    let u = |g: &CameraFromGrasp| -> Vec<Point> {
        gripper
            .draw_points()
            .iter()
            .map(|p| {
                let q = g.apply(*p);
                Point {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                }
            })
            .collect()
    };
    let line = |id: i32, ns: &str, g: &CameraFromGrasp, width: f64, color: ColorRGBA| Marker {
        header: header.clone(),
        ns: ns.into(),
        id,
        kind: LINE_STRIP,
        action: ADD,
        scale: crate::msgs::geometry_msgs::Vector3 {
            x: width,
            ..Default::default()
        },
        color,
        points: u(g),
        ..Default::default()
    };
    let mut markers = vec![Marker {
        header: header.clone(),
        action: DELETEALL,
        ..Default::default()
    }];
    markers.push(line(0, "graspmolmo/chosen", chosen, 0.004, CHOSEN));
    for (i, g) in ranked.iter().enumerate() {
        markers.push(line(i as i32, "graspmolmo/ranked", g, 0.002, RANKED));
    }
    let t = chosen.translation();
    // Above the grasp in the OpenCV camera frame is -y.
    let pose = Pose {
        position: Point {
            x: t[0],
            y: t[1] - 0.05,
            z: t[2],
        },
        ..Default::default()
    };
    markers.push(Marker {
        header: header.clone(),
        ns: "graspmolmo/text".into(),
        kind: TEXT_VIEW_FACING,
        action: ADD,
        pose,
        scale: crate::msgs::geometry_msgs::Vector3 {
            z: 0.02,
            ..Default::default()
        },
        color: ColorRGBA {
            r: 1.0,
            g: 1.0,
            b: 1.0,
            a: 1.0,
        },
        text: text.into(),
        ..Default::default()
    });
    MarkerArray { markers }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>, big: bool) -> Image {
        Image {
            encoding: encoding.into(),
            width: w,
            height: h,
            step,
            data,
            is_bigendian: big as u8,
            ..Default::default()
        }
    }

    #[test]
    fn colour_encodings_reorder_channels_and_skip_row_padding() {
        // 2x2 bgr8 with 2 bytes of padding per row.
        let data = vec![1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        let rgb = rgb_from_image(&image("bgr8", 2, 2, 8, data, false), "/c").unwrap();
        assert_eq!(rgb.data, vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        let rgba = image("rgba8", 1, 1, 4, vec![9, 8, 7, 255], false);
        assert_eq!(rgb_from_image(&rgba, "/c").unwrap().data, vec![9, 8, 7]);
        let e = rgb_from_image(&image("yuv422", 2, 2, 4, vec![0; 8], false), "/c").unwrap_err();
        assert!(
            e.to_string()
                .starts_with("/c: unsupported colour encoding \"yuv422\""),
            "{e}"
        );
        let e = rgb_from_image(&image("rgb8", 2, 2, 6, vec![0; 11], false), "/c").unwrap_err();
        assert!(e.to_string().contains("data has 11 bytes"), "{e}");
        let e = rgb_from_image(&image("rgb8", 2, 2, 5, vec![0; 12], false), "/c").unwrap_err();
        assert!(e.to_string().contains("step 5 is shorter"), "{e}");
    }

    #[test]
    fn depth_is_millimetres_or_metres_in_either_byte_order() {
        let mm = [1000u16, 0, 1500, 65535];
        let le: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
        let be: Vec<u8> = mm.iter().flat_map(|v| v.to_be_bytes()).collect();
        let a = depth_from_image(&image("16UC1", 2, 2, 4, le, false), "/d").unwrap();
        let b = depth_from_image(&image("16UC1", 2, 2, 4, be, true), "/d").unwrap();
        assert_eq!(a, b);
        assert_eq!(a.data, vec![1.0, 0.0, 1.5, 65.535]);
        let m: Vec<u8> = [0.5f32, f32::NAN]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let f = depth_from_image(&image("32FC1", 2, 1, 8, m, false), "/d").unwrap();
        assert_eq!(f.data[0], 0.5);
        assert!(f.data[1].is_nan());
        let e = depth_from_image(&image("16UC1", 2, 1, 4, vec![0; 4], false), "/d").unwrap_err();
        assert!(e.to_string().contains("no valid pixel"), "{e}");
        let e = depth_from_image(&image("8UC3", 1, 1, 3, vec![1; 3], false), "/d").unwrap_err();
        assert!(
            e.to_string()
                .contains("unsupported depth encoding \"8UC3\""),
            "{e}"
        );
    }

    #[test]
    fn poses_round_trip_through_quaternions_and_bad_ones_name_their_index() {
        let c = std::f64::consts::FRAC_1_SQRT_2;
        // 90 degrees about z, then a translation.
        let g = CameraFromGrasp::from_parts(
            [
                [c * c * 2.0 - 1.0, -1.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            [0.1, -0.2, 0.7],
        );
        let p = pose_from_grasp(&g);
        assert!((p.orientation.z - c).abs() < 1e-12 && (p.orientation.w - c).abs() < 1e-12);
        let back = grasp_from_pose(&p).unwrap();
        for (a, b) in back.m.iter().flatten().zip(g.m.iter().flatten()) {
            assert!((a - b).abs() < 1e-12);
        }
        let mut bad = PoseArray {
            poses: vec![p, p],
            ..Default::default()
        };
        bad.poses[1].orientation.w = 2.0;
        let e = grasps_from_pose_array(&bad, "/g").unwrap_err().to_string();
        assert!(
            e.starts_with("/g: poses[1]: the orientation has norm"),
            "{e}"
        );
        let e = grasps_from_pose_array(&PoseArray::default(), "/g").unwrap_err();
        assert!(e.to_string().contains("empty"));
    }

    #[test]
    fn camera_info_k_becomes_the_intrinsics() {
        let mut info = CameraInfo {
            k: [600.0, 0.0, 320.0, 0.0, 610.0, 240.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        let k = intrinsics_from_info(&info, "/i").unwrap();
        assert_eq!(
            k.k,
            [[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]]
        );
        info.k = [0.0; 9];
        let e = intrinsics_from_info(&info, "/i").unwrap_err();
        assert!(e.to_string().contains("uncalibrated"), "{e}");
    }
}
