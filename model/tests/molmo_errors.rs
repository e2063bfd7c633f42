//! Bad checkpoints, configs and inputs give typed errors that name what is wrong, never a panic.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use graspmolmo_model::{ImageInputs, ModelError, Molmo};
use graspmolmo_tests::fixture;
use graspmolmo_weights::{Mismatch, WeightsError};

/// A copy of the tiny model directory whose files a test may damage.
fn tiny_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixture("molmo-tiny").join(f), dir.path().join(f)).unwrap();
    }
    dir
}

fn load(dir: &Path) -> Result<Molmo, ModelError> {
    Molmo::from_dir(dir, DType::F32, &Device::Cpu)
}

fn tensors(dir: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
}

fn save(dir: &Path, t: &HashMap<String, Tensor>) {
    candle_core::safetensors::save(t, dir.join("model.safetensors")).unwrap();
}

#[test]
fn truncated_checkpoint_names_the_file() {
    let dir = tiny_copy();
    let path = dir.path().join("model.safetensors");
    let len = std::fs::metadata(&path).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(len - 1000).unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Weights(WeightsError::Corrupt { path: p, .. }) if p == &path),
        "{err}"
    );
    assert!(err.to_string().contains("model.safetensors"), "{err}");
}

#[test]
fn corrupt_header_names_the_file() {
    let dir = tiny_copy();
    let path = dir.path().join("model.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    for b in bytes.iter_mut().skip(8).take(64) {
        *b = b'#';
    }
    std::fs::write(&path, &bytes).unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        matches!(err, ModelError::Weights(WeightsError::Corrupt { .. })),
        "{err}"
    );
    // An empty file too.
    std::fs::write(&path, b"").unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        matches!(err, ModelError::Weights(WeightsError::Corrupt { .. })),
        "{err}"
    );
}

#[test]
fn missing_unexpected_and_misshapen_tensors_are_listed_together() {
    let dir = tiny_copy();
    let cfg = graspmolmo_model::Config::from_file(dir.path().join("config.json")).unwrap();
    let mut t = tensors(dir.path());
    // The last block's norm weight goes missing; its shape is the fixture's (hidden size).
    let gone = format!(
        "model.transformer.blocks.{}.ff_norm.weight",
        cfg.num_hidden_layers - 1
    );
    let gone_shape = t.remove(&gone).unwrap().dims().to_vec();
    assert_eq!(gone_shape, vec![cfg.hidden_size]);
    // The pad embeddings get one row too many.
    let bent = "model.vision_backbone.pad_embed";
    let expected = t[bent].dims().to_vec();
    let mut found = expected.clone();
    found[0] += 1;
    t.insert(
        bent.into(),
        Tensor::zeros(found.as_slice(), DType::BF16, &Device::Cpu).unwrap(),
    );
    t.insert(
        "model.extra.weight".into(),
        Tensor::zeros(4, DType::BF16, &Device::Cpu).unwrap(),
    );
    save(dir.path(), &t);
    let err = load(dir.path()).unwrap_err();
    let ModelError::Weights(WeightsError::Mismatch(problems)) = &err else {
        panic!("{err}")
    };
    assert_eq!(problems.len(), 3, "{err}");
    assert!(problems.contains(&Mismatch::Missing {
        name: gone.clone(),
        shape: gone_shape
    }));
    assert!(problems.contains(&Mismatch::WrongShape {
        name: bent.into(),
        expected,
        found
    }));
    assert!(problems.contains(&Mismatch::Unexpected {
        name: "model.extra.weight".into(),
        shape: vec![4]
    }));
    let msg = err.to_string();
    assert!(
        msg.contains(&gone) && msg.contains(bent) && msg.contains("model.extra.weight"),
        "{msg}"
    );
}

#[test]
fn no_checkpoint_and_bad_index_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture("molmo-tiny/config.json"),
        dir.path().join("config.json"),
    )
    .unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        matches!(err, ModelError::Weights(WeightsError::NoCheckpoint { .. })),
        "{err}"
    );

    // An index naming a shard that is absent.
    std::fs::write(
        dir.path().join("model.safetensors.index.json"),
        r#"{"metadata": {}, "weight_map": {"model.transformer.ln_f.weight": "model-00001-of-00002.safetensors"}}"#,
    )
    .unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        err.to_string().contains("model-00001-of-00002.safetensors"),
        "{err}"
    );
}

#[test]
fn sharded_checkpoint_loads_like_the_single_file() {
    let dir = tiny_copy();
    let t = tensors(dir.path());
    std::fs::remove_file(dir.path().join("model.safetensors")).unwrap();
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut weight_map = serde_json::Map::new();
    let mut total = 0usize;
    for (name, tensor) in t {
        total += tensor.elem_count() * 2;
        let shard = if name.contains("vision_backbone") {
            "model-00001-of-00002.safetensors"
        } else {
            "model-00002-of-00002.safetensors"
        };
        weight_map.insert(name.clone(), shard.into());
        if shard.starts_with("model-00001") {
            a.insert(name, tensor)
        } else {
            b.insert(name, tensor)
        };
    }
    candle_core::safetensors::save(&a, dir.path().join("model-00001-of-00002.safetensors"))
        .unwrap();
    candle_core::safetensors::save(&b, dir.path().join("model-00002-of-00002.safetensors"))
        .unwrap();
    let index = serde_json::json!({"metadata": {"total_size": total}, "weight_map": weight_map});
    std::fs::write(
        dir.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    let sharded = load(dir.path()).unwrap();
    let single = load(&fixture("molmo-tiny")).unwrap();
    let ids = vec![vec![151643u32, 2657, 25]];
    let (mut c1, mut c2) = (sharded.new_cache(), single.new_cache());
    let l1: Vec<f32> = sharded
        .forward(&ids, None, &mut c1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let l2: Vec<f32> = single
        .forward(&ids, None, &mut c2)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(l1, l2);

    // A wrong total_size is caught before loading.
    let index =
        serde_json::json!({"metadata": {"total_size": total + 2}, "weight_map": weight_map});
    std::fs::write(
        dir.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(
        matches!(err, ModelError::Weights(WeightsError::BadIndex { .. })),
        "{err}"
    );
}

#[test]
fn config_without_a_required_field_names_it() {
    let dir = tiny_copy();
    let path = dir.path().join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg.as_object_mut().unwrap().remove("hidden_size");
    std::fs::write(&path, cfg.to_string()).unwrap();
    let err = load(dir.path()).unwrap_err();
    assert!(matches!(err, ModelError::Config { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("hidden_size") && msg.contains("config.json"),
        "{msg}"
    );

    std::fs::write(&path, "{ not json").unwrap();
    assert!(matches!(
        load(dir.path()).unwrap_err(),
        ModelError::Config { .. }
    ));
}

#[test]
fn absurd_sizes_in_a_config_are_refused_before_anything_is_built() {
    // Found by the `model_config` fuzz target (docs/fuzzing.md): 3e13 decoder layers made the
    // list of expected tensors grow until the memory ran out.
    let found = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/regressions/model_config/oom-b4804ba966d0b1");
    let text = std::fs::read_to_string(&found).unwrap();
    let err = graspmolmo_model::molmo::Config::from_json(&text).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("num_hidden_layers") && msg.contains("29999999999998"),
        "{msg}"
    );
    // Each bounded size, one at a time, on the tiny model's config.
    let tiny: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("molmo-tiny").join("config.json")).unwrap(),
    )
    .unwrap();
    for (field, value) in [
        ("hidden_size", 1u64 << 40),
        ("vocab_size", 1 << 30),
        ("max_position_embeddings", 1 << 40),
        ("intermediate_size", 1 << 30),
    ] {
        let mut cfg = tiny.clone();
        cfg[field] = value.into();
        let msg = graspmolmo_model::molmo::Config::from_json(&cfg.to_string())
            .unwrap_err()
            .to_string();
        assert!(msg.contains(field), "{field}: {msg}");
    }
    let mut cfg = tiny.clone();
    cfg["vision_backbone_override"]["image_default_input_size"] = serde_json::json!([336, 224]);
    let msg = graspmolmo_model::molmo::Config::from_json(&cfg.to_string())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("336x224") && msg.contains("square"), "{msg}");
}

#[test]
fn vision_overrides_set_the_crop_size_and_reject_unknown_fields() {
    let fixture_cfg =
        graspmolmo_model::Config::from_file(fixture("molmo-tiny/config.json")).unwrap();
    let patch = fixture_cfg.vision.image_patch_size;
    let px = 8 * patch;
    let mut cfg = graspmolmo_tests::tiny_config_with_crop(px);
    let c = graspmolmo_model::Config::from_json(&cfg.to_string()).unwrap();
    assert_eq!(c.vision.image_default_input_size, [px, px]);
    // 8x8 patches pooled in windows of the fixture's pooling size.
    let (ph, pw) = (c.vision.image_pooling_h, c.vision.image_pooling_w);
    assert_eq!(c.vision.pooled_per_crop(), (8 / ph) * (8 / pw));
    assert_eq!(
        c.vision.image_emb_dim, fixture_cfg.vision.image_emb_dim,
        "the other overrides still apply"
    );

    // Positions that do not match the crop's patches, and a misspelt field, are errors.
    cfg["vision_backbone_override"]["image_num_pos"] = serde_json::json!(8 * 8 + 2);
    let e = graspmolmo_model::Config::from_json(&cfg.to_string()).unwrap_err();
    assert!(e.to_string().contains("image_num_pos"), "{e}");
    cfg["vision_backbone_override"]["image_num_pos"] = serde_json::json!(8 * 8 + 1);
    cfg["vision_backbone_override"]["image_input_size"] = serde_json::json!([px, px]);
    let e = graspmolmo_model::Config::from_json(&cfg.to_string()).unwrap_err();
    assert!(e.to_string().contains("image_input_size"), "{e}");
}

#[test]
fn bad_image_inputs_are_typed_errors() {
    let model = load(&fixture("molmo-tiny")).unwrap();
    let dev = Device::Cpu;
    // Crop sizes from the fixture's vision config (576 patches of 588 values and 144 pooled
    // cells for the 336-pixel crops of Molmo-7B-D).
    let v = &model.config().vision;
    let (patches, patch_dim, pooled) = (v.patches_per_crop(), v.patch_dim(), v.pooled_per_crop());
    let ids: Vec<u32> = vec![151643, 152064, 152066, 152065, 2657];

    // Images of the wrong shape.
    let images = Tensor::zeros((1, patches, patch_dim - 1), DType::F32, &dev).unwrap();
    let inputs = ImageInputs::single(images, None, &vec![-100; pooled]).unwrap();
    let err = model.encode_image(&inputs).unwrap_err();
    assert!(
        matches!(err, ModelError::Shape { what: "images", .. }),
        "{err}"
    );

    // Masks that do not match the images.
    let images = Tensor::zeros((1, patches, patch_dim), DType::F32, &dev).unwrap();
    let masks = Tensor::ones((2, patches), DType::F32, &dev).unwrap();
    let inputs = ImageInputs::single(images.clone(), Some(masks), &vec![-100; pooled]).unwrap();
    let err = model.encode_image(&inputs).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::Shape {
                what: "image_masks",
                ..
            }
        ),
        "{err}"
    );

    // An index list of the wrong length.
    let inputs = ImageInputs::single(images.clone(), None, &[2; 10]).unwrap();
    assert!(matches!(
        model.encode_image(&inputs).unwrap_err(),
        ModelError::Shape {
            what: "image_input_idx",
            ..
        }
    ));

    // An image_input_idx entry past the sequence.
    let mut idx = vec![-100i64; pooled];
    idx[0] = 2;
    idx[1] = 5000;
    let inputs = ImageInputs::single(images.clone(), None, &idx).unwrap();
    let encoded = model.encode_image(&inputs).unwrap();
    let mut cache = model.new_cache();
    let err = model
        .forward(std::slice::from_ref(&ids), Some(&encoded), &mut cache)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::ImageIndexOutOfRange {
                value: 5000,
                seq_len: 5,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("5000"));

    // The same position twice.
    idx[1] = 2;
    let inputs = ImageInputs::single(images, None, &idx).unwrap();
    assert!(matches!(
        model.encode_image(&inputs).unwrap_err(),
        ModelError::ImageIndexDuplicate { value: 2 }
    ));

    // Token ids outside the table (its size from the config), and an empty prompt.
    let past = model.config().total_vocab() as u32;
    let mut cache = model.new_cache();
    let err = model
        .forward(&[vec![151643, past]], None, &mut cache)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::TokenOutOfRange { id, position: 1, .. } if id == past
        ),
        "{err}"
    );
    assert!(matches!(
        model.forward(&[vec![]], None, &mut cache).unwrap_err(),
        ModelError::EmptyPrompt
    ));
}
