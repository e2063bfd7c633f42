//! The tiny random Molmo (`molmo-tiny/`) held in bf16 or f16 and with a q8/q4 decoder, against
//! the reference: logits at the stored positions within the format's error bound (a fraction of
//! the largest logit), the teacher-forced argmax wherever the reference's top-2 margin is wider
//! than twice that, the same over the reference's greedy tokens (teacher forced), and free-running
//! greedy decoding up to the reference's first step that is not that clear.
//!
//! Float formats are checked against the reference's stored f32 outputs. Tolerances come from the
//! format's error bound, not from one fixture set: bf16 and f16 round activations at about six
//! places per decoder layer and three outside the layers (n = 6L + 3), each off by up to the unit
//! roundoff u (2^-8 for bf16, 2^-11 for f16) of the value, uniformly; the errors add like a random
//! walk with a standard deviation of `sqrt(n / 3) * u` relative to the largest logit, and we allow
//! two of them (bf16 on the 2-layer public fixture: 1.75%, measured 0.7%; on another random
//! 2-layer model 1.006%).
//!
//! A quantized format's error has two parts. Its weights are the GGUF blocks' values, a property
//! of the format and the weights that no tolerance should guess (on the public fixture only the
//! 64-wide `ff_out` matrices are quantizable, on a 32-wide model every projection and the head):
//! so the reference for q8/q4 is the f32 model on exactly those weights (every block-quantized
//! matrix dequantized into a copy of the checkpoint; our f32 forward matches the reference's
//! within 1e-4, `molmo_parity.rs`), computed here. What is left is the kernels' own rounding: the
//! activations go through 8-bit blocks (Q8_0/Q8_K, the vec-dot types of candle's CPU kernels),
//! each value within half a step, 1/254 of its block's largest magnitude, about 2^-7 of the
//! product for each quantized matrix on the way; n_q of them add like a random walk, and we allow
//! two of that: `2 sqrt(n_q) 2^-7`.
//!
//! `bf16-f32` (the linear layers' matrices stored in bf16, every product and activation in f32)
//! is checked the same way against the f32 model on its weights (every 2-D `*.weight` rounded to
//! bf16, as loading it rounds them): what is left is f32 arithmetic in another summation order,
//! so the tolerance is the f32 parity bound, 1e-4 of the largest logit.
//!
//! A random model's logits have near-ties everywhere: a format may take another token where the
//! reference's top-2 margin is below its error, so tokens are compared only where the margin is
//! wider than twice the tolerance, and a freely generated sequence only up to the reference's first
//! step that is not that clear (after it, the two sequences may part). oneDNN's AMX products
//! (feature `onednn`) sum in another order, which flips such near-ties too (the trained pointer
//! fixture's answer is checked in every format in `infer/tests/predict.rs`).

use std::collections::HashMap;

use candle_core::quantized::GgmlDType;
use candle_core::{DType, Device, IndexOp, Tensor};
use graspmolmo_model::{EncodedImage, GenerationConfig, Molmo, Quantization, WeightFormat};
use graspmolmo_tests::{
    f32s, fixture, i64s, load_safetensors as load, tiny_image_prompt, u32s, TinyImagePrompt,
};

/// Activation roundings on the way to the logits of a model with `layers` decoder layers: six per
/// layer (the two norms, attention scores and output, the MLP product, the residual adds) and
/// the embedding, the image features and the final norm.
fn roundings(layers: usize) -> f32 {
    (6 * layers + 3) as f32
}

/// The float formats and their logit tolerance (fraction of the largest |logit|) for the
/// fixture model's layer count (module doc).
fn float_formats() -> [(WeightFormat, f32); 2] {
    let cfg = graspmolmo_model::Config::from_file(fixture("molmo-tiny/config.json")).unwrap();
    let sd = (roundings(cfg.num_hidden_layers) / 3.0).sqrt();
    [
        (DType::BF16.into(), 2.0 * sd * 2f32.powi(-8)),
        (DType::F16.into(), 2.0 * sd * 2f32.powi(-11)),
    ]
}

/// The quantized formats (dense tensors in f32).
fn quantized_formats() -> [WeightFormat; 2] {
    [Quantization::Q8, Quantization::Q4].map(|q| WeightFormat {
        dtype: DType::F32,
        quantization: Some(q),
        bf16_weights: false,
    })
}

/// The logit tolerance of a quantized model against the f32 model on its weights: its
/// activations rounded to 8-bit blocks before each of its block-quantized products (module doc).
fn kernel_tolerance(model: &Molmo) -> f32 {
    let n_q = model.quantized_tensors().len();
    assert!(
        n_q > 0,
        "{}: no block-quantized matrix",
        model.weight_format().name()
    );
    2.0 * (n_q as f32).sqrt() * 2f32.powi(-7)
}

/// The f32 model on `model`'s quantized weights: the fixture's checkpoint with every
/// block-quantized matrix replaced by its dequantized values (all tensors in f32, so nothing is
/// rounded again), written into `dir` beside the fixture's other files and loaded dense.
fn dequantized(model: &Molmo, dir: &std::path::Path) -> Molmo {
    graspmolmo_tests::copy_dir(&fixture("molmo-tiny"), dir);
    let path = dir.join("model.safetensors");
    let mut tensors: HashMap<String, Tensor> = candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, t)| (k, t.to_dtype(DType::F32).unwrap()))
        .collect();
    for (name, q) in model.quantized_tensors() {
        let t = q.dequantize(&Device::Cpu).unwrap();
        let old = tensors
            .insert(name.clone(), t)
            .unwrap_or_else(|| panic!("no tensor {name}"));
        assert_eq!(old.dims(), tensors[&name].dims(), "{name}");
    }
    candle_core::safetensors::save(&tensors, &path).unwrap();
    Molmo::from_dir(dir, DType::F32, &Device::Cpu).unwrap()
}

/// The f32 model on `bf16-f32`'s weights: the fixture's checkpoint in f32 with every linear
/// layer's matrix (each 2-D `*.weight`) rounded to bf16, written into `dir` and loaded dense.
fn bf16_rounded(dir: &std::path::Path) -> Molmo {
    graspmolmo_tests::copy_dir(&fixture("molmo-tiny"), dir);
    let path = dir.join("model.safetensors");
    let tensors: HashMap<String, Tensor> = candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, t)| {
            let t = t.to_dtype(DType::F32).unwrap();
            let t = match t.rank() == 2 && k.ends_with(".weight") {
                true => t
                    .to_dtype(DType::BF16)
                    .unwrap()
                    .to_dtype(DType::F32)
                    .unwrap(),
                false => t,
            };
            (k, t)
        })
        .collect();
    candle_core::safetensors::save(&tensors, &path).unwrap();
    Molmo::from_dir(dir, DType::F32, &Device::Cpu).unwrap()
}

/// What the checks read from a reference, computed by `reference` (an f32 model) for a prompt in
/// the layout of the stored outputs: logits at the stored positions, the top-10 at every
/// position, the greedy tokens.
fn computed_refs(
    reference: &Molmo,
    ids: &[u32],
    image: Option<&EncodedImage>,
    stored: &HashMap<String, Tensor>,
) -> (HashMap<String, Tensor>, Vec<u32>) {
    let mut x = reference.embed(&[ids.to_vec()]).unwrap();
    if let Some(image) = image {
        x = reference.inject(&x, image).unwrap();
    }
    let (hidden, _) = reference
        .decode_hidden(x, &mut reference.new_cache(), false)
        .unwrap();
    let logits = reference.logits(&hidden).unwrap().squeeze(0).unwrap();
    let positions = stored["logits_positions"].clone();
    let at = logits
        .index_select(&positions.to_dtype(DType::U32).unwrap(), 0)
        .unwrap();
    let (mut values, mut top) = (Vec::new(), Vec::new());
    for row in logits.to_vec2::<f32>().unwrap() {
        // The ten largest, largest first (lowest id first among equals), in one pass.
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(11);
        for (i, &v) in row.iter().enumerate() {
            if best.len() < 10 || v > best[best.len() - 1].0 {
                let at = best.partition_point(|&(b, _)| b >= v);
                best.insert(at, (v, i));
                best.truncate(10);
            }
        }
        values.extend(best.iter().map(|b| b.0));
        top.extend(best.iter().map(|b| b.1 as i64));
    }
    let n = ids.len();
    let refs = HashMap::from([
        ("logits_positions".to_string(), positions),
        ("logits_at_positions".to_string(), at),
        (
            "logits_top10_values".to_string(),
            Tensor::from_vec(values, (n, 10), &Device::Cpu).unwrap(),
        ),
        (
            "logits_top10_ids".to_string(),
            Tensor::from_vec(top, (n, 10), &Device::Cpu).unwrap(),
        ),
    ]);
    let want = u32s(&stored["greedy_new_tokens"]).len();
    let cfg = GenerationConfig {
        max_new_tokens: want,
        stop_tokens: vec![],
        ..Default::default()
    };
    let tokens = reference.generate(ids, image, &cfg).unwrap().tokens;
    (refs, tokens)
}

fn check_logits(
    model: &Molmo,
    hidden: &Tensor,
    refs: &HashMap<String, Tensor>,
    tol: f32,
    what: &str,
) {
    let positions = i64s(&refs["logits_positions"]);
    let expected = &refs["logits_at_positions"];
    for (k, &p) in positions.iter().enumerate() {
        let ours = f32s(
            &model
                .logits(&hidden.i((.., p as usize..p as usize + 1)).unwrap())
                .unwrap(),
        );
        let want = f32s(&expected.i(k).unwrap());
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = ours
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= tol * scale,
            "{what}: logits at {p} differ by up to {worst} (largest logit {scale}, tolerance {tol})"
        );
        eprintln!(
            "{what}: logits at {p} within {:.2e} of the largest",
            worst / scale
        );
    }
}

/// At every position where the reference's top-1 logit leads its runner-up by more than twice
/// the tolerance, our argmax is the reference's (teacher forced: our logits of its prompt).
/// Returns how many positions were that clear.
fn check_clear_argmax(
    model: &Molmo,
    hidden: &Tensor,
    refs: &HashMap<String, Tensor>,
    tol: f32,
    what: &str,
) -> usize {
    let top_v = refs["logits_top10_values"].to_vec2::<f32>().unwrap();
    let top_i = refs["logits_top10_ids"]
        .to_dtype(DType::I64)
        .unwrap()
        .to_vec2::<i64>()
        .unwrap();
    let logits = model.logits(hidden).unwrap().squeeze(0).unwrap();
    let rows = logits.to_vec2::<f32>().unwrap();
    let mut checked = 0;
    for (p, row) in rows.iter().enumerate() {
        let scale = top_v[p][0].abs().max(top_v[p][9].abs());
        if top_v[p][0] - top_v[p][1] > 2.0 * tol * scale {
            checked += 1;
            assert_eq!(
                graspmolmo_model::generation::argmax(row),
                top_i[p][0] as u32,
                "{what}: argmax at position {p}"
            );
        }
    }
    checked
}

/// Teacher forced over the prompt and the reference's greedy tokens `want`: wherever the f32
/// model `f32_model` (ours on the reference's weights, or on the quantized ones) leads its
/// runner-up by more than twice the tolerance, `model`'s argmax is the reference's next token.
/// Returns, per generated position, whether it was that clear.
fn check_generated_argmax(
    model: &Molmo,
    f32_model: &Molmo,
    ids: &[u32],
    image: Option<&graspmolmo_model::ImageInputs>,
    want: &[u32],
    tol: f32,
    what: &str,
) -> Vec<bool> {
    let full: Vec<u32> = ids.iter().chain(&want[..want.len() - 1]).copied().collect();
    let rows = |m: &Molmo| -> Vec<Vec<f32>> {
        let mut x = m.embed(std::slice::from_ref(&full)).unwrap();
        if let Some(image) = image {
            let encoded: EncodedImage = m.encode_image(image).unwrap();
            x = m.inject(&x, &encoded).unwrap();
        }
        let (hidden, _) = m.decode_hidden(x, &mut m.new_cache(), false).unwrap();
        let hidden = hidden.i((.., ids.len() - 1..)).unwrap();
        m.logits(&hidden)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    let (reference, ours) = (rows(f32_model), rows(model));
    let mut clear = Vec::with_capacity(want.len());
    for (j, (r, o)) in reference.iter().zip(&ours).enumerate() {
        let mut sorted = r.clone();
        sorted.sort_by(|a, b| b.total_cmp(a));
        let scale = sorted[0].abs().max(sorted[sorted.len() - 1].abs());
        assert_eq!(
            graspmolmo_model::generation::argmax(r),
            want[j],
            "{what}: our f32 at generated token {j}"
        );
        let is_clear = sorted[0] - sorted[1] > 2.0 * tol * scale;
        if is_clear {
            assert_eq!(
                graspmolmo_model::generation::argmax(o),
                want[j],
                "{what}: argmax at generated token {j}"
            );
        }
        clear.push(is_clear);
    }
    clear
}

/// Free-running greedy decoding (the KV-cache path) gives the reference's tokens up to its
/// first step whose margin is within the format's error; returns how many were compared.
fn check_greedy_prefix(
    model: &Molmo,
    ids: &[u32],
    image: Option<&EncodedImage>,
    want: &[u32],
    clear: &[bool],
    what: &str,
) -> usize {
    let cfg = GenerationConfig {
        max_new_tokens: want.len(),
        stop_tokens: vec![],
        ..Default::default()
    };
    let tokens = model.generate(ids, image, &cfg).unwrap().tokens;
    let n = clear.iter().position(|c| !c).unwrap_or(want.len());
    assert_eq!(tokens[..n], want[..n], "{what}: greedy tokens");
    n
}

/// One prompt through one format against one reference: `refs`/`want` (stored or computed) and
/// the f32 model that stands for it in the teacher-forced checks.
#[allow(clippy::too_many_arguments)]
fn check_format(
    model: &Molmo,
    f32_model: &Molmo,
    ids: &[u32],
    image: Option<(&graspmolmo_model::ImageInputs, &EncodedImage)>,
    refs: &HashMap<String, Tensor>,
    want: &[u32],
    tol: f32,
    what: &str,
) {
    let mut x = model.embed(std::slice::from_ref(&ids.to_vec())).unwrap();
    if let Some((_, encoded)) = image {
        x = model.inject(&x, encoded).unwrap();
    }
    let (hidden, _) = model
        .decode_hidden(x, &mut model.new_cache(), false)
        .unwrap();
    check_logits(model, &hidden, refs, tol, what);
    let clear = check_clear_argmax(model, &hidden, refs, tol, what);
    assert!(clear > 0, "{what}: no position with a clear margin");
    let clear = check_generated_argmax(model, f32_model, ids, image.map(|i| i.0), want, tol, what);
    let n = check_greedy_prefix(model, ids, image.map(|i| i.1), want, &clear, what);
    eprintln!(
        "{what}: {} of {} generated tokens with a clear margin, greedy equal for the first {n} \
         (tolerance {tol})",
        clear.iter().filter(|c| **c).count(),
        want.len()
    );
}

/// Every format on one prompt (`image`: the processor's inputs): the float formats against the
/// stored reference outputs `stored`, the quantized ones against the f32 model on their weights.
fn check_formats(
    ids: &[u32],
    image: Option<&graspmolmo_model::ImageInputs>,
    stored: &HashMap<String, Tensor>,
    prompt: &str,
) {
    let want = u32s(&stored["greedy_new_tokens"]);
    let f32_model = Molmo::from_dir(fixture("molmo-tiny"), DType::F32, &Device::Cpu).unwrap();
    let encode = |m: &Molmo| image.map(|i| (i, m.encode_image(i).unwrap()));
    for (format, tol) in float_formats() {
        let model = Molmo::from_dir(fixture("molmo-tiny"), format, &Device::Cpu).unwrap();
        assert_eq!(model.weight_format(), format);
        let enc = encode(&model);
        let what = format!("{prompt}, {}", format.name());
        let image = enc.as_ref().map(|(i, e)| (*i, e));
        check_format(&model, &f32_model, ids, image, stored, &want, tol, &what);
    }
    let tmp = tempfile::tempdir().unwrap();
    for format in quantized_formats() {
        let model = Molmo::from_dir(fixture("molmo-tiny"), format, &Device::Cpu).unwrap();
        assert_eq!(model.weight_format(), format);
        let reference = dequantized(&model, &tmp.path().join(format.name()));
        let ref_enc = encode(&reference);
        let (refs, tokens) = computed_refs(&reference, ids, ref_enc.as_ref().map(|e| &e.1), stored);
        let enc = encode(&model);
        let what = format!("{prompt}, {} (against f32 on its weights)", format.name());
        let image = enc.as_ref().map(|(i, e)| (*i, e));
        let tol = kernel_tolerance(&model);
        check_format(&model, &reference, ids, image, &refs, &tokens, tol, &what);
    }
    let format = WeightFormat::BF16_F32;
    let model = Molmo::from_dir(fixture("molmo-tiny"), format, &Device::Cpu).unwrap();
    assert_eq!(model.weight_format(), format);
    let reference = bf16_rounded(&tmp.path().join(format.name()));
    let ref_enc = encode(&reference);
    let (refs, tokens) = computed_refs(&reference, ids, ref_enc.as_ref().map(|e| &e.1), stored);
    let enc = encode(&model);
    let what = format!("{prompt}, {} (against f32 on its weights)", format.name());
    let image = enc.as_ref().map(|(i, e)| (*i, e));
    check_format(&model, &reference, ids, image, &refs, &tokens, 1e-4, &what);
}

#[test]
fn text_prompt_in_bf16_f16_q8_q4_matches_the_reference() {
    // The reference's prompt ids (equal to outputs.json's, see molmo_parity.rs).
    let refs = load("molmo-tiny/text_prompt_outputs.safetensors");
    let ids = u32s(&refs["input_ids"]);
    check_formats(&ids, None, &refs, "text prompt");
}

#[test]
fn image_prompt_in_bf16_f16_q8_q4_matches_the_reference() {
    let TinyImagePrompt { ids, image, refs } = tiny_image_prompt();
    check_formats(&ids, Some(&image), &refs, "image prompt");
}

/// `quantize` (one tensor at a time into a GGUF file) writes exactly the blocks that quantizing
/// while loading holds, the other tensors in their stored dtype, and the file loads to the same
/// logits.
#[test]
fn streamed_quantize_writes_the_blocks_of_quantize_on_load() {
    use graspmolmo_weights::gguf::{GgufCheckpoint, QUANTIZATION_KEY};
    let dir = std::env::temp_dir().join(format!("quantize-stream-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let refs = load("molmo-tiny/text_prompt_outputs.safetensors");
    let ids = u32s(&refs["input_ids"]);
    for q in [Quantization::Q8, Quantization::Q4] {
        let path = dir.join(format!("{q}.gguf"));
        let mut calls = 0;
        let meta = [(QUANTIZATION_KEY, q.name().to_string())];
        let counts = graspmolmo_model::loading::quantize_dir(
            &fixture("molmo-tiny"),
            q,
            &path,
            &meta,
            false,
            |_, _| calls += 1,
        )
        .unwrap();
        let on_load = Molmo::from_dir(
            fixture("molmo-tiny"),
            WeightFormat {
                dtype: DType::F32,
                quantization: Some(q),
                bf16_weights: false,
            },
            &Device::Cpu,
        )
        .unwrap();
        let blocks = on_load.quantized_tensors();
        assert!(
            !blocks.is_empty(),
            "{q}: the fixture has quantizable matrices"
        );
        let g = GgufCheckpoint::open(&path).unwrap();
        assert_eq!(calls, g.shapes().len(), "{q}: progress after every tensor");
        let stored = g.load(DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            stored.blocks.len(),
            blocks.len(),
            "{q}: block-quantized tensors"
        );
        assert_eq!(counts.values().sum::<usize>(), g.shapes().len());
        for (name, t) in &blocks {
            let s = &stored.blocks[name];
            assert_eq!(s.dtype(), t.dtype(), "{q}: {name}");
            assert_eq!(s.data().unwrap(), t.data().unwrap(), "{q}: {name} bytes");
        }
        // The folder form loads and gives the logits of quantizing while loading.
        let folder = dir.join(q.name());
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::copy(
            fixture("molmo-tiny").join("config.json"),
            folder.join("config.json"),
        )
        .unwrap();
        std::fs::rename(&path, folder.join("model.gguf")).unwrap();
        let from_file = Molmo::from_dir(&folder, DType::F32, &Device::Cpu).unwrap();
        let logits = |m: &Molmo| {
            let x = m.embed(std::slice::from_ref(&ids)).unwrap();
            let (h, _) = m.decode_hidden(x, &mut m.new_cache(), false).unwrap();
            m.logits(&h).unwrap()
        };
        assert_eq!(
            f32s(&logits(&from_file)),
            f32s(&logits(&on_load)),
            "{q}: logits of the file against quantize-on-load"
        );

        // `--embedding` stores the table in a decoder matrix's block format of its width; a
        // table whose rows do not fill blocks (the public set is 24 wide) stays dense.
        let emb_path = dir.join(format!("{q}-embedding.gguf"));
        graspmolmo_model::loading::quantize_dir(
            &fixture("molmo-tiny"),
            q,
            &emb_path,
            &meta,
            true,
            |_, _| {},
        )
        .unwrap();
        let g = GgufCheckpoint::open(&emb_path).unwrap();
        let block = g.block_type(graspmolmo_model::loading::TOKEN_EMBEDDING);
        let width = on_load.config().hidden_size;
        match q.block_type(width, false) {
            Some(t) => assert_eq!(block, Some(t), "{q}: {width} wide"),
            None => assert!(
                matches!(
                    block,
                    Some(GgmlDType::F32 | GgmlDType::F16 | GgmlDType::BF16)
                ),
                "{q}: {width} wide, {block:?}"
            ),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `quantize --embedding` on a model whose rows fill blocks (32 wide, random weights): the token
/// embedding is stored in the decoder's block format and loads as that table dequantized.
#[test]
fn quantize_embedding_stores_the_table_in_blocks_and_loads_it_dequantized() {
    let dir = tempfile::tempdir().unwrap();
    let dense = dir.path().join("dense");
    std::fs::create_dir_all(&dense).unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture("molmo-tiny").join("config.json")).unwrap())
            .unwrap();
    cfg["hidden_size"] = 32.into();
    cfg["embedding_size"] = 256.into();
    cfg["vocab_size"] = 256.into();
    std::fs::write(dense.join("config.json"), cfg.to_string()).unwrap();
    let config = graspmolmo_model::Config::from_file(dense.join("config.json")).unwrap();
    let specs = graspmolmo_model::loading::expected_tensors(&config).unwrap();
    let tensors: HashMap<String, Tensor> = specs
        .iter()
        .map(|s| {
            let t = Tensor::randn(0f32, 0.5, s.shape.clone(), &Device::Cpu).unwrap();
            (s.name.clone(), t)
        })
        .collect();
    candle_core::safetensors::save(&tensors, dense.join("model.safetensors")).unwrap();
    let emb = graspmolmo_model::loading::TOKEN_EMBEDDING;
    for q in [Quantization::Q8, Quantization::Q4] {
        let folder = dir.path().join(q.name());
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::copy(dense.join("config.json"), folder.join("config.json")).unwrap();
        let path = folder.join("model.gguf");
        let meta = [(
            graspmolmo_weights::gguf::QUANTIZATION_KEY,
            q.name().to_string(),
        )];
        graspmolmo_model::loading::quantize_dir(&dense, q, &path, &meta, true, |_, _| {}).unwrap();
        let g = graspmolmo_weights::gguf::GgufCheckpoint::open(&path).unwrap();
        assert_eq!(g.block_type(emb), q.block_type(32, false), "{q}");
        let stored = g.load(DType::F32, &Device::Cpu).unwrap();
        let table = stored.blocks[emb].dequantize(&Device::Cpu).unwrap();
        let m = Molmo::from_dir(&folder, DType::F32, &Device::Cpu).unwrap();
        let ids = [0u32, 1, 7, 255];
        let got = m.embed(&[ids.to_vec()]).unwrap().squeeze(0).unwrap();
        let want = table
            .index_select(&Tensor::new(&ids, &Device::Cpu).unwrap(), 0)
            .unwrap();
        assert_eq!(f32s(&got), f32s(&want), "{q}: embedding rows");
        // Within the block format's error of the dense table.
        let dense_rows = tensors[emb]
            .index_select(&Tensor::new(&ids, &Device::Cpu).unwrap(), 0)
            .unwrap();
        let err = graspmolmo_tests::max_abs_diff(&got, &dense_rows);
        assert!(err > 0.0 && err < 0.25, "{q}: max error {err}");
    }
}
