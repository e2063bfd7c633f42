//! The tiny random Molmo (`molmo-tiny/`) held in bf16 or f16 and with a q8/q4 decoder, against the
//! reference's f32 outputs: logits at the stored positions within the documented tolerance
//! (a fraction of the largest logit), the teacher-forced argmax wherever the reference's top-2
//! margin is wider than twice that, the same over the reference's greedy tokens (teacher forced,
//! with the margins of our f32 model, which matches the reference within 1e-4), and for bf16/f16
//! on candle's kernels the reference's greedy tokens exactly.
//!
//! Tolerances (measured worst in brackets): bf16 1% (0.7%); f16 1% (passes); q8 2% (1.0%);
//! q4 10% (5.4%). The fixture is 24 wide, so q8/q4 quantize only its 64-wide `ff_out` matrices
//! (rows must be a multiple of 32) and keep the rest in f32. A random model's logits have
//! near-ties everywhere: quantized greedy decoding may take another token where the reference's
//! margin is below the quantization error, so only bf16 and f16 must reproduce the whole greedy
//! sequence, and bf16 only on candle's kernels: oneDNN's AMX products (feature `onednn`) sum in
//! another order, which flips near-ties of this random model (e.g. at the second generated token
//! of the text prompt) while every clear position agrees (the trained pointer fixture's answer
//! is checked in every format in `infer/tests/predict.rs`).

use std::collections::HashMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use graspmolmo_model::{
    bf16_kernels, Bf16Kernels, EncodedImage, GenerationConfig, Molmo, Quantization, WeightFormat,
};
use graspmolmo_tests::{
    f32s, fixture, i64s, load_safetensors as load, tiny_image_prompt, u32s, TinyImagePrompt,
};

/// The formats under test and their logit tolerance (fraction of the largest |logit|).
fn formats() -> [(WeightFormat, f32); 4] {
    let q = |q| WeightFormat {
        dtype: DType::F32,
        quantization: Some(q),
    };
    [
        (DType::BF16.into(), 0.01),
        (DType::F16.into(), 0.01),
        (q(Quantization::Q8), 0.02),
        (q(Quantization::Q4), 0.10),
    ]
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

/// Whether `format` must give the reference's whole greedy sequence (see the module doc).
fn exact_greedy(format: WeightFormat) -> bool {
    format.quantization.is_none()
        && (format.dtype != DType::BF16 || bf16_kernels() == Bf16Kernels::Candle)
}

/// Teacher forced over the prompt and the reference's greedy tokens `want`: wherever our f32
/// model's top-1 logit leads its runner-up by more than twice the tolerance, `model`'s argmax
/// is the reference's next token. Returns how many generated positions were that clear.
fn check_generated_argmax(
    model: &Molmo,
    ids: &[u32],
    image: Option<&graspmolmo_model::ImageInputs>,
    want: &[u32],
    tol: f32,
    what: &str,
) -> usize {
    let f32_model = Molmo::from_dir(fixture("molmo-tiny"), DType::F32, &Device::Cpu).unwrap();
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
    let (reference, ours) = (rows(&f32_model), rows(model));
    let mut clear = 0;
    for (j, (r, o)) in reference.iter().zip(&ours).enumerate() {
        let mut sorted = r.clone();
        sorted.sort_by(|a, b| b.total_cmp(a));
        let scale = sorted[0].abs().max(sorted[sorted.len() - 1].abs());
        assert_eq!(
            graspmolmo_model::generation::argmax(r),
            want[j],
            "{what}: our f32 at generated token {j}"
        );
        if sorted[0] - sorted[1] > 2.0 * tol * scale {
            clear += 1;
            assert_eq!(
                graspmolmo_model::generation::argmax(o),
                want[j],
                "{what}: argmax at generated token {j}"
            );
        }
    }
    clear
}

#[test]
fn text_prompt_in_bf16_f16_q8_q4_matches_the_reference() {
    // The reference's prompt ids (equal to outputs.json's, see molmo_parity.rs).
    let refs = load("molmo-tiny/text_prompt_outputs.safetensors");
    let ids = u32s(&refs["input_ids"]);
    let want = u32s(&refs["greedy_new_tokens"]);
    for (format, tol) in formats() {
        let what = format!("text prompt, {}", format.name());
        let model = Molmo::from_dir(fixture("molmo-tiny"), format, &Device::Cpu).unwrap();
        assert_eq!(model.weight_format(), format);
        let x = model.embed(std::slice::from_ref(&ids)).unwrap();
        let (hidden, _) = model
            .decode_hidden(x, &mut model.new_cache(), false)
            .unwrap();
        check_logits(&model, &hidden, &refs, tol, &what);
        let _clear = check_clear_argmax(&model, &hidden, &refs, tol, &what);
        check_generated_argmax(&model, &ids, None, &want, tol, &what);
        if exact_greedy(format) {
            let cfg = GenerationConfig {
                max_new_tokens: want.len(),
                stop_tokens: vec![],
                ..Default::default()
            };
            let tokens = model.generate(&ids, None, &cfg).unwrap().tokens;
            assert_eq!(tokens, want, "{what}");
        }
    }
}

#[test]
fn image_prompt_in_bf16_f16_q8_q4_matches_the_reference() {
    let TinyImagePrompt { ids, image, refs } = tiny_image_prompt();
    let want = u32s(&refs["greedy_new_tokens"]);
    for (format, tol) in formats() {
        let what = format!("image prompt, {}", format.name());
        let model = Molmo::from_dir(fixture("molmo-tiny"), format, &Device::Cpu).unwrap();
        let encoded = model.encode_image(&image).unwrap();
        let x = model
            .inject(&model.embed(std::slice::from_ref(&ids)).unwrap(), &encoded)
            .unwrap();
        let (hidden, _) = model
            .decode_hidden(x, &mut model.new_cache(), false)
            .unwrap();
        check_logits(&model, &hidden, &refs, tol, &what);
        let clear = check_clear_argmax(&model, &hidden, &refs, tol, &what);
        assert!(clear > 0, "{what}: no position with a clear margin");
        let generated = check_generated_argmax(&model, &ids, Some(&image), &want, tol, &what);
        eprintln!(
            "{what}: {generated} of {} generated tokens with a clear margin",
            want.len()
        );
        if exact_greedy(format) {
            let cfg = GenerationConfig {
                max_new_tokens: want.len(),
                stop_tokens: vec![],
                ..Default::default()
            };
            let gen = model.generate(&ids, Some(&encoded), &cfg).unwrap();
            assert_eq!(gen.tokens, want, "{what}");
        }
    }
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
            |_, _| calls += 1,
        )
        .unwrap();
        let on_load = Molmo::from_dir(
            fixture("molmo-tiny"),
            WeightFormat {
                dtype: DType::F32,
                quantization: Some(q),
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
    }
    let _ = std::fs::remove_dir_all(&dir);
}
