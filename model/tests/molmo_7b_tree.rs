//! The module tree for the real Molmo-7B-D config asks for exactly the checkpoint's tensors, with
//! the shapes of the specification's weight table, without allocating any weight.

use std::collections::{BTreeMap, BTreeSet};

use graspmolmo_model::{loading::expected_tensors, Config};
use graspmolmo_tests::{fixture, read_json};

/// The shape of a 7B-D tensor by the table of docs/design/molmo-model.md §7 (block index stripped).
fn spec_shape(name: &str) -> Option<Vec<usize>> {
    let generic: String = name
        .split('.')
        .map(|p| {
            if p.chars().all(|c| c.is_ascii_digit()) {
                "N"
            } else {
                p
            }
        })
        .collect::<Vec<_>>()
        .join(".");
    let s = match generic.as_str() {
        "model.vision_backbone.image_vit.patch_embedding.weight" => vec![1024, 588],
        "model.vision_backbone.image_vit.class_embedding" => vec![1024],
        "model.vision_backbone.image_vit.positional_embedding" => vec![577, 1024],
        "model.vision_backbone.image_vit.pre_ln.weight"
        | "model.vision_backbone.image_vit.pre_ln.bias" => vec![1024],
        "model.vision_backbone.pad_embed" => vec![2, 2048],
        "model.vision_backbone.image_pooling_2d.wq.weight"
        | "model.vision_backbone.image_pooling_2d.wk.weight"
        | "model.vision_backbone.image_pooling_2d.wv.weight" => vec![1024, 2048],
        "model.vision_backbone.image_pooling_2d.wo.weight" => vec![1024, 1024],
        "model.vision_backbone.image_pooling_2d.wq.bias"
        | "model.vision_backbone.image_pooling_2d.wk.bias"
        | "model.vision_backbone.image_pooling_2d.wv.bias"
        | "model.vision_backbone.image_pooling_2d.wo.bias" => vec![1024],
        "model.vision_backbone.image_projector.w1.weight"
        | "model.vision_backbone.image_projector.w3.weight" => {
            vec![18944, 1024]
        }
        "model.vision_backbone.image_projector.w2.weight" => vec![3584, 18944],
        "model.transformer.wte.embedding" => vec![152064, 3584],
        "model.transformer.wte.new_embedding" => vec![128, 3584],
        "model.transformer.blocks.N.attn_norm.weight"
        | "model.transformer.blocks.N.ff_norm.weight"
        | "model.transformer.ln_f.weight" => vec![3584],
        "model.transformer.blocks.N.att_proj.weight" => vec![4608, 3584],
        "model.transformer.blocks.N.att_proj.bias" => vec![4608],
        "model.transformer.blocks.N.attn_out.weight" => vec![3584, 3584],
        "model.transformer.blocks.N.ff_proj.weight" => vec![37888, 3584],
        "model.transformer.blocks.N.ff_out.weight" => vec![3584, 18944],
        "model.transformer.ff_out.weight" => vec![152064, 3584],
        g if g.starts_with("model.vision_backbone.image_vit.transformer.resblocks.N.") => {
            let rest = &g["model.vision_backbone.image_vit.transformer.resblocks.N.".len()..];
            match rest {
                "attention_norm.weight"
                | "attention_norm.bias"
                | "ffn_norm.weight"
                | "ffn_norm.bias" => vec![1024],
                "attention.wq.weight"
                | "attention.wk.weight"
                | "attention.wv.weight"
                | "attention.wo.weight" => {
                    vec![1024, 1024]
                }
                "attention.wq.bias" | "attention.wk.bias" | "attention.wv.bias"
                | "attention.wo.bias" => vec![1024],
                "feed_forward.w1.weight" => vec![4096, 1024],
                "feed_forward.w1.bias" => vec![4096],
                "feed_forward.w2.weight" => vec![1024, 4096],
                "feed_forward.w2.bias" => vec![1024],
                _ => return None,
            }
        }
        _ => return None,
    };
    Some(s)
}

#[test]
fn seven_b_tree_asks_for_the_checkpoint_tensors() {
    let cfg = Config::from_file(fixture("molmo-7b-d/config.json")).expect("7B config parses");
    assert_eq!(cfg.vision.image_num_layers, 23);
    let specs = expected_tensors(&cfg).expect("tree builds without weights");

    let listed = read_json("molmo-7b-d/weight_names.json");
    let want: BTreeSet<String> = listed["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let asked: BTreeMap<String, Vec<usize>> = specs
        .iter()
        .map(|s| (s.name.clone(), s.shape.clone()))
        .collect();
    assert_eq!(asked.len(), specs.len(), "a tensor was requested twice");
    let asked_names: BTreeSet<String> = asked.keys().cloned().collect();
    let missing: Vec<_> = want.difference(&asked_names).collect();
    let extra: Vec<_> = asked_names.difference(&want).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "not asked for: {missing:?}; not in the checkpoint: {extra:?}"
    );
    assert_eq!(asked.len(), want.len());

    for (name, shape) in &asked {
        let spec = spec_shape(name).unwrap_or_else(|| panic!("{name} is not in the spec's table"));
        assert_eq!(shape, &spec, "{name}");
    }
    let total: usize = specs.iter().map(|s| s.numel()).sum();
    assert_eq!(total as u64, listed["total_parameters"].as_u64().unwrap());
}
