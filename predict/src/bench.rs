//! Benchmarks printed as tables (`graspmolmo bench ...`): the Molmo forward on a synthetic
//! mid-size model, and preprocessing throughput. Timings are measured here, never asserted.

use std::time::Instant;

use candle_core::{DType, Device};
use graspmolmo_core::{Processor, RgbImage};
use graspmolmo_model::{Config, Molmo, WeightFormat};
use graspmolmo_weights::SyntheticBackend;

use crate::{inputs, Result};

/// A model with seeded synthetic weights for `cfg`, held as `format` says
/// ([`Molmo::new_in`]: its decoder quantized, or its matrices in bf16 under f32).
pub fn synthetic_model(
    cfg: &Config,
    format: impl Into<WeightFormat>,
    device: &Device,
) -> Result<Molmo> {
    let format = format.into();
    let vb = SyntheticBackend::new(7, 0.02).var_builder(format.dtype, device);
    Ok(Molmo::new_in(cfg, vb, format)?)
}

/// The machine's sustained read bandwidth in bytes per second: `threads` threads each summing
/// its part of a `bytes`-long buffer (far above the last-level cache), the best of `passes`
/// after one that faults the pages in. What decode's weights stream against (the roofline).
pub fn read_bandwidth(bytes: usize, threads: usize, passes: usize) -> f64 {
    let words: Vec<u64> = (0..bytes / 8).map(|i| i as u64).collect();
    let threads = threads.max(1);
    let part = words.len().div_ceil(threads).max(8);
    let mut best = 0f64;
    for pass in 0..=passes {
        let t = Instant::now();
        std::thread::scope(|s| {
            for chunk in words.chunks(part) {
                s.spawn(move || {
                    // Eight independent sums: the loop vectorizes and keeps loads in flight.
                    let mut acc = [0u64; 8];
                    let blocks = chunk.chunks_exact(8);
                    let rest = blocks.remainder();
                    for b in blocks {
                        for (a, w) in acc.iter_mut().zip(b) {
                            *a = a.wrapping_add(*w);
                        }
                    }
                    let tail = rest.iter().fold(0u64, |a, w| a.wrapping_add(*w));
                    std::hint::black_box(acc.iter().fold(tail, |a, w| a.wrapping_add(*w)));
                });
            }
        });
        let secs = t.elapsed().as_secs_f64();
        if pass > 0 {
            best = best.max((words.len() * 8) as f64 / secs);
        }
    }
    best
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

/// Per-run timings of the model benchmark. Each stage is timed alone, so that it can be put
/// beside the same stage of the reference: `prefill_s` is the decoder over the prompt with the
/// image features already computed (no vision), `first_token_s` is the whole way from the image
/// to the first token (preprocessing, vision, prefill, argmax), which is what the reference's
/// `generate(max_new_tokens=1)` measures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    pub seq_len: usize,
    pub crops: usize,
    pub new_tokens: usize,
    pub preprocess_s: Vec<f64>,
    pub vision_s: Vec<f64>,
    pub prefill_s: Vec<f64>,
    pub first_token_s: Vec<f64>,
    pub decode_tokens_per_s: Vec<f64>,
    /// The decoder over BOS and the image block alone (the prefix every task on a frame shares).
    pub prefix_s: Vec<f64>,
    /// Another task on the same frame, from its prompt text to its first token, the prefix
    /// reused (tokenizing the user turn, the decoder over it, argmax).
    pub next_task_first_token_s: Vec<f64>,
    pub load_s: f64,
    pub peak_rss_bytes: Option<u64>,
    /// Bytes one decode step reads: the decoder's weights in their stored form and the KV
    /// cache at the first decoded position.
    pub decode_bytes_per_token: u64,
    /// The machine's read bandwidth measured before the model was built ([`read_bandwidth`]),
    /// when the caller measured it.
    pub bandwidth_bytes_per_s: Option<f64>,
    /// Decode's bytes per second (bytes per token x median tokens/s) as a share of it.
    pub decode_roofline_fraction: Option<f64>,
    /// The kernels bf16 products took (`candle` or `onednn`).
    pub bf16_kernels: graspmolmo_model::Bf16Kernels,
}

/// Preprocessing, vision encoding, prefill (decoder over the prompt with the image features
/// added) and cached decoding of `new_tokens` greedy tokens, `runs` times; then the prefix of
/// the frame (BOS and the image block) and `next_prompt` answered from it to its first token.
#[allow(clippy::too_many_arguments)]
pub fn bench_model(
    model: &Molmo,
    processor: &Processor,
    image: &RgbImage,
    prompt: &str,
    next_prompt: &str,
    new_tokens: usize,
    runs: usize,
    load_s: f64,
) -> Result<ModelBench> {
    let mut out = ModelBench {
        seq_len: 0,
        crops: 0,
        new_tokens,
        preprocess_s: vec![],
        vision_s: vec![],
        prefill_s: vec![],
        first_token_s: vec![],
        decode_tokens_per_s: vec![],
        prefix_s: vec![],
        next_task_first_token_s: vec![],
        load_s,
        peak_rss_bytes: None,
        decode_bytes_per_token: 0,
        bandwidth_bytes_per_s: None,
        decode_roofline_fraction: None,
        bf16_kernels: graspmolmo_model::bf16_kernels(),
    };
    for run in 0..runs {
        let start = Instant::now();
        let prepared = processor.process(image, prompt)?;
        let img = inputs::image_inputs(&prepared, model.device())?;
        out.preprocess_s.push(start.elapsed().as_secs_f64());
        (out.seq_len, out.crops) = (prepared.input_ids.len(), prepared.n_crops);
        let t = Instant::now();
        let encoded = model.encode_image(&img)?;
        out.vision_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let mut cache = model.new_cache();
        let logits = model.forward(
            std::slice::from_ref(&prepared.input_ids),
            Some(&encoded),
            &mut cache,
        )?;
        let mut next = graspmolmo_model::generation::argmax(&logits.squeeze(0)?.to_vec1::<f32>()?);
        out.prefill_s.push(t.elapsed().as_secs_f64());
        out.first_token_s.push(start.elapsed().as_secs_f64());
        out.decode_bytes_per_token = (model.decode_weight_bytes() + cache.bytes()) as u64;
        let t = Instant::now();
        for _ in 0..new_tokens {
            let logits = model.forward(&[vec![next]], None, &mut cache)?;
            next = graspmolmo_model::generation::argmax(&logits.squeeze(0)?.to_vec1::<f32>()?);
        }
        out.decode_tokens_per_s
            .push(new_tokens as f64 / t.elapsed().as_secs_f64());
        let t = Instant::now();
        let n = prepared.image_prefix_len(&processor.tokenizer.special());
        let prefix = model.prefix(&prepared.input_ids[..n], Some(&encoded))?;
        out.prefix_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let suffix = processor.user_turn(next_prompt)?;
        let one = graspmolmo_model::GenerationConfig {
            max_new_tokens: 1,
            ..Default::default()
        };
        std::hint::black_box(model.generate_after(&prefix, &suffix, &one, &|| false)?);
        out.next_task_first_token_s.push(t.elapsed().as_secs_f64());
        tracing::info!(
            run,
            vision = out.vision_s[run],
            prefill = out.prefill_s[run],
            first_token = out.first_token_s[run],
            next_task_first_token = out.next_task_first_token_s[run],
            "bench run"
        );
    }
    out.peak_rss_bytes = graspmolmo_model::peak_rss_bytes();
    Ok(out)
}

impl ModelBench {
    /// Puts decode beside the measured bandwidth: the roofline's share it reaches.
    pub fn with_bandwidth(mut self, bytes_per_s: f64) -> Self {
        self.bandwidth_bytes_per_s = Some(bytes_per_s);
        let tokens_per_s = median(&self.decode_tokens_per_s);
        self.decode_roofline_fraction = (bytes_per_s > 0.0 && tokens_per_s.is_finite())
            .then(|| self.decode_bytes_per_token as f64 * tokens_per_s / bytes_per_s);
        self
    }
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

/// A synthetic depth scene (a tilted table with bumps) and `k` grasps placed on its surface.
pub fn synthetic_scene(
    width: usize,
    height: usize,
    k: usize,
    seed: u64,
) -> (
    graspmolmo_core::PointCloud,
    graspmolmo_core::Intrinsics,
    Vec<graspmolmo_core::CameraFromGrasp>,
) {
    use graspmolmo_core::{CameraFromGrasp, DepthImage, Intrinsics};
    let intr = Intrinsics::new(600.0, 600.0, width as f64 / 2.0, height as f64 / 2.0)
        .expect("valid intrinsics");
    let data = (0..height)
        .flat_map(|v| {
            (0..width).map(move |u| {
                let (x, y) = (u as f32 / width as f32, v as f32 / height as f32);
                0.7 + 0.25 * y + 0.03 * (12.0 * x).sin() * (9.0 * y).cos()
            })
        })
        .collect();
    let depth = DepthImage {
        width,
        height,
        data,
    };
    let cloud = depth.to_cloud(&intr);
    let mut state = seed | 1;
    let mut rand = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let grasps = (0..k)
        .map(|_| {
            let p = cloud.points[(rand() * cloud.len() as f64) as usize % cloud.len()];
            // Approach roughly along the view ray, tilted a little; closing axis random about it.
            let mut z = [
                p[0] + 0.2 * (rand() - 0.5),
                p[1] + 0.2 * (rand() - 0.5),
                p[2],
            ];
            let n = (z[0] * z[0] + z[1] * z[1] + z[2] * z[2]).sqrt();
            z = z.map(|c| c / n);
            let a = rand() * std::f64::consts::TAU;
            let helper = if z[0].abs() < 0.9 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            };
            let cross = |a: [f64; 3], b: [f64; 3]| {
                [
                    a[1] * b[2] - a[2] * b[1],
                    a[2] * b[0] - a[0] * b[2],
                    a[0] * b[1] - a[1] * b[0],
                ]
            };
            let norm = |v: [f64; 3]| {
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                v.map(|c| c / n)
            };
            let x0 = norm(cross(helper, z));
            let y0 = cross(z, x0);
            let x = norm([0, 1, 2].map(|i| a.cos() * x0[i] + a.sin() * y0[i]));
            let y = cross(z, x);
            let depth_in = 0.089 + 0.03 * (rand() - 0.5);
            let t = [0, 1, 2].map(|i| p[i] - depth_in * z[i]);
            CameraFromGrasp::from_parts(
                [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]],
                t,
            )
        })
        .collect();
    (cloud, intr, grasps)
}

/// A model folder with seeded synthetic weights for `cfg_json` in `dtype`: config, tokenizer and
/// preprocessor files, and one `model.safetensors` written one tensor at a time (a 7B model
/// never needs its weights in memory), atomically.
pub fn write_synthetic_model(
    cfg_json: &str,
    tokenizer_dir: &std::path::Path,
    out: &std::path::Path,
    dtype: DType,
) -> Result<()> {
    let cfg = Config::from_json(cfg_json)?;
    let st_dtype = match dtype {
        DType::F32 => safetensors::Dtype::F32,
        DType::BF16 => safetensors::Dtype::BF16,
        DType::F16 => safetensors::Dtype::F16,
        other => {
            return Err(crate::InferError::Argument {
                what: "dtype",
                why: format!("synthetic weights are written in f32, bf16 or f16, not {other:?}"),
            })
        }
    };
    std::fs::create_dir_all(out).map_err(|e| crate::InferError::Argument {
        what: "out",
        why: format!("cannot create {}: {e}", out.display()),
    })?;
    let backend = SyntheticBackend::new(7, 0.02);
    let tensors: Vec<_> = graspmolmo_model::loading::expected_tensors(&cfg)?
        .into_iter()
        .map(|spec| {
            let view = SyntheticTensor {
                backend: &backend,
                name: spec.name.clone(),
                shape: spec.shape,
                dtype,
                st_dtype,
            };
            (spec.name, view)
        })
        .collect();
    let path = out.join("model.safetensors");
    safetensors::serialize_to_file(tensors, None, &path).map_err(|e| {
        crate::InferError::Argument {
            what: "out",
            why: format!("cannot write {}: {e}", path.display()),
        }
    })?;
    // The writer's temp file is private (0600); a model folder is shared like any other file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644));
    }
    graspmolmo_weights::fsutil::write_atomic(&out.join("config.json"), cfg_json.as_bytes())?;
    for f in ["tokenizer.json", "preprocessor_config.json"] {
        let src = tokenizer_dir.join(f);
        if src.is_file() {
            std::fs::copy(&src, out.join(f)).map_err(|e| crate::InferError::Argument {
                what: "tokenizer",
                why: format!("{}: {e}", src.display()),
            })?;
        }
    }
    Ok(())
}

/// One synthetic tensor, made only when the safetensors writer asks for its bytes.
struct SyntheticTensor<'a> {
    backend: &'a SyntheticBackend,
    name: String,
    shape: Vec<usize>,
    dtype: DType,
    st_dtype: safetensors::Dtype,
}

impl safetensors::View for SyntheticTensor<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.st_dtype
    }

    fn shape(&self) -> &[usize] {
        &self.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        let n = self.shape.iter().product();
        let values = self.backend.values(&self.name, n);
        // The same rounding as candle's `to_dtype` (round to nearest even).
        std::borrow::Cow::Owned(match self.dtype {
            DType::BF16 => to_bytes(&values, |v| half::bf16::from_f32(v).to_le_bytes()),
            DType::F16 => to_bytes(&values, |v| half::f16::from_f32(v).to_le_bytes()),
            _ => to_bytes(&values, f32::to_le_bytes),
        })
    }

    fn data_len(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size_in_bytes()
    }
}

/// Little-endian bytes of `values` in a storage format.
fn to_bytes<const N: usize>(values: &[f32], le: impl Fn(f32) -> [u8; N]) -> Vec<u8> {
    values.iter().flat_map(|&v| le(v)).collect()
}

/// The sample scene's camera-frame cloud cut to `points` random points (seeded), and its
/// world-from-camera pose: a realistic tabletop input for the proposer benchmark.
pub fn synthetic_tabletop(
    points: usize,
    seed: u64,
) -> (
    graspmolmo_core::PointCloud,
    graspmolmo_core::WorldFromCamera,
) {
    use rand::SeedableRng;
    let scene = graspmolmo_core::sample_scene::generate();
    let (k, pose) = graspmolmo_core::sample_scene::camera();
    let full = scene.depth().to_cloud(&k);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n = points.min(full.len());
    let idx = rand::seq::index::sample(&mut rng, full.len(), n);
    let cloud = graspmolmo_core::PointCloud {
        points: idx.iter().map(|i| full.points[i]).collect(),
        pixels: idx.iter().map(|i| full.pixels[i]).collect(),
    };
    (cloud, pose)
}
