//! The small JSON files a user hands the commands: camera intrinsics, the world-from-camera pose,
//! the hand-eye calibration, the arm's joint limits and the gripper geometry.
#![no_main]
use graspmolmo_core::{GripperGeometry, Intrinsics, WorldFromCamera};
use graspmolmo_robot::calibration::HandEye;
use graspmolmo_robot::fr3::{Fr3, JointLimits};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Some((which, bytes)) = graspmolmo_fuzz::select(data, 5) else {
        return;
    };
    let Ok(text) = std::str::from_utf8(bytes) else {
        return;
    };
    match which {
        0 => {
            if let Ok(k) = Intrinsics::from_json(text) {
                let _ = k.project([0.1, 0.2, 0.5], 1e-6);
                let _ = k.back_project(10.0, 10.0, 0.5);
            }
        }
        1 => {
            if let Ok(t) = WorldFromCamera::from_json(text) {
                let _ = t.inverse();
            }
        }
        2 => {
            if let Ok(h) = HandEye::from_json(text, "fuzz") {
                let _ = h.base_from_camera(&Fr3::default());
            }
        }
        3 => {
            if let Ok(l) = JointLimits::from_json(text, "fuzz") {
                let q = l.centre();
                let _ = l.within(&q, 0.0);
                let _ = l.velocity_at(0, q[0], true);
            }
        }
        _ => {
            if let Ok(g) = serde_json::from_str::<GripperGeometry>(text) {
                let _ = g.check();
            }
        }
    }
});
