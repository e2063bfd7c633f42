//! PRISM's grasp annotation YAML (the `annotation` string of each observation).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let text = String::from_utf8_lossy(data);
    let _ = graspmolmo_data::datasets::prism::parse_annotation(&text);
});
