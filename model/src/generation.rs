//! Token generation: greedy or temperature/top-p sampling with a seed, stopping on a stop token
//! (151643 `<|endoftext|>`) or after `max_new_tokens`; the image is encoded once at prefill.

use std::time::{Duration, Instant};

use rand::{rngs::StdRng, Rng, SeedableRng};

use crate::{EncodedImage, ModelError, Molmo, Result};

/// `<|endoftext|>`: Molmo's EOS (also its BOS and PAD).
pub const EOS_TOKEN: u32 = 151643;

#[derive(Debug, Clone, PartialEq)]
pub enum Sampling {
    /// Argmax; the first maximum wins on ties, as in PyTorch.
    Greedy,
    /// Softmax at `temperature` restricted to the smallest set of tokens whose mass reaches `top_p`.
    TopP {
        temperature: f64,
        top_p: f64,
        seed: u64,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct GenerationConfig {
    pub max_new_tokens: usize,
    pub sampling: Sampling,
    pub stop_tokens: Vec<u32>,
    /// Keep the logits that chose each new token in [`Generation::logits`] (a vocabulary of f32
    /// per token: 0.6 MB for Molmo's 152,064; for comparing with another implementation).
    pub record_logits: bool,
}

impl Default for GenerationConfig {
    /// GraspMolmo's settings: greedy, up to 256 new tokens, stop at `<|endoftext|>`.
    fn default() -> Self {
        Self {
            max_new_tokens: 256,
            sampling: Sampling::Greedy,
            stop_tokens: vec![EOS_TOKEN],
            record_logits: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    StopToken,
    MaxNewTokens,
}

/// New tokens (a generated stop token included), why generation ended, and where the time went:
/// `prefill` is the forward pass over the prompt (the image already encoded), `decode` the rest.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    pub tokens: Vec<u32>,
    pub stop: StopReason,
    pub prefill: Duration,
    pub decode: Duration,
    /// With [`GenerationConfig::record_logits`], row `i` holds the logits `tokens[i]` was chosen
    /// from: row 0 those of the prompt's last position, row `i` those after `tokens[i - 1]`
    /// (before temperature). Empty otherwise.
    pub logits: Vec<Vec<f32>>,
}

/// Index of the first maximum; NaN never wins.
pub fn argmax(logits: &[f32]) -> u32 {
    let mut best = 0usize;
    let mut best_v = f32::NEG_INFINITY;
    for (i, &v) in logits.iter().enumerate() {
        if v > best_v {
            best = i;
            best_v = v;
        }
    }
    best as u32
}

fn sample_top_p(logits: &[f32], temperature: f64, top_p: f64, rng: &mut StdRng) -> u32 {
    let t = temperature as f32;
    let max = logits
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f32::NEG_INFINITY, f32::max);
    let mut probs: Vec<(u32, f32)> = logits
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, &v)| (i as u32, ((v - max) / t).exp()))
        .collect();
    probs.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let total: f32 = probs.iter().map(|p| p.1).sum();
    let mut kept = 0;
    let mut mass = 0.0f32;
    for (_, p) in &probs {
        kept += 1;
        mass += p / total;
        if mass as f64 >= top_p {
            break;
        }
    }
    let probs = &probs[..kept.max(1)];
    let sum: f32 = probs.iter().map(|p| p.1).sum();
    let mut r = rng.random::<f32>() * sum;
    for (id, p) in probs {
        if r < *p {
            return *id;
        }
        r -= p;
    }
    probs[probs.len() - 1].0
}

impl GenerationConfig {
    fn check(&self) -> Result<()> {
        if let Sampling::TopP {
            temperature, top_p, ..
        } = self.sampling
        {
            if !(temperature > 0.0 && temperature.is_finite()) {
                return Err(ModelError::Generation(format!(
                    "temperature must be > 0, got {temperature}"
                )));
            }
            if !(top_p > 0.0 && top_p <= 1.0) {
                return Err(ModelError::Generation(format!(
                    "top_p must be in (0, 1], got {top_p}"
                )));
            }
        }
        Ok(())
    }
}

impl Molmo {
    /// Generates a continuation of `prompt` (token ids, BOS included); `image` is injected at prefill.
    pub fn generate(
        &self,
        prompt: &[u32],
        image: Option<&EncodedImage>,
        cfg: &GenerationConfig,
    ) -> Result<Generation> {
        self.generate_until(prompt, image, cfg, &|| false)
    }

    /// [`generate`](Self::generate) that asks `cancelled` before every forward pass and stops
    /// with [`ModelError::Cancelled`] when it answers true (a service dropping abandoned work).
    pub fn generate_until(
        &self,
        prompt: &[u32],
        image: Option<&EncodedImage>,
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Generation> {
        cfg.check()?;
        let mut rng = match cfg.sampling {
            Sampling::TopP { seed, .. } => StdRng::seed_from_u64(seed),
            Sampling::Greedy => StdRng::seed_from_u64(0),
        };
        let mut cache = self.new_cache();
        let mut tokens = Vec::new();
        let mut recorded = Vec::new();
        let done = |tokens: Vec<u32>, logits, stop, prefill, decode| {
            Ok(Generation {
                tokens,
                stop,
                prefill,
                decode,
                logits,
            })
        };
        if cfg.max_new_tokens == 0 {
            return done(
                tokens,
                recorded,
                StopReason::MaxNewTokens,
                Duration::ZERO,
                Duration::ZERO,
            );
        }
        if cancelled() {
            return Err(ModelError::Cancelled { tokens: 0 });
        }
        let t = Instant::now();
        let mut logits = self.forward(&[prompt.to_vec()], image, &mut cache)?;
        let prefill = t.elapsed();
        let t = Instant::now();
        loop {
            let row: Vec<f32> = logits.squeeze(0)?.to_vec1()?;
            let next = match cfg.sampling {
                Sampling::Greedy => argmax(&row),
                Sampling::TopP {
                    temperature, top_p, ..
                } => sample_top_p(&row, temperature, top_p, &mut rng),
            };
            tokens.push(next);
            if cfg.record_logits {
                recorded.push(row);
            }
            if cfg.stop_tokens.contains(&next) {
                return done(
                    tokens,
                    recorded,
                    StopReason::StopToken,
                    prefill,
                    t.elapsed(),
                );
            }
            if tokens.len() >= cfg.max_new_tokens {
                return done(
                    tokens,
                    recorded,
                    StopReason::MaxNewTokens,
                    prefill,
                    t.elapsed(),
                );
            }
            if cancelled() {
                return Err(ModelError::Cancelled {
                    tokens: tokens.len(),
                });
            }
            logits = self.forward(&[vec![next]], None, &mut cache)?;
        }
    }

    /// Several prompts about one image: the image is encoded once by the caller (`image`) and
    /// each prompt is answered as by [`Molmo::generate`].
    pub fn generate_many(
        &self,
        prompts: &[Vec<u32>],
        image: Option<&EncodedImage>,
        cfg: &GenerationConfig,
    ) -> Result<Vec<Generation>> {
        self.generate_many_until(prompts, image, cfg, &|| false)
    }

    /// [`generate_many`](Self::generate_many) with the cancellation of [`generate_until`](Self::generate_until).
    pub fn generate_many_until(
        &self,
        prompts: &[Vec<u32>],
        image: Option<&EncodedImage>,
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Vec<Generation>> {
        prompts
            .iter()
            .map(|p| self.generate_until(p, image, cfg, cancelled))
            .collect()
    }
}
