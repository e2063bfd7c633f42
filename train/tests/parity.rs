//! One optimizer step of `molmo-tiny/` against the original Molmo training code
//! (`molmo-train/`): our tokenization and collation of the two examples equal the stored batch;
//! the loss, every gradient, the per-component norms and the parameters after AdamW match within
//! the fixture README's tolerances; the group of every weight equals the fixture's. The step runs
//! on the CPU, or on the GPU `GRASPMOLMO_TEST_DEVICE` names (`scripts/gpu-check.sh`).

use candle_core::Device;
use graspmolmo_data::Processor;
use graspmolmo_tests::{f32s, fixture, i64s, load_safetensors as load, read_json, test_device};
use graspmolmo_train::batch::{collate, tokenize_with, TrainExample};
use graspmolmo_train::data::{Example, ImageSource, Message};
use graspmolmo_train::optim::{group_name, Component, GroupConfig, Optimizer, Schedule};
use graspmolmo_train::trainer::{batch_gradients, FreezeSpec, TrainModel};

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

/// The batch rows as unpadded examples on `device`, from the stored tensors and the preprocess
/// fixtures.
fn fixture_examples(meta: &serde_json::Value, device: &Device) -> Vec<TrainExample> {
    let b = load("molmo-train/batch.safetensors");
    let ids = i64s(&b["input_ids"]);
    let labels = i64s(&b["labels"]);
    let masks = f32s(&b["loss_masks"]);
    let idx = i64s(&b["image_input_idx"]);
    let (bs, l) = b["input_ids"].dims2().unwrap();
    let t = b["image_input_idx"].dims()[1];
    let pooled = b["image_input_idx"].dims()[2];
    let examples = meta["examples"].as_array().unwrap();
    assert_eq!(examples.len(), bs);
    (0..bs)
        .map(|i| {
            let e = &examples[i];
            let pre = load(e["preprocess_fixture"].as_str().unwrap());
            let n_crops = e["n_crops"].as_u64().unwrap() as usize;
            let n = e["seq_len"].as_u64().unwrap() as usize;
            let row = |v: &[i64]| v[i * l..i * l + n].to_vec();
            TrainExample {
                source: i,
                input_ids: row(&ids).into_iter().map(|v| v as u32).collect(),
                labels: row(&labels).into_iter().map(|v| v as u32).collect(),
                loss_mask: masks[i * l..i * l + n].to_vec(),
                images: pre["images"].to_device(device).unwrap(),
                image_masks: pre["image_masks"].to_device(device).unwrap(),
                image_input_idx: idx[i * t * pooled..i * t * pooled + n_crops * pooled].to_vec(),
                n_crops,
            }
        })
        .collect()
}

#[test]
fn our_tokenization_and_collation_equal_the_stored_batch() {
    let meta = read_json("molmo-train/batch.json");
    let processor = Processor::from_dir(fixture("molmo-tiny")).unwrap();
    let mut ours = Vec::new();
    for (i, e) in meta["examples"].as_array().unwrap().iter().enumerate() {
        let ex = Example {
            image: ImageSource::File(fixture(e["image_png"].as_str().unwrap())),
            messages: vec![Message {
                prompt: e["olmo_example"]["prompt"].as_str().unwrap().into(),
                target: e["olmo_example"]["text"].as_str().unwrap().into(),
            }],
            style: Some(e["olmo_example"]["style"].as_str().unwrap().into()),
        };
        let prefixed = e["style_prefix_applied"].as_bool().unwrap();
        let t = tokenize_with(&processor, &ex, i, prefixed, &Device::Cpu).unwrap();
        assert_eq!(
            t.n_loss_tokens(),
            e["n_loss_tokens"].as_u64().unwrap() as usize
        );
        ours.push(t);
    }
    let batch = collate(&ours, &Device::Cpu).unwrap();
    let b = load("molmo-train/batch.safetensors");
    for (name, t) in [
        ("input_ids", &batch.input_ids),
        ("labels", &batch.labels),
        ("position_ids", &batch.position_ids),
        ("image_input_idx", &batch.image_input_idx),
    ] {
        assert_eq!(t.dims(), b[name].dims(), "{name} shape");
        assert_eq!(i64s(t), i64s(&b[name]), "{name}");
    }
    for name in ["loss_masks", "image_masks"] {
        let t = if name == "loss_masks" {
            &batch.loss_masks
        } else {
            &batch.image_masks
        };
        assert_eq!(t.dims(), b[name].dims(), "{name} shape");
        assert_eq!(f32s(t), f32s(&b[name]), "{name}");
    }
    // Images: row i = the preprocess fixture's crops, then -1 crops.
    let ex = fixture_examples(&meta, &Device::Cpu);
    for (i, e) in ex.iter().enumerate() {
        let ours = f32s(
            &batch
                .images
                .get(i)
                .unwrap()
                .narrow(0, 0, e.n_crops)
                .unwrap(),
        );
        assert!(
            max_diff(&ours, &f32s(&e.images)) <= 1e-5,
            "images of example {i}"
        );
        if e.n_crops < batch.images.dims()[1] {
            let pad = f32s(
                &batch
                    .images
                    .get(i)
                    .unwrap()
                    .narrow(0, e.n_crops, 1)
                    .unwrap(),
            );
            assert!(pad.iter().all(|&v| v == -1.0));
        }
    }
}

/// Whether this fixture set holds the reference's training step on its `molmo-tiny` weights
/// (`molmo-train/grads.safetensors` and `adamw_step.safetensors`). The public set does; a set
/// with other random weights cannot without the reference's autograd, and leaves them out
/// (`scripts/make_fixture_variant.py`), so the two tests that compare with them skip there. The
/// built-in set must have them.
fn has_reference_step() -> bool {
    let grads = fixture("molmo-train/grads.safetensors");
    if grads.exists() {
        return true;
    }
    assert!(
        !graspmolmo_tests::builtin_fixtures(),
        "{}: missing from the built-in fixture set",
        grads.display()
    );
    eprintln!(
        "SKIPPED: {} is not in this fixture set (the reference's training step on its weights)",
        grads.display()
    );
    false
}

#[test]
fn loss_gradients_norms_and_the_adamw_step_match_the_reference() {
    if !has_reference_step() {
        return;
    }
    let meta = read_json("molmo-train/batch.json");
    let loss_ref = read_json("molmo-train/loss.json");
    let adamw = read_json("molmo-train/adamw.json");
    let device = test_device();
    let examples = fixture_examples(&meta, &device);
    let model = TrainModel::from_dir(&fixture("molmo-tiny"), &FreezeSpec::none(), &device).unwrap();
    let z_scale = loss_ref["z_loss_scale"].as_f64().unwrap();
    let (grads, report) = batch_gradients(&model, &examples, z_scale).unwrap();

    let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
    for (key, ours) in [
        ("ce_loss", report.ce_loss),
        ("z_loss", report.z_loss),
        ("total_loss", report.total_loss),
    ] {
        let want: f64 = loss_ref[key]
            .as_str()
            .map(|s| s.parse().unwrap())
            .unwrap_or_else(|| loss_ref[key].as_f64().unwrap());
        assert!(rel(ours as f64, want) <= 1e-5, "{key}: {ours} vs {want}");
    }
    assert_eq!(
        report.n_loss_tokens as u64,
        loss_ref["n_loss_tokens"].as_u64().unwrap()
    );

    // Every gradient.
    let g_ref = load("molmo-train/grads.safetensors");
    let zero_keys: Vec<String> = adamw["zero_in_exact_arithmetic"]["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let mut checked = 0;
    for (name, var) in &model.trained {
        let ours = grads.get(var.as_tensor()).map(f32s);
        if name == "model.transformer.wte.embedding" {
            let rows = i64s(&g_ref[&format!("{name}.grad_rows")]);
            let vals = f32s(&g_ref[&format!("{name}.grad_values")]);
            let ours = ours.expect("embedding gradient");
            let h = vals.len() / rows.len();
            let scale = max_abs(&vals);
            let mut dense = vec![0f32; ours.len()];
            for (k, &r) in rows.iter().enumerate() {
                dense[r as usize * h..(r as usize + 1) * h]
                    .copy_from_slice(&vals[k * h..(k + 1) * h]);
            }
            assert!(max_diff(&ours, &dense) <= 1e-4 * scale, "{name}");
            checked += 1;
            continue;
        }
        let want = f32s(
            g_ref
                .get(name)
                .unwrap_or_else(|| panic!("no reference gradient for {name}")),
        );
        let ours = ours.unwrap_or_else(|| vec![0.0; want.len()]);
        if zero_keys.contains(name) {
            assert!(
                max_abs(&ours) <= 1e-7,
                "{name}: expected a zero gradient, max {}",
                max_abs(&ours)
            );
        } else {
            let scale = max_abs(&want);
            let d = max_diff(&ours, &want);
            assert!(
                d <= 1e-4 * scale.max(f32::MIN_POSITIVE),
                "{name}: max |diff| {d:e}, max-abs {scale:e}"
            );
        }
        checked += 1;
    }
    assert_eq!(
        checked,
        g_ref.len() - 1,
        "every reference gradient compared"
    );

    // Group assignment per weight name.
    let freeze = FreezeSpec::default();
    for (name, a) in adamw["assignment"].as_object().unwrap() {
        match a["group"].as_str() {
            None => assert!(freeze.is_frozen(name), "{name} should be frozen"),
            Some(g) => {
                assert!(!freeze.is_frozen(name), "{name} should be trained");
                assert_eq!(group_name(name), g, "{name}");
            }
        }
    }

    // Clipping and one AdamW step with the fixture's peak lrs, embedding frozen.
    let peak = &adamw["peak_lr"];
    let lr = |c: &str| peak[c].as_f64().unwrap();
    let betas = adamw["betas"].as_array().unwrap();
    let group = |l: f64| GroupConfig {
        lr: l,
        betas: (betas[0].as_f64().unwrap(), betas[1].as_f64().unwrap()),
        eps: adamw["eps"].as_f64().unwrap(),
        weight_decay: adamw["weight_decay"].as_f64().unwrap(),
        max_grad_norm: adamw["max_grad_norm"].as_f64().unwrap(),
    };
    let groups = [
        (Component::Vit, group(lr("vit"))),
        (Component::Connector, group(lr("connector"))),
        (Component::Llm, group(lr("llm"))),
    ]
    .into_iter()
    .collect();
    let schedule = Schedule {
        warmup_steps: adamw["warmup_steps"].as_u64().unwrap(),
        warmup_min_lr: adamw["warmup_min_lr"].as_f64().unwrap(),
        alpha_f: adamw["alpha_f"].as_f64().unwrap(),
        max_steps: adamw["max_duration"].as_u64().unwrap(),
    };
    let params: Vec<_> = model
        .trained
        .iter()
        .filter(|(n, _)| !freeze.is_frozen(n))
        .cloned()
        .collect();
    let mut opt = Optimizer::new(params, groups, schedule).unwrap();
    let (clipped, clip) = opt.clip(grads).unwrap();
    for c in Component::ALL {
        let want = adamw["clipping"]["pre_clip_norm"][c.name()]
            .as_f64()
            .unwrap();
        let ours = clip.pre_clip_norm[&c] as f64;
        assert!(
            rel(ours, want) <= 1e-4,
            "{} norm {ours} vs {want}",
            c.name()
        );
    }
    for (c, want) in adamw["effective_lr_by_component"].as_object().unwrap() {
        let comp = Component::ALL.into_iter().find(|k| k.name() == c).unwrap();
        assert!(rel(opt.next_lrs()[&comp], want.as_f64().unwrap()) < 1e-12);
    }
    opt.step(&clipped).unwrap();
    let after = load("molmo-train/adamw_step.safetensors");
    let weights = model.current_weights();
    for (name, want) in &after {
        let ours = f32s(&weights[name]);
        let tol = if zero_keys.contains(name) { 1e-4 } else { 3e-5 };
        let d = max_diff(&ours, &f32s(want));
        assert!(
            d <= tol,
            "{name} after the step: max |diff| {d:e} > {tol:e}"
        );
    }
    assert_eq!(
        after.len(),
        weights.len() - 1,
        "every trained tensor compared (the embedding is frozen)"
    );
}

/// Mixed precision (bf16 forward and backward over f32 master weights) on the same batch: the
/// gradients arrive in f32 on the master `Var`s and stay close to the reference's f32 ones.
#[test]
fn bf16_compute_gives_f32_gradients_close_to_the_reference() {
    if !has_reference_step() {
        return;
    }
    let meta = read_json("molmo-train/batch.json");
    let loss_ref = read_json("molmo-train/loss.json");
    let device = test_device();
    let examples = fixture_examples(&meta, &device);
    let mut model =
        TrainModel::from_dir(&fixture("molmo-tiny"), &FreezeSpec::none(), &device).unwrap();
    model.set_compute_dtype(candle_core::DType::BF16).unwrap();
    let z_scale = loss_ref["z_loss_scale"].as_f64().unwrap();
    let (grads, report) = batch_gradients(&model, &examples, z_scale).unwrap();
    let want: f64 = loss_ref["total_loss"]
        .as_str()
        .map(|s| s.parse().unwrap())
        .unwrap_or_else(|| loss_ref["total_loss"].as_f64().unwrap());
    let rel = (report.total_loss as f64 - want).abs() / want;
    assert!(rel <= 1e-2, "bf16 loss {} vs {want}", report.total_loss);

    // Relative L2 error of each component's gradient.
    let g_ref = load("molmo-train/grads.safetensors");
    let mut err: std::collections::BTreeMap<&str, (f64, f64)> = Default::default();
    for (name, var) in &model.trained {
        assert_eq!(var.as_tensor().dtype(), candle_core::DType::F32, "{name}");
        let Some(want) = g_ref.get(name) else {
            continue;
        };
        let want = f32s(want);
        // Tensors the loss does not reach (the last ViT block) get no gradient: zero.
        let ours = match grads.get(var.as_tensor()) {
            Some(g) => {
                assert_eq!(g.dtype(), candle_core::DType::F32, "{name} gradient dtype");
                f32s(g)
            }
            None => vec![0.0; want.len()],
        };
        let e = err
            .entry(graspmolmo_train::optim::component_of(name).name())
            .or_default();
        let (mut d1, mut n1) = (0f64, 0f64);
        for (a, b) in ours.iter().zip(&want) {
            d1 += ((a - b) as f64).powi(2);
            n1 += (*b as f64).powi(2);
        }
        e.0 += d1;
        e.1 += n1;
    }
    // A random model's gradients are sums of many cancelling terms, so bf16's 2^-8 rounding
    // shows up as ~15-20% relative error per component here (cosine ~0.98); a gradient that does
    // not reach its master weight, or a wrong sign or scale, is at 100% or more.
    assert_eq!(err.len(), 3, "all three components compared");
    for (c, (d, n)) in err {
        let r = (d / n).sqrt();
        assert!(r <= 0.3, "{c}: relative L2 error of the bf16 gradients {r}");
    }
}

/// Activation checkpointing (the ViT's and the decoder's blocks recomputed in backward, each
/// switch on its own and both) gives the loss and every gradient of the whole graph.
#[test]
fn recomputed_blocks_give_the_gradients_of_the_whole_graph() {
    use graspmolmo_train::recompute::Recompute;
    let meta = read_json("molmo-train/batch.json");
    let z_scale = read_json("molmo-train/loss.json")["z_loss_scale"]
        .as_f64()
        .unwrap();
    // Gradients that are zero in exact arithmetic (the keys' biases) are rounding noise.
    let zero_keys: Vec<String> = read_json("molmo-train/adamw.json")["zero_in_exact_arithmetic"]
        ["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let device = test_device();
    let examples = fixture_examples(&meta, &device);
    let mut model =
        TrainModel::from_dir(&fixture("molmo-tiny"), &FreezeSpec::none(), &device).unwrap();
    let (base, base_report) = batch_gradients(&model, &examples, z_scale).unwrap();
    let mut bit_equal = Vec::new();
    for (vit, decoder) in [(true, false), (false, true), (true, true)] {
        model.recompute = Recompute { vit, decoder };
        let (grads, report) = batch_gradients(&model, &examples, z_scale).unwrap();
        assert_eq!(
            report.total_loss, base_report.total_loss,
            "vit {vit} decoder {decoder}"
        );
        let mut same = true;
        for (name, var) in &model.trained {
            let want = base.get(var.as_tensor()).map(f32s);
            let ours = grads.get(var.as_tensor()).map(f32s);
            let (want, ours) = match (want, ours) {
                (Some(w), Some(o)) => (w, o),
                (None, None) => continue, // a block that never runs (after the last selected)
                _ => {
                    panic!("{name}: a gradient with one setting only (vit {vit} decoder {decoder})")
                }
            };
            let d = max_diff(&ours, &want);
            let scale = match zero_keys.contains(name) {
                true => 1e-1, // |g| <= 1e-7 either way
                false => max_abs(&want).max(f32::MIN_POSITIVE),
            };
            assert!(
                d <= 1e-6 * scale,
                "{name} (vit {vit} decoder {decoder}): max |diff| {d:e}"
            );
            if d != 0.0 && !zero_keys.contains(name) {
                eprintln!("vit {vit} decoder {decoder}: {name} differs by {d:e}");
            }
            same &= d == 0.0;
        }
        bit_equal.push(same);
    }
    eprintln!("bit-equal gradients (vit, decoder, both): {bit_equal:?}");
}
