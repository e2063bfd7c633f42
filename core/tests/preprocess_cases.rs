//! The image processor equals the reference on every image of `preprocess/preprocess_cases.json`
//! (ids, indices and masks exact, pixels within 1e-5) and on the resize unit cases (1e-6).

use candle_core::{DType, Tensor};
use graspmolmo_core::preprocess::{resize_and_pad, resize_tf_antialias, select_tiling};
use graspmolmo_core::{Processor, ProcessorConfig, RgbImage};
use graspmolmo_tests::{
    fixture, load_safetensors as load, max_abs_diff_f32 as max_abs_diff, read_json,
};

fn flat<T: candle_core::WithDType>(t: &Tensor, dtype: DType) -> Vec<T> {
    t.to_dtype(dtype)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn processor() -> Processor {
    Processor::from_dir(fixture("molmo-tiny")).unwrap()
}

#[test]
fn every_fixture_image_matches() {
    let cases = read_json("preprocess/preprocess_cases.json");
    let prompt = cases["prompt"].as_str().unwrap();
    let proc = processor();
    let images = cases["images"].as_object().expect("images");
    assert!(!images.is_empty());
    for (name, case) in images {
        let img =
            RgbImage::open(fixture("preprocess").join(case["png"].as_str().unwrap())).unwrap();
        assert_eq!(
            (img.width as u64, img.height as u64),
            (
                case["width"].as_u64().unwrap(),
                case["height"].as_u64().unwrap()
            )
        );
        let out = proc.process(&img, prompt).unwrap();
        let want = load(&format!("preprocess/{name}.safetensors"));
        let tiling = case["tiling_rows_cols"].as_array().unwrap();
        assert_eq!(
            out.tiling,
            (
                tiling[0].as_u64().unwrap() as usize,
                tiling[1].as_u64().unwrap() as usize
            ),
            "{name} tiling"
        );
        assert_eq!(
            out.n_crops as u64,
            case["n_crops_including_global"].as_u64().unwrap()
        );

        let ids: Vec<i64> = flat(&want["input_ids"], DType::I64);
        assert_eq!(
            out.input_ids.iter().map(|&v| v as i64).collect::<Vec<_>>(),
            ids,
            "{name} input_ids"
        );
        let idx: Vec<i64> = flat(&want["image_input_idx"], DType::I64);
        assert_eq!(
            out.image_input_idx
                .iter()
                .map(|&v| v as i64)
                .collect::<Vec<_>>(),
            idx,
            "{name} image_input_idx"
        );
        let masks: Vec<f32> = flat(&want["image_masks"], DType::F32);
        assert_eq!(out.image_masks, masks, "{name} image_masks");
        let pixels: Vec<f32> = flat(&want["images"], DType::F32);
        assert_eq!(
            want["images"].dims(),
            [out.n_crops, out.patches_per_crop, out.patch_dim]
        );
        let d = max_abs_diff(&out.images, &pixels);
        assert!(d <= 1e-5, "{name} images differ by {d}");
    }
}

#[test]
fn resize_cases_match() {
    let t = load("preprocess/resize_cases.safetensors");
    let src = &t["src_uint8"];
    let (h, w, _) = src.dims3().unwrap();
    let bytes: Vec<u8> = flat(src, DType::U8);
    let k = 1.0f32 / 255.0;
    let srcf: Vec<f32> = bytes.iter().map(|&v| v as f32 * k).collect();
    let mut n = 0;
    for (key, want) in &t {
        let Some(size) = key.strip_prefix("resized_") else {
            continue;
        };
        let (oh, ow) = size.split_once('x').unwrap();
        let (oh, ow): (usize, usize) = (oh.parse().unwrap(), ow.parse().unwrap());
        let ours = resize_tf_antialias(&srcf, h, w, 3, oh, ow);
        let d = max_abs_diff(&ours, &flat::<f32>(want, DType::F32));
        assert!(d <= 1e-6, "resize to {oh}x{ow} differs by {d}");
        n += 1;
    }
    assert!(n > 0, "no resize cases");

    let img = RgbImage::from_raw(w, h, bytes).unwrap();
    for (key, want) in &t {
        let Some(size) = key
            .strip_prefix("resize_and_pad_")
            .and_then(|k| k.strip_suffix("_image"))
        else {
            continue;
        };
        let (dh, dw) = size.split_once('x').unwrap();
        let (dh, dw): (usize, usize) = (dh.parse().unwrap(), dw.parse().unwrap());
        let (ours, mask) = resize_and_pad(&img, dh, dw, &ProcessorConfig::default());
        let d = max_abs_diff(&ours, &flat::<f32>(want, DType::F32));
        assert!(d <= 1e-6, "resize_and_pad {dh}x{dw} differs by {d}");
        let want_mask: Vec<u8> = flat(&t[&format!("resize_and_pad_{size}_mask")], DType::U8);
        assert_eq!(mask.iter().map(|&b| b as u8).collect::<Vec<_>>(), want_mask);
    }
}

#[test]
fn tiling_table_of_the_spec() {
    // docs/design/molmo-model.md §8.3 (width x height -> rows, cols).
    let cfg = ProcessorConfig::default();
    for (w, h, want) in [
        (640, 480, (2, 3)),
        (480, 640, (3, 2)),
        (1280, 720, (3, 4)),
        (1920, 1080, (3, 4)),
        (800, 600, (3, 4)),
        (4000, 3000, (3, 4)),
        (1024, 1024, (3, 3)),
        (336, 336, (1, 1)),
        (224, 224, (1, 1)),
        (100, 80, (1, 1)),
        (64, 48, (1, 1)),
        (333, 517, (2, 1)),
        (2000, 200, (1, 9)),
        (3000, 1000, (2, 6)),
        (900, 300, (1, 4)),
    ] {
        assert_eq!(select_tiling(h, w, &cfg), want, "{w}x{h}");
    }
}
