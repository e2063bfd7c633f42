//! Benchmarks printed as tables (`graspmolmo bench ...`): the Molmo forward on a synthetic
//! mid-size model, and preprocessing throughput. Timings are measured here, never asserted.

use std::time::Instant;

use candle_core::{DType, Device};
use graspmolmo_data::{Processor, RgbImage};
use graspmolmo_model::{Config, Molmo};
use graspmolmo_weights::SyntheticBackend;

use crate::{inputs, Result};

/// The mid-size decoder of the benchmark (Qwen2-0.5B-like widths) on the full CLIP ViT-L/14-336.
pub const MID_CONFIG: &str = r#"{
  "hidden_size": 896, "num_attention_heads": 14, "num_key_value_heads": 2, "num_hidden_layers": 24,
  "intermediate_size": 9728, "vocab_size": 152064, "embedding_size": 152064,
  "max_position_embeddings": 4096, "rope_theta": 1000000.0, "layer_norm_eps": 1e-6, "qkv_bias": true,
  "layer_norm_type": "rms"
}"#;

/// A model with seeded synthetic weights for `cfg`.
pub fn synthetic_model(cfg: &Config, dtype: DType, device: &Device) -> Result<Molmo> {
    Ok(Molmo::new(
        cfg,
        SyntheticBackend::new(7, 0.02).var_builder(dtype, device),
    )?)
}

/// Peak resident set size of this process (VmHWM), in bytes, where /proc exposes it.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        f64::NAN
    } else if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        (s[s.len() / 2 - 1] + s[s.len() / 2]) / 2.0
    }
}

/// Per-run timings of the model benchmark.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    pub seq_len: usize,
    pub crops: usize,
    pub new_tokens: usize,
    pub vision_s: Vec<f64>,
    pub prefill_s: Vec<f64>,
    pub decode_tokens_per_s: Vec<f64>,
    pub load_s: f64,
    pub peak_rss_bytes: Option<u64>,
}

/// Vision encoding, prefill (decoder over the prompt with the image added) and cached decoding of
/// `new_tokens` forced tokens, `runs` times.
pub fn bench_model(
    model: &Molmo,
    processor: &Processor,
    image: &RgbImage,
    prompt: &str,
    new_tokens: usize,
    runs: usize,
    load_s: f64,
) -> Result<ModelBench> {
    let prepared = processor.process(image, prompt)?;
    let img = inputs::image_inputs(&prepared, model.device())?;
    let ids = prepared.input_ids.clone();
    let mut out = ModelBench {
        seq_len: ids.len(),
        crops: prepared.n_crops,
        new_tokens,
        vision_s: vec![],
        prefill_s: vec![],
        decode_tokens_per_s: vec![],
        load_s,
        peak_rss_bytes: None,
    };
    for run in 0..runs {
        let t = Instant::now();
        let encoded = model.encode_image(&img)?;
        out.vision_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let mut cache = model.new_cache();
        let logits = model.forward(std::slice::from_ref(&ids), Some(&encoded), &mut cache)?;
        let mut next = graspmolmo_model::generation::argmax(&logits.squeeze(0)?.to_vec1::<f32>()?);
        out.prefill_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for _ in 0..new_tokens {
            let logits = model.forward(&[vec![next]], None, &mut cache)?;
            next = graspmolmo_model::generation::argmax(&logits.squeeze(0)?.to_vec1::<f32>()?);
        }
        out.decode_tokens_per_s
            .push(new_tokens as f64 / t.elapsed().as_secs_f64());
        tracing::info!(
            run,
            vision = out.vision_s[run],
            prefill = out.prefill_s[run],
            "bench run"
        );
    }
    out.peak_rss_bytes = peak_rss_bytes();
    Ok(out)
}

/// Preprocessing throughput of one image (images/s), `runs` timed repetitions after a warm-up.
pub fn bench_preprocess(
    processor: &Processor,
    image: &RgbImage,
    prompt: &str,
    runs: usize,
) -> Result<Vec<f64>> {
    processor.process(image, prompt)?;
    let mut secs = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        std::hint::black_box(processor.process(image, prompt)?);
        secs.push(t.elapsed().as_secs_f64());
    }
    Ok(secs)
}
