//! Token generation: greedy or temperature/top-p sampling with a seed, stopping on a stop token
//! (151643 `<|endoftext|>`) or after `max_new_tokens`; the image is encoded once at prefill.
//! A [`Prefix`] is a prompt's start already run through the decoder (its KV cache and last
//! logits): every task about one frame shares BOS and the image block, so their prompts are
//! answered from one prefix, each continuing a fork of its cache (docs/models.md, "Prefix reuse").

use std::time::{Duration, Instant};

use rand::{rngs::StdRng, Rng, SeedableRng};

use crate::{EncodedImage, KvCache, ModelError, Molmo, Result};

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
    /// Speculative decoding for greedy generation: drafted tokens verified several at a time
    /// in one forward pass (the same tokens as without it); `None` decodes one token a pass.
    /// Ignored under sampling.
    pub draft: Option<NgramDraft>,
}

/// Prompt-lookup drafts (n-gram speculative decoding): after each token, the longest suffix of
/// the sequence so far (`max_ngram` down to `min_ngram` tokens) is looked up, latest first, in the sequence
/// itself (prompt and answer) and then in `corpus` (answers seen before, descriptions from
/// training data), and the `max_draft` tokens that followed it there are proposed. One forward
/// pass over the proposal checks every drafted token against the model's own argmax; the
/// accepted ones and the model's next token are kept and the cache is cut back to them, so the
/// output is the one of plain greedy decoding.
#[derive(Debug, Clone, PartialEq)]
pub struct NgramDraft {
    /// The shortest suffix looked up: a single token's continuation is mostly a guess.
    pub min_ngram: usize,
    pub max_ngram: usize,
    pub max_draft: usize,
    pub corpus: std::sync::Arc<Vec<Vec<u32>>>,
}

impl Default for NgramDraft {
    /// Bigrams to trigrams, 8 tokens per draft, no corpus (the prompt and the answer only).
    /// Single-token lookups cost more than they save: on the pointer fixture's answers with the
    /// prompt as the only source they were 2% right (0.79x the tokens/s), bigrams and up 1.00x.
    fn default() -> Self {
        Self {
            min_ngram: 2,
            max_ngram: 3,
            max_draft: 8,
            corpus: Default::default(),
        }
    }
}

impl NgramDraft {
    /// The draft after `seq` (prompt and the tokens generated so far), at most `limit` tokens.
    pub fn propose(&self, seq: &[u32], limit: usize) -> Vec<u32> {
        let limit = limit.min(self.max_draft);
        if limit == 0 {
            return Vec::new();
        }
        for n in (self.min_ngram.max(1)..=self.max_ngram.min(seq.len())).rev() {
            let key = &seq[seq.len() - n..];
            // The sequence itself, its last n-gram (the key) excluded, latest match first.
            let own = &seq[..seq.len() - 1];
            let found = (0..own.len().saturating_sub(n - 1))
                .rev()
                .find(|&p| &seq[p..p + n] == key)
                .map(|p| &seq[p + n..])
                .or_else(|| {
                    self.corpus.iter().rev().find_map(|c| {
                        (0..c.len().saturating_sub(n))
                            .rev()
                            .find(|&p| &c[p..p + n] == key)
                            .map(|p| &c[p + n..])
                    })
                });
            if let Some(next) = found {
                if !next.is_empty() {
                    return next[..next.len().min(limit)].to_vec();
                }
            }
        }
        Vec::new()
    }
}

/// How speculative decoding went, in [`Generation::draft`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct DraftStats {
    /// Tokens proposed and verified.
    pub drafted: usize,
    /// Of them, the tokens the model's argmax agreed with (kept without a pass of their own).
    pub accepted: usize,
    /// Forward passes after the prompt's.
    pub passes: usize,
}

impl Default for GenerationConfig {
    /// GraspMolmo's settings: greedy, up to 256 new tokens, stop at `<|endoftext|>`.
    fn default() -> Self {
        Self {
            max_new_tokens: 256,
            sampling: Sampling::Greedy,
            stop_tokens: vec![EOS_TOKEN],
            record_logits: false,
            draft: None,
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
    /// With [`GenerationConfig::draft`] under greedy decoding: tokens drafted and accepted.
    pub draft: Option<DraftStats>,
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
    /// Checks the settings and asks `cancelled` before the first pass; false when no token is
    /// wanted (`max_new_tokens` 0: nothing to run).
    fn start(&self, cancelled: &dyn Fn() -> bool) -> Result<bool> {
        self.check()?;
        if self.max_new_tokens == 0 {
            return Ok(false);
        }
        if cancelled() {
            return Err(ModelError::Cancelled { tokens: 0 });
        }
        Ok(true)
    }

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
        if !cfg.start(cancelled)? {
            return Ok(Generation::empty());
        }
        let mut cache = self.new_cache();
        let t = Instant::now();
        let logits = self.forward(&[prompt.to_vec()], image, &mut cache)?;
        self.continue_from(prompt, cache, logits, t.elapsed(), cfg, cancelled)
    }

    /// Runs `tokens` (BOS first) through the decoder, `image` injected at its positions (all
    /// within `tokens`), for prompts that start with them: see [`Molmo::generate_after`].
    pub fn prefix(&self, tokens: &[u32], image: Option<&EncodedImage>) -> Result<Prefix> {
        self.extend(&Prefix::empty(self.new_cache()), tokens, image)
    }

    /// `prefix` followed by `tokens` (`image` injected at its positions, which count from the
    /// prefix's start and must lie within the new tokens); the prefix itself is kept as it was.
    pub fn extend(
        &self,
        prefix: &Prefix,
        tokens: &[u32],
        image: Option<&EncodedImage>,
    ) -> Result<Prefix> {
        if tokens.is_empty() {
            return Ok(prefix.clone());
        }
        let start = Instant::now();
        let mut cache = prefix.cache.clone();
        let image = image
            .map(|img| self.shifted(img, prefix.len()))
            .transpose()?;
        let last = self.forward_last(&[tokens.to_vec()], image.as_ref(), &mut cache)?;
        let mut all = prefix.tokens.clone();
        all.extend_from_slice(tokens);
        Ok(Prefix {
            tokens: all,
            cache,
            last: Some(last),
            prefill: prefix.prefill + start.elapsed(),
        })
    }

    /// The image's positions made relative to a forward pass starting at `offset`: a position
    /// before it is an error (the image belongs to the prefix).
    fn shifted(&self, image: &EncodedImage, offset: usize) -> Result<EncodedImage> {
        if offset == 0 {
            return Ok(image.clone());
        }
        let positions = image
            .positions
            .iter()
            .map(|row| {
                row.iter()
                    .map(|&p| {
                        (p as usize).checked_sub(offset).map(|p| p as u32).ok_or_else(|| {
                            ModelError::Generation(format!(
                                "an image position ({p}) lies in the {offset}-token prefix it would extend"
                            ))
                        })
                    })
                    .collect::<Result<Vec<u32>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(EncodedImage {
            features: image.features.clone(),
            positions,
        })
    }

    /// A continuation of `prefix.tokens()` + `suffix`, as [`Molmo::generate`] answers that
    /// prompt (the same tokens under greedy decoding; the logits agree to rounding, the suffix
    /// being run as its own pass), from a fork of the prefix's cache: only `suffix` is run
    /// before the first new token. `Generation::prefill` is the suffix's pass.
    pub fn generate_after(
        &self,
        prefix: &Prefix,
        suffix: &[u32],
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Generation> {
        if !cfg.start(cancelled)? {
            return Ok(Generation::empty());
        }
        let mut cache = prefix.cache.clone();
        let t = Instant::now();
        let logits = match (suffix.is_empty(), &prefix.last) {
            (true, Some(h)) => self.logits(h)?,
            (true, None) => {
                return Err(ModelError::Generation(
                    "an empty prompt: no prefix and no suffix".into(),
                ))
            }
            (false, _) => self.forward(&[suffix.to_vec()], None, &mut cache)?,
        };
        let prompt = [prefix.tokens(), suffix].concat();
        self.continue_from(&prompt, cache, logits, t.elapsed(), cfg, cancelled)
    }

    /// Several continuations of one prefix: the suffixes' common start is run once more (an
    /// extension of the prefix), then each remainder as by [`Molmo::generate_after`].
    pub fn generate_many_after(
        &self,
        prefix: &Prefix,
        suffixes: &[Vec<u32>],
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Vec<Generation>> {
        let shared = common_prefix_len(suffixes);
        let prefix = match shared {
            0 => prefix.clone(),
            n => self.extend(prefix, &suffixes[0][..n], None)?,
        };
        suffixes
            .iter()
            .map(|s| self.generate_after(&prefix, &s[shared..], cfg, cancelled))
            .collect()
    }

    /// Generation from a cache holding `prompt` and the logits of its last position.
    fn continue_from(
        &self,
        prompt: &[u32],
        mut cache: KvCache,
        mut logits: candle_core::Tensor,
        prefill: Duration,
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Generation> {
        let mut rng = match cfg.sampling {
            Sampling::TopP { seed, .. } => StdRng::seed_from_u64(seed),
            Sampling::Greedy => StdRng::seed_from_u64(0),
        };
        let draft = match cfg.sampling {
            Sampling::Greedy => cfg.draft.as_ref(),
            Sampling::TopP { .. } => None,
        };
        let mut stats = DraftStats::default();
        let mut tokens = Vec::new();
        let mut recorded = Vec::new();
        // The logits rows of a verification pass not yet used: row 0 chooses the next token.
        let mut rows: Vec<Vec<f32>> = Vec::new();
        let t = Instant::now();
        let stop = loop {
            let row: Vec<f32> = if rows.is_empty() {
                logits.squeeze(0)?.to_vec1()?
            } else {
                rows.remove(0)
            };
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
                break StopReason::StopToken;
            }
            if tokens.len() >= cfg.max_new_tokens {
                break StopReason::MaxNewTokens;
            }
            if !rows.is_empty() {
                // A drafted token the model agreed with: already in the cache.
                continue;
            }
            if cancelled() {
                return Err(ModelError::Cancelled {
                    tokens: tokens.len(),
                });
            }
            stats.passes += 1;
            let proposal = match draft {
                Some(d) => {
                    let seq = [prompt, &tokens].concat();
                    d.propose(&seq, cfg.max_new_tokens - tokens.len())
                }
                None => Vec::new(),
            };
            if proposal.is_empty() {
                logits = self.forward(&[vec![next]], None, &mut cache)?;
                continue;
            }
            // One pass over the token just chosen and the draft: row i is the model's
            // distribution after input i. Draft token i is kept while the argmax of row i
            // equals it; the cache keeps the inputs up to the last kept one.
            let base = cache.len();
            let mut input = vec![next];
            input.extend_from_slice(&proposal);
            let all = self.forward_rows(&input, &mut cache)?;
            let agreed = proposal
                .iter()
                .zip(&all)
                .take_while(|(d, r)| argmax(r) == **d)
                .count();
            stats.drafted += proposal.len();
            stats.accepted += agreed;
            cache.truncate(base + 1 + agreed)?;
            rows = all;
            rows.truncate(agreed + 1);
        };
        Ok(Generation {
            tokens,
            stop,
            prefill,
            decode: t.elapsed(),
            logits: recorded,
            draft: draft.map(|_| stats),
        })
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
    /// Two or more prompts share the run of their common start (BOS, the image block and any
    /// common text) when it holds every image position; one prompt is run in one pass.
    pub fn generate_many_until(
        &self,
        prompts: &[Vec<u32>],
        image: Option<&EncodedImage>,
        cfg: &GenerationConfig,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Vec<Generation>> {
        let shared = common_prefix_len(prompts);
        let last_image_position = image.map_or(0, |img| {
            img.positions
                .iter()
                .flatten()
                .map(|&p| p as usize + 1)
                .max()
                .unwrap_or(0)
        });
        if shared == 0 || shared < last_image_position || cfg.max_new_tokens == 0 {
            return prompts
                .iter()
                .map(|p| self.generate_until(p, image, cfg, cancelled))
                .collect();
        }
        cfg.start(cancelled)?;
        let prefix = self.prefix(&prompts[0][..shared], image)?;
        prompts
            .iter()
            .map(|p| self.generate_after(&prefix, &p[shared..], cfg, cancelled))
            .collect()
    }
}

/// Length of the start all `seqs` share; 0 for fewer than two (nothing is shared).
fn common_prefix_len(seqs: &[Vec<u32>]) -> usize {
    let [first, rest @ ..] = seqs else {
        return 0;
    };
    if rest.is_empty() {
        return 0;
    }
    rest.iter().fold(first.len(), |n, s| {
        first[..n].iter().zip(s).take_while(|(a, b)| a == b).count()
    })
}

/// A prompt's start run through the decoder ([`Molmo::prefix`]): its tokens, the KV cache after
/// them (forked by every continuation, so one prefix serves any number of prompts) and the
/// final hidden state of its last position (the logits of a prompt that ends there).
#[derive(Debug, Clone)]
pub struct Prefix {
    tokens: Vec<u32>,
    cache: KvCache,
    last: Option<candle_core::Tensor>,
    prefill: Duration,
}

impl Prefix {
    fn empty(cache: KvCache) -> Self {
        Self {
            tokens: Vec::new(),
            cache,
            last: None,
            prefill: Duration::ZERO,
        }
    }

    pub fn tokens(&self) -> &[u32] {
        &self.tokens
    }

    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// The decoder's time over the prefix's tokens.
    pub fn prefill(&self) -> Duration {
        self.prefill
    }

    /// Bytes held: the keys and values of every layer, and the last hidden state.
    pub fn bytes(&self) -> usize {
        self.cache.bytes() + self.last.as_ref().map_or(0, crate::tensor_bytes)
    }
}

impl Generation {
    fn empty() -> Self {
        Self {
            tokens: Vec::new(),
            stop: StopReason::MaxNewTokens,
            prefill: Duration::ZERO,
            decode: Duration::ZERO,
            logits: Vec::new(),
            draft: None,
        }
    }
}
