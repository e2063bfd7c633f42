//! Parity of the candle Molmo with the reference implementation on the tiny random fixture
//! (`molmo-tiny/`): intermediate tensors, hidden states, logits and greedy tokens, f32 on the CPU
//! (or on the GPU `GRASPMOLMO_TEST_DEVICE` names, see `scripts/gpu-check.sh`).

use std::collections::HashMap;

use candle_core::{DType, IndexOp, Tensor};
use graspmolmo_model::{generation::argmax, GenerationConfig, ImageInputs, Molmo};
use graspmolmo_tests::{
    assert_close, f32s, fixture, i64s, load_safetensors as load, read_json, test_device,
    tiny_image_prompt, u32s, TinyImagePrompt,
};

const TOL: f32 = 1e-4;

fn load_model() -> Molmo {
    Molmo::from_dir(fixture("molmo-tiny"), DType::F32, &test_device()).expect("tiny model loads")
}

/// Checks logits at the stored positions, and at every position the reference's top-10 values
/// and logsumexp, from our final hidden states.
fn check_logits(model: &Molmo, hidden: &Tensor, refs: &HashMap<String, Tensor>, what: &str) {
    let positions = i64s(&refs["logits_positions"]);
    let expected = &refs["logits_at_positions"];
    for (k, &p) in positions.iter().enumerate() {
        let ours = model
            .logits(&hidden.i((.., p as usize..p as usize + 1)).unwrap())
            .unwrap();
        assert_close(
            &format!("{what} logits at {p}"),
            &f32s(&ours),
            &f32s(&expected.i(k).unwrap()),
            TOL,
        );
    }
    let top_v = refs["logits_top10_values"].to_vec2::<f32>().unwrap();
    let top_i = refs["logits_top10_ids"]
        .to_dtype(DType::I64)
        .unwrap()
        .to_vec2::<i64>()
        .unwrap();
    let lse = f32s(&refs["logits_logsumexp"]);
    let l = hidden.dim(1).unwrap();
    for start in (0..l).step_by(64) {
        let n = 64.min(l - start);
        let logits = model
            .logits(&hidden.narrow(1, start, n).unwrap())
            .unwrap()
            .squeeze(0)
            .unwrap();
        let ours_lse = f32s(&logits.log_sum_exp(1).unwrap());
        assert_close(
            &format!("{what} logsumexp {start}.."),
            &ours_lse,
            &lse[start..start + n],
            TOL,
        );
        let rows = logits.to_vec2::<f32>().unwrap();
        for (r, row) in rows.iter().enumerate() {
            let p = start + r;
            let scale = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (v, &id) in top_v[p].iter().zip(&top_i[p]) {
                let d = (row[id as usize] - v).abs();
                assert!(
                    d <= TOL * scale,
                    "{what}: logit of top-10 id {id} at position {p} differs by {d}"
                );
            }
            assert_eq!(
                argmax(row),
                top_i[p][0] as u32,
                "{what}: argmax at position {p}"
            );
        }
    }
}

#[test]
fn image_prompt_matches_reference() {
    let TinyImagePrompt { ids, image, refs } = tiny_image_prompt();
    let model = load_model();
    let image = image.to_device(model.device()).unwrap();
    assert_eq!(ids, u32s(&refs["input_ids"]));

    // ViT: selected layers of the listed crops (class token dropped) and the class tokens.
    let vit = model
        .vision()
        .vit_features(&image.images)
        .unwrap()
        .squeeze(0)
        .unwrap();
    for (k, &crop) in i64s(&refs["vit_features_crops"]).iter().enumerate() {
        let ours = vit.i(crop as usize).unwrap().narrow(0, 1, 576).unwrap();
        let want = refs["vit_selected_layers_features"].i(k).unwrap();
        assert_close(
            &format!("vit features crop {crop}"),
            &f32s(&ours),
            &f32s(&want),
            TOL,
        );
    }
    assert_close(
        "vit cls",
        &f32s(&vit.i((.., 0)).unwrap()),
        &f32s(&refs["vit_cls"]),
        TOL,
    );

    let pooled = model.pooled_features(&image).unwrap();
    assert_close(
        "pooled features",
        &f32s(&pooled),
        &f32s(&refs["pooled_features"]),
        TOL,
    );
    let feats = model.image_features(&image).unwrap();
    assert_close(
        "image features",
        &f32s(&feats),
        &f32s(&refs["image_features"]),
        TOL,
    );

    // Full forward with hidden states: input of block 0, input of block 1, final after ln_f.
    let encoded = model.encode_image(&image).unwrap();
    let x = model
        .inject(&model.embed(std::slice::from_ref(&ids)).unwrap(), &encoded)
        .unwrap();
    let mut cache = model.new_cache();
    let (hidden, inputs_of_blocks) = model.decode_hidden(x, &mut cache, true).unwrap();
    let want_h = &refs["hidden_states"];
    let n_blocks = inputs_of_blocks.len();
    for (k, h) in inputs_of_blocks
        .iter()
        .enumerate()
        .take(want_h.dim(0).unwrap() - 1)
    {
        assert_close(
            &format!("hidden state {k}"),
            &f32s(h),
            &f32s(&want_h.i(k).unwrap()),
            TOL,
        );
    }
    assert!(n_blocks >= 1);
    let last = want_h.dim(0).unwrap() - 1;
    assert_close(
        "final hidden",
        &f32s(&hidden),
        &f32s(&want_h.i(last).unwrap()),
        TOL,
    );
    check_logits(&model, &hidden, &refs, "image prompt");

    // Greedy with the KV cache, images at prefill only.
    let want: Vec<u32> = u32s(&refs["greedy_new_tokens"]);
    let cfg = GenerationConfig {
        max_new_tokens: want.len(),
        stop_tokens: vec![],
        ..Default::default()
    };
    let gen = model.generate(&ids, Some(&encoded), &cfg).unwrap();
    assert_eq!(gen.tokens, want, "greedy tokens");
    assert_eq!(model.vision_encodings(), 1);
    assert!(
        gen.logits.is_empty(),
        "logits recorded without record_logits"
    );

    // The recorded logits (`generate --logits`): row 0 is the prompt's last position, each row
    // chose its token, with the reference's top-2 margin at every step.
    let cfg = GenerationConfig {
        record_logits: true,
        ..cfg
    };
    let gen = model.generate(&ids, Some(&encoded), &cfg).unwrap();
    assert_eq!(gen.tokens, want, "greedy tokens with recorded logits");
    assert_eq!(gen.logits.len(), want.len());
    let positions = i64s(&refs["logits_positions"]);
    let last = positions
        .iter()
        .position(|&p| p as usize == ids.len() - 1)
        .expect("the fixture stores the logits of the prompt's last position");
    assert_close(
        "recorded logits of the prompt's last position",
        &gen.logits[0],
        &f32s(&refs["logits_at_positions"].i(last).unwrap()),
        TOL,
    );
    let margins = f32s(&refs["greedy_margins"]);
    for (i, row) in gen.logits.iter().enumerate() {
        assert_eq!(argmax(row), want[i], "recorded row {i} chose its token");
        let mut top = row.clone();
        top.sort_by(|a, b| b.total_cmp(a));
        let margin = top[0] - top[1];
        assert!(
            (margin - margins[i]).abs() <= TOL * margins[i].abs().max(1.0),
            "step {i}: top-2 margin {margin} against the reference's {}",
            margins[i]
        );
    }
}

#[test]
fn text_prompt_matches_reference() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let case = &outputs["text_prompt"];
    let refs = load("molmo-tiny/text_prompt_outputs.safetensors");
    let ids: Vec<u32> = case["input_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(ids, u32s(&refs["input_ids"]));
    let model = load_model();
    let mut cache = model.new_cache();
    let x = model.embed(std::slice::from_ref(&ids)).unwrap();
    let (hidden, block_inputs) = model.decode_hidden(x, &mut cache, true).unwrap();
    let want_h = &refs["hidden_states"];
    for (k, h) in block_inputs
        .iter()
        .enumerate()
        .take(want_h.dim(0).unwrap() - 1)
    {
        assert_close(
            &format!("text hidden {k}"),
            &f32s(h),
            &f32s(&want_h.i(k).unwrap()),
            TOL,
        );
    }
    assert_close(
        "text final hidden",
        &f32s(&hidden),
        &f32s(&want_h.i(want_h.dim(0).unwrap() - 1).unwrap()),
        TOL,
    );
    check_logits(&model, &hidden, &refs, "text prompt");

    let want = u32s(&refs["greedy_new_tokens"]);
    let cfg = GenerationConfig {
        max_new_tokens: want.len(),
        stop_tokens: vec![],
        ..Default::default()
    };
    assert_eq!(model.generate(&ids, None, &cfg).unwrap().tokens, want);
}

/// The KV-cache path gives the same next tokens as recomputing the whole sequence each step.
#[test]
fn cached_decoding_equals_full_recompute() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let ids: Vec<u32> = outputs["text_prompt"]["input_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    let model = load_model();
    let cfg = GenerationConfig {
        max_new_tokens: 5,
        stop_tokens: vec![],
        ..Default::default()
    };
    let cached = model.generate(&ids, None, &cfg).unwrap().tokens;
    let mut seq = ids.clone();
    for &tok in &cached {
        let mut cache = model.new_cache();
        let logits = model.forward(&[seq.clone()], None, &mut cache).unwrap();
        let next = argmax(&f32s(&logits));
        assert_eq!(next, tok);
        seq.push(next);
    }
}

/// Two prompts about one image: one vision encoding, same answers as separate runs.
#[test]
fn several_prompts_share_one_encoding() {
    let outputs = read_json("molmo-tiny/outputs.json");
    let inputs = load(
        outputs["image_prompt"]["preprocess_fixture"]
            .as_str()
            .unwrap(),
    );
    let model = load_model();
    let ids = u32s(&inputs["input_ids"]);
    let idx = i64s(&inputs["image_input_idx"]);
    let image = ImageInputs::single(
        inputs["images"].clone(),
        Some(inputs["image_masks"].clone()),
        &idx,
    )
    .unwrap()
    .to_device(model.device())
    .unwrap();
    let encoded = model.encode_image(&image).unwrap();
    let mut other = ids.clone();
    other.truncate(ids.len() - 3);
    other.extend([21388, 25]);
    let cfg = GenerationConfig {
        max_new_tokens: 4,
        stop_tokens: vec![],
        ..Default::default()
    };
    let many = model
        .generate_many(&[ids.clone(), other.clone()], Some(&encoded), &cfg)
        .unwrap();
    assert_eq!(model.vision_encodings(), 1);
    let want = u32s(&load("molmo-tiny/image_prompt_outputs.safetensors")["greedy_new_tokens"]);
    assert_eq!(many[0].tokens, want[..4]);
    assert_eq!(
        many[1].tokens,
        model.generate(&other, Some(&encoded), &cfg).unwrap().tokens
    );
}

/// Prefix reuse: the image prompt answered from a prefix holding BOS and the image block (the
/// suffix run as its own pass) gives the reference's greedy tokens and its last-position logits
/// within the parity tolerance; several prompts share their common start (image block and
/// text) and answer as separate runs do; a prefix that ends inside the image is refused.
#[test]
fn prompts_answered_from_a_shared_prefix_equal_the_reference_and_separate_runs() {
    let TinyImagePrompt { ids, image, refs } = tiny_image_prompt();
    let model = load_model();
    let encoded = model
        .encode_image(&image.to_device(model.device()).unwrap())
        .unwrap();
    let last_image = encoded.positions[0].iter().max().copied().unwrap() as usize + 1;
    let want = u32s(&refs["greedy_new_tokens"]);
    let cfg = GenerationConfig {
        max_new_tokens: want.len(),
        stop_tokens: vec![],
        record_logits: true,
        ..Default::default()
    };
    let no = || false;

    // The image block alone, then the user turn.
    let prefix = model
        .prefix(&ids[..last_image + 1], Some(&encoded))
        .unwrap();
    assert_eq!(prefix.tokens(), &ids[..last_image + 1]);
    assert!(prefix.bytes() > 0);
    let after = model
        .generate_after(&prefix, &ids[last_image + 1..], &cfg, &no)
        .unwrap();
    assert_eq!(after.tokens, want);
    let positions = i64s(&refs["logits_positions"]);
    let k = positions
        .iter()
        .position(|&p| p as usize == ids.len() - 1)
        .expect("the reference keeps the last position's logits");
    assert_close(
        "first-token logits after a prefix",
        &after.logits[0],
        &f32s(&refs["logits_at_positions"].i(k).unwrap()),
        TOL,
    );
    // And every step's logits agree with the one-pass run's.
    let plain = model.generate(&ids, Some(&encoded), &cfg).unwrap();
    assert_eq!(plain.tokens, after.tokens);
    for (i, (a, b)) in after.logits.iter().zip(&plain.logits).enumerate() {
        assert_close(&format!("step {i} logits"), a, b, TOL);
    }

    // The whole prompt as the prefix: an empty suffix answers from its last position.
    let whole = model.prefix(&ids, Some(&encoded)).unwrap();
    let from_whole = model.generate_after(&whole, &[], &cfg, &no).unwrap();
    assert_eq!(from_whole.tokens, want);

    // Two or three prompts: one prefix (image block and the shared text), each as alone.
    let mut other = ids.clone();
    other.truncate(ids.len() - 3);
    other.extend([21388, 25]);
    let prompts = vec![ids.clone(), other.clone(), ids.clone()];
    let many = model.generate_many(&prompts, Some(&encoded), &cfg).unwrap();
    assert_eq!(many[0].tokens, want);
    assert_eq!(many[2].tokens, want);
    let alone = model.generate(&other, Some(&encoded), &cfg).unwrap();
    assert_eq!(many[1].tokens, alone.tokens);
    for (i, (a, b)) in many[1].logits.iter().zip(&alone.logits).enumerate() {
        assert_close(&format!("other prompt step {i}"), a, b, TOL);
    }
    // Suffixes of one prefix share their common start the same way.
    let suffixes: Vec<Vec<u32>> = prompts
        .iter()
        .map(|p| p[last_image + 1..].to_vec())
        .collect();
    let after_many = model
        .generate_many_after(&prefix, &suffixes, &cfg, &no)
        .unwrap();
    for (a, b) in after_many.iter().zip(&many) {
        assert_eq!(a.tokens, b.tokens);
    }

    // A prefix cut inside the image block cannot hold the image.
    let err = model
        .prefix(&ids[..last_image - 1], Some(&encoded))
        .unwrap_err()
        .to_string();
    assert!(err.contains("image"), "{err}");
    let err = model
        .extend(&prefix, &ids[last_image + 1..], Some(&encoded))
        .unwrap_err()
        .to_string();
    assert!(err.contains("prefix"), "{err}");
}

/// Speculative decoding with n-gram drafts gives the reference's greedy tokens whether the
/// drafts are right (a corpus holding the answer), wrong (a corpus of other tokens) or come from
/// the prompt alone, with every step's logits as plain decoding's; right drafts take fewer
/// passes. A draft cut back by the cache (a rejected token) leaves no trace in later steps.
#[test]
fn speculative_decoding_gives_the_greedy_tokens_in_fewer_passes() {
    use graspmolmo_model::NgramDraft;
    use std::sync::Arc;
    let TinyImagePrompt { ids, image, refs } = tiny_image_prompt();
    let model = load_model();
    let encoded = model
        .encode_image(&image.to_device(model.device()).unwrap())
        .unwrap();
    let want = u32s(&refs["greedy_new_tokens"]);
    let n = want.len();
    assert!(n >= 4, "{want:?}");
    let plain_cfg = GenerationConfig {
        max_new_tokens: n,
        stop_tokens: vec![],
        record_logits: true,
        ..Default::default()
    };
    let plain = model.generate(&ids, Some(&encoded), &plain_cfg).unwrap();
    assert_eq!(plain.tokens, want);
    assert_eq!(plain.draft, None);
    // Right for a while, then wrong: the answer's first half, then other tokens.
    let mut half_right = want[..n / 2].to_vec();
    half_right.extend(want[n / 2..].iter().map(|t| t + 1));
    let wrong: Vec<u32> = want.iter().map(|t| t + 7).collect();
    for (what, corpus) in [
        ("the answer", vec![want.clone()]),
        ("half the answer", vec![half_right]),
        ("other tokens", vec![wrong]),
        ("the prompt only", vec![]),
    ] {
        let cfg = GenerationConfig {
            draft: Some(NgramDraft {
                corpus: Arc::new(corpus),
                ..Default::default()
            }),
            ..plain_cfg.clone()
        };
        let spec = model.generate(&ids, Some(&encoded), &cfg).unwrap();
        assert_eq!(spec.tokens, want, "{what}");
        for (i, (a, b)) in spec.logits.iter().zip(&plain.logits).enumerate() {
            assert_close(&format!("{what}: step {i} logits"), a, b, TOL);
        }
        let stats = spec.draft.expect("draft statistics");
        assert!(stats.accepted <= stats.drafted, "{what}: {stats:?}");
        assert!(stats.passes + stats.accepted >= n - 1, "{what}: {stats:?}");
        if what == "the answer" {
            // Every draft right: each pass gives its 8 drafted tokens and the model's next.
            assert_eq!(stats.accepted, stats.drafted, "{what}: {stats:?}");
            assert_eq!(stats.passes, (n - 1).div_ceil(9), "{what}: {stats:?}");
        }
        // And from a prefix, the same.
        let prefix = model.prefix(&ids[..ids.len() - 2], Some(&encoded)).unwrap();
        let after = model
            .generate_after(&prefix, &ids[ids.len() - 2..], &cfg, &|| false)
            .unwrap();
        assert_eq!(after.tokens, want, "{what}, after a prefix");
    }
}
