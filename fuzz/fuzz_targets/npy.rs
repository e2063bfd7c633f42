//! `.npy` arrays (NumPy's format: grasps, depth, TaskGrasp's scans) and the grasp-array check.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let path = Path::new("fuzz.npy");
    if let Ok(a) = graspmolmo_core::npy::NpyArray::from_bytes(data, path) {
        let _ = graspmolmo_core::geometry::grasps_from_npy(&a, path);
    }
});
