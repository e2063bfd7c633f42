//! bf16 and f16 on CPU: the tiny model loads, runs and stays close to its f32 logits.

use candle_core::{DType, Device};
use graspmolmo_model::{GenerationConfig, Molmo};
use graspmolmo_tests::{fixture, read_json};

#[test]
fn half_precision_runs_close_to_f32() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let ids: Vec<u32> = outputs["text_prompt"]["input_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    let reference = Molmo::from_dir(fixture("molmo-tiny"), DType::F32, &Device::Cpu).unwrap();
    let mut cache = reference.new_cache();
    let want: Vec<f32> = reference
        .forward(std::slice::from_ref(&ids), None, &mut cache)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    for dtype in [DType::BF16, DType::F16] {
        let model = Molmo::from_dir(fixture("molmo-tiny"), dtype, &Device::Cpu).unwrap();
        let mut cache = model.new_cache();
        let got: Vec<f32> = model
            .forward(std::slice::from_ref(&ids), None, &mut cache)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            got.iter().all(|v| v.is_finite()),
            "{dtype:?} logits not finite"
        );
        let diff = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            diff <= 0.1 * scale,
            "{dtype:?}: max |diff| {diff} vs logit scale {scale}"
        );
        let cfg = GenerationConfig {
            max_new_tokens: 3,
            stop_tokens: vec![],
            ..Default::default()
        };
        assert_eq!(model.generate(&ids, None, &cfg).unwrap().tokens.len(), 3);
    }
}

#[test]
fn half_precision_image_path_runs() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let inputs = candle_core::safetensors::load(
        fixture(
            outputs["image_prompt"]["preprocess_fixture"]
                .as_str()
                .unwrap(),
        ),
        &Device::Cpu,
    )
    .unwrap();
    let idx: Vec<i64> = inputs["image_input_idx"]
        .to_dtype(DType::I64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let ids: Vec<u32> = inputs["input_ids"]
        .to_dtype(DType::I64)
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|v| v as u32)
        .collect();
    let model = Molmo::from_dir(fixture("molmo-tiny"), DType::BF16, &Device::Cpu).unwrap();
    let image = graspmolmo_model::ImageInputs::single(
        inputs["images"].clone(),
        Some(inputs["image_masks"].clone()),
        &idx,
    )
    .unwrap();
    let encoded = model.encode_image(&image).unwrap();
    let mut cache = model.new_cache();
    let logits = model.forward(&[ids], Some(&encoded), &mut cache).unwrap();
    assert!(logits
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
}
