//! Colour and depth images: PNG/JPEG colour, 16-bit PNG and float `.npy` depth, and the size
//! check that pairs them with intrinsics into a frame.
#![no_main]
use graspmolmo_core::{DepthImage, DepthOptions, Intrinsics, RgbImage, RgbdFrame};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Some((which, bytes)) = graspmolmo_fuzz::select(data, 3) else {
        return;
    };
    let k = Intrinsics::new(100.0, 100.0, 32.0, 24.0).expect("valid intrinsics");
    match which {
        0 => {
            if let Ok(rgb) = RgbImage::decode(bytes) {
                let n = rgb.width * rgb.height;
                let depth = DepthImage::from_u16(
                    rgb.width,
                    rgb.height,
                    std::iter::repeat_n(1000, n),
                    0.001,
                );
                let _ = RgbdFrame::new(rgb, depth, k);
            }
        }
        _ => {
            let opts = DepthOptions {
                raw_8bit: which == 2,
            };
            if let Ok(depth) = DepthImage::decode(bytes, 0.001, opts, "fuzz-depth") {
                let _ = depth.to_cloud(&k);
                let rgb = RgbImage::from_raw(2, 2, vec![0; 12]).expect("a 2x2 image");
                let _ = RgbdFrame::new(rgb, depth, k);
            }
        }
    }
});
