//! PRISM observation HDF5 files (`<scene_id>.hdf5`, through the pure-Rust HDF5 reader): views,
//! images, depth, intrinsics, poses, object names and each observation's grasp and annotation.
#![no_main]
use graspmolmo_data::datasets::prism::PrismScene;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Ok(scene) = PrismScene::from_bytes(data.to_vec(), "fuzz.hdf5".into()) else {
        return;
    };
    let Ok(ids) = scene.view_ids() else {
        return;
    };
    for id in ids.iter().take(4) {
        if let Ok(view) = scene.view(id) {
            let cloud = view.cloud(2.0);
            let _ = cloud.points.len();
            let _ = view.candidates();
        }
        let _ = scene.view_labels(id);
    }
});
