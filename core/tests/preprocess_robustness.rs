//! Odd images and prompts: converted or rejected with a clear error, never a panic; and the layout
//! invariants of the spec hold for every image size.

use graspmolmo_core::{DataError, Processor, RgbImage};
use graspmolmo_tests::fixture;
use proptest::prelude::*;

/// One processor for the whole file (the tokenizer takes a moment to load).
fn processor() -> &'static Processor {
    static PROC: std::sync::OnceLock<Processor> = std::sync::OnceLock::new();
    PROC.get_or_init(|| Processor::from_dir(fixture("molmo-tiny")).unwrap())
}

fn png_bytes(img: image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[test]
fn unreadable_and_empty_images_are_errors() {
    let err = RgbImage::open("/nonexistent/frame.png").unwrap_err();
    assert!(
        matches!(err, DataError::Read { .. }) && err.to_string().contains("/nonexistent/frame.png"),
        "{err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    let err = RgbImage::open(&empty).unwrap_err();
    assert!(
        matches!(err, DataError::Image { .. }) && err.to_string().contains("empty.png"),
        "{err}"
    );
    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    assert!(matches!(
        RgbImage::open(&junk).unwrap_err(),
        DataError::Image { .. }
    ));
    assert!(matches!(
        RgbImage::from_raw(0, 10, vec![]).unwrap_err(),
        DataError::EmptyImage { .. }
    ));
    assert!(matches!(
        RgbImage::from_raw(2, 2, vec![0; 11]).unwrap_err(),
        DataError::RawSize { .. }
    ));
}

#[test]
fn grayscale_and_rgba_are_converted() {
    let gray = image::DynamicImage::ImageLuma8(image::GrayImage::from_fn(40, 30, |x, y| {
        image::Luma([(x * 5 + y) as u8])
    }));
    let img = RgbImage::decode(&png_bytes(gray)).unwrap();
    assert_eq!((img.width, img.height), (40, 30));
    assert_eq!(&img.data[3 * 7..3 * 8], &[35, 35, 35]);
    let rgba = image::DynamicImage::ImageRgba8(image::RgbaImage::from_fn(20, 10, |x, _| {
        image::Rgba([x as u8, 2, 3, 0])
    }));
    let img = RgbImage::decode(&png_bytes(rgba)).unwrap();
    // Alpha is dropped, not composited (PIL's convert("RGB")).
    assert_eq!(&img.data[3 * 5..3 * 6], &[5, 2, 3]);
    processor().process(&img, "pour me some tea").unwrap();
}

#[test]
fn extreme_sizes_are_processed() {
    let proc = processor();
    for (w, h) in [(1, 1), (10000, 10), (10, 10000), (2, 1)] {
        let img = RgbImage::from_raw(w, h, vec![128; w * h * 3]).unwrap();
        let out = proc.process(&img, "pour me some tea").unwrap();
        assert_eq!(out.images.len(), out.n_crops * 576 * 588, "{w}x{h}");
        assert!(out.images.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn image_tokens_in_the_prompt_are_rejected() {
    let proc = processor();
    let img = RgbImage::from_raw(8, 8, vec![0; 192]).unwrap();
    let err = proc.process(&img, "pour <im_patch> tea").unwrap_err();
    assert!(
        matches!(err, DataError::ImageTokenInPrompt { .. })
            && err.to_string().contains("<im_patch>"),
        "{err}"
    );
    // Other special-token text is tokenized as the reference does (to its id).
    let ids = proc.text_ids("stop<|endoftext|>").unwrap();
    assert!(ids[1..].contains(&151643));
}

fn check_layout(proc: &Processor, w: usize, h: usize) -> Result<(), TestCaseError> {
    let sp = proc.tokenizer.special();
    let layout = proc.layout(w, h);
    let (rows, cols) = layout.tiling;
    prop_assert!(rows >= 1 && cols >= 1 && rows * cols <= 12);
    let (hp, wp) = (8 * rows + 4, 8 * cols + 4);
    let ids = &layout.input_ids;
    prop_assert_eq!(ids[0], sp.bos());
    prop_assert_eq!(ids.len(), 1 + 158 + hp * (wp + 1) + 2);
    let count = |t: u32| ids.iter().filter(|&&v| v == t).count();
    prop_assert_eq!(count(sp.im_patch), 144 + hp * wp);
    prop_assert_eq!(count(sp.im_col), 12 + hp);
    prop_assert_eq!(count(sp.im_start), 2);
    prop_assert_eq!(count(sp.im_end), 2);
    let idx = &layout.image_input_idx;
    prop_assert_eq!(idx.len(), (1 + rows * cols) * 144);
    let mut seen = vec![false; ids.len()];
    for &i in idx.iter().filter(|&&i| i >= 0) {
        prop_assert_eq!(
            ids[i as usize],
            sp.im_patch,
            "index {} is not an <im_patch>",
            i
        );
        prop_assert!(!seen[i as usize], "index {} used twice", i);
        seen[i as usize] = true;
    }
    prop_assert!(idx.iter().all(|&i| i >= 0 || i == -100));
    // Every <im_patch> receives a feature.
    prop_assert_eq!(seen.iter().filter(|&&s| s).count(), count(sp.im_patch));
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    #[test]
    fn layout_invariants_hold_for_any_size(w in 1usize..=4000, h in 1usize..=4000) {
        check_layout(processor(), w, h)?;
    }

    #[test]
    fn small_images_process_consistently(w in 1usize..=96, h in 1usize..=96, seed in any::<u8>()) {
        let proc = processor();
        let data: Vec<u8> = (0..w * h * 3).map(|i| (i as u8).wrapping_mul(seed | 1)).collect();
        let img = RgbImage::from_raw(w, h, data).unwrap();
        let out = proc.process(&img, "pick up the mug").unwrap();
        prop_assert_eq!(out.images.len(), out.n_crops * 576 * 588);
        prop_assert_eq!(out.image_masks.len(), out.n_crops * 576);
        prop_assert!(out.image_masks[(out.n_crops - 1) * 576..].iter().all(|&m| m == -1.0));
        prop_assert!(out.images.iter().all(|v| v.is_finite() && v.abs() < 2.2));
        check_layout(proc, w, h)?;
    }
}
