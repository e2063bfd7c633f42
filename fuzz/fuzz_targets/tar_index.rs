//! Tar shards (PRISM's and TaskGrasp's `*.tar`): the member index and reading members back.
#![no_main]
use graspmolmo_data::datasets::tar_index::TarIndex;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let root = graspmolmo_fuzz::fresh_dir("tar");
    std::fs::create_dir_all(root.join("shards")).expect("scratch folder");
    std::fs::write(root.join("shards/fuzz.tar"), data).expect("scratch write");
    let Ok(index) = TarIndex::open(&root, &["shards"]) else {
        return;
    };
    let _ = index.len();
    // Every member the index lists reads back whole or fails with an error.
    for (name, m) in index.members() {
        assert!(index.get(name).is_some());
        let _ = index.read(m);
    }
});
