//! The model's answer text: point syntax (`<point x=.. y=..>`, `<points x1=.. ...>`, bare
//! coordinates) and the grasp description before it (docs/fuzzing.md).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let text = String::from_utf8_lossy(data);
    let parsed = graspmolmo_core::parse_point(&text);
    if let Some(p) = parsed.point() {
        let _ = p.in_range();
        let _ = p.to_pixels(640, 480);
    }
    for p in graspmolmo_core::points::parse_points(&text) {
        let _ = p.to_pixels(1, 1);
    }
    let _ = graspmolmo_core::points::grasp_description(&text);
});
