//! Training data: an [`Example`] is an image and its (prompt, target) messages; a [`Dataset`] is
//! an indexed source of them (GraspMolmo's JSONL sample files, the synthetic pointing set); the
//! [`MixtureSampler`] draws sources by weight, each source in a seeded per-epoch shuffle, from a
//! position that checkpoints save and `--resume` restores.

pub mod images;
pub mod sources;
pub mod synthetic;

use std::path::{Path, PathBuf};

use graspmolmo_data::RgbImage;
use serde::{Deserialize, Serialize};

pub use graspmolmo_data::rng::SplitMix64;

use crate::{Result, TrainError};

/// Where an example's image comes from; decoding happens when the example is used, so a bad
/// file fails that example only.
#[derive(Debug, Clone)]
pub enum ImageSource {
    Decoded(RgbImage),
    File(PathBuf),
    Encoded(Vec<u8>),
}

impl ImageSource {
    pub fn load(&self) -> Result<RgbImage> {
        Ok(match self {
            ImageSource::Decoded(i) => i.clone(),
            ImageSource::File(p) => RgbImage::open(p)?,
            ImageSource::Encoded(b) => RgbImage::decode(b)?,
        })
    }
}

/// One user prompt and the answer to learn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub prompt: String,
    pub target: String,
}

/// An image and its messages; `style` is the olmo data style (`pointing` gets the `pointing:`
/// prompt prefix with probability 0.1, as in the original data formatter).
#[derive(Debug, Clone)]
pub struct Example {
    pub image: ImageSource,
    pub messages: Vec<Message>,
    pub style: Option<String>,
}

/// An indexed source of examples.
pub trait Dataset: Send + Sync {
    fn name(&self) -> &str;
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn get(&self, index: usize) -> Result<Example>;
    /// [`get`](Self::get) with the trainer's seeded draws (template and prefix choices of the
    /// formatted sources; their state is checkpointed, so resuming draws the same).
    fn get_with(&self, index: usize, _rng: &mut SplitMix64) -> Result<Example> {
        self.get(index)
    }
}

/// The sampler's weight of each source: its `weight`, or for a source in a group the group's
/// share split by `sqrt(size)` among the group (Molmo's `RootSizeMixture`; `size` overrides
/// the length, as Molmo's `("pixmo_cap", 50000)`).
pub fn mixture_weights(cfg: &crate::config::DataConfig, lens: &[usize]) -> Result<Vec<f64>> {
    let mut root_sum: std::collections::BTreeMap<&str, f64> = Default::default();
    for (s, &n) in cfg.sources.iter().zip(lens) {
        if let Some(g) = &s.group {
            *root_sum.entry(g.as_str()).or_default() += (s.size.unwrap_or(n) as f64).sqrt();
        }
    }
    cfg.sources
        .iter()
        .zip(lens)
        .map(|(s, &n)| match &s.group {
            None => Ok(s.weight),
            Some(g) => {
                let share = cfg.groups.get(g).copied().ok_or_else(|| {
                    TrainError::Config(format!(
                        "source {:?}: group {g:?} is not in data.groups",
                        s.name
                    ))
                })?;
                let sum = root_sum.get(g.as_str()).copied().unwrap_or(0.0);
                Ok(if sum > 0.0 {
                    share * (s.size.unwrap_or(n) as f64).sqrt() / sum
                } else {
                    0.0
                })
            }
        })
        .collect()
}

/// GraspMolmo's packaged samples, one JSON object per line:
/// `{"image": "<path relative to the file>", "conversations": [{"from": "human", "value": ..},
/// {"from": "gpt", "value": ..}, ...]}` (`create_molmo_sample`'s format), style `pointing`.
#[derive(Debug)]
pub struct JsonlDataset {
    name: String,
    root: PathBuf,
    rows: Vec<(PathBuf, Vec<Message>)>,
}

#[derive(Deserialize)]
struct Turn {
    from: String,
    value: String,
}

#[derive(Deserialize)]
struct Sample {
    image: PathBuf,
    conversations: Vec<Turn>,
}

impl JsonlDataset {
    pub fn open(name: &str, path: &Path) -> Result<Self> {
        let bad = |reason: String| TrainError::Data {
            source_name: name.to_string(),
            reason: format!("{}: {reason}", path.display()),
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let root = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let mut rows = Vec::new();
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let s: Sample =
                serde_json::from_str(line).map_err(|e| bad(format!("line {}: {e}", i + 1)))?;
            let mut messages = Vec::new();
            let mut it = s.conversations.into_iter();
            while let (Some(h), Some(g)) = (it.next(), it.next()) {
                if h.from != "human" || g.from != "gpt" {
                    return Err(bad(format!(
                        "line {}: turns must alternate human, gpt",
                        i + 1
                    )));
                }
                messages.push(Message {
                    prompt: h.value,
                    target: g.value,
                });
            }
            rows.push((s.image, messages));
        }
        if rows.is_empty() {
            return Err(bad("no samples".into()));
        }
        Ok(Self {
            name: name.to_string(),
            root,
            rows,
        })
    }
}

impl Dataset for JsonlDataset {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.rows.len()
    }
    fn get(&self, index: usize) -> Result<Example> {
        let (img, messages) = &self.rows[index % self.rows.len()];
        Ok(Example {
            image: ImageSource::File(self.root.join(img)),
            messages: messages.clone(),
            style: Some("pointing".into()),
        })
    }
}

/// Where the sampler is: everything needed to continue the same sequence.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplerState {
    pub rng: SplitMix64,
    /// Examples drawn so far from each source.
    pub drawn: Vec<u64>,
    pub total: u64,
}

/// Item `pos` of a seeded permutation of `0..n`: a 4-round Feistel network on the smallest
/// even-bit domain that holds `n`, cycle-walked back into `0..n`. O(1) time and memory per
/// draw for any `n` (a shuffled copy of a 2-million-row PixMo set per draw would not be).
pub fn permuted(n: usize, pos: usize, key: u64) -> usize {
    if n <= 1 {
        return 0;
    }
    let bits = (usize::BITS - (n - 1).leading_zeros()).max(2);
    let half = bits.div_ceil(2);
    let mask = (1u64 << half) - 1;
    let round_keys: [u64; 4] = std::array::from_fn(|i| {
        SplitMix64(key ^ (i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)).next_u64()
    });
    let encrypt = |x: u64| {
        let (mut l, mut r) = (x >> half, x & mask);
        for k in round_keys {
            let f = SplitMix64(r ^ k).next_u64() & mask;
            (l, r) = (r, l ^ f);
        }
        (l << half) | r
    };
    let mut y = encrypt(pos as u64);
    // The domain has at most 4n values, so a walk takes a few steps on average; it ends because
    // the cycle through `pos` (which is below n) returns to a value below n.
    while y >= n as u64 {
        y = encrypt(y);
    }
    y as usize
}

/// Draws (source, index) pairs: the source by weight, then the next item of that source's
/// shuffled epoch (a fresh seeded shuffle per epoch).
#[derive(Debug, Clone)]
pub struct MixtureSampler {
    weights: Vec<f64>,
    lens: Vec<usize>,
    seed: u64,
    pub state: SamplerState,
}

impl MixtureSampler {
    pub fn new(weights: &[f64], lens: &[usize], seed: u64) -> Result<Self> {
        if weights.is_empty() || weights.len() != lens.len() {
            return Err(TrainError::Config(
                "the mixture needs one weight per data source".into(),
            ));
        }
        if weights.iter().any(|w| !w.is_finite() || *w < 0.0) || weights.iter().sum::<f64>() <= 0.0
        {
            return Err(TrainError::Config(format!(
                "mixture weights must be >= 0 and not all 0: {weights:?}"
            )));
        }
        if let Some(i) = lens.iter().position(|&n| n == 0) {
            return Err(TrainError::Config(format!("data source {i} is empty")));
        }
        let total: f64 = weights.iter().sum();
        Ok(Self {
            weights: weights.iter().map(|w| w / total).collect(),
            lens: lens.to_vec(),
            seed,
            state: SamplerState {
                rng: SplitMix64(seed),
                drawn: vec![0; lens.len()],
                total: 0,
            },
        })
    }

    /// The normalised weights.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    fn epoch_item(&self, source: usize, k: u64) -> usize {
        let n = self.lens[source];
        let epoch = k / n as u64;
        let pos = (k % n as u64) as usize;
        let key = self.seed
            ^ (source as u64).wrapping_mul(0xA24B_AED4_963E_E407)
            ^ epoch.wrapping_mul(0x9FB2_1C65_1E98_DF25);
        permuted(n, pos, key)
    }

    /// The next (source, index).
    pub fn draw(&mut self) -> (usize, usize) {
        let u = self.state.rng.next_f64();
        let mut acc = 0.0;
        let mut source = self.weights.len() - 1;
        for (i, w) in self.weights.iter().enumerate() {
            acc += w;
            if u < acc {
                source = i;
                break;
            }
        }
        let k = self.state.drawn[source];
        self.state.drawn[source] += 1;
        self.state.total += 1;
        (source, self.epoch_item(source, k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mixture_follows_its_weights_and_resumes_exactly() {
        let mut s = MixtureSampler::new(&[45.0, 10.0, 45.0], &[7, 5, 11], 3).unwrap();
        let first: Vec<_> = (0..500).map(|_| s.draw()).collect();
        let saved = s.state.clone();
        let after: Vec<_> = (0..100).map(|_| s.draw()).collect();
        let mut r = MixtureSampler::new(&[45.0, 10.0, 45.0], &[7, 5, 11], 3).unwrap();
        r.state = saved;
        let resumed: Vec<_> = (0..100).map(|_| r.draw()).collect();
        assert_eq!(after, resumed);
        let share = first.iter().filter(|(s, _)| *s == 1).count() as f64 / 500.0;
        assert!((share - 0.10).abs() < 0.04, "source 1 drawn {share}");
        // Each epoch of a source visits every item once.
        let items: Vec<usize> = first
            .iter()
            .filter(|(s, _)| *s == 1)
            .map(|(_, i)| *i)
            .take(5)
            .collect();
        let mut sorted = items.clone();
        sorted.sort();
        assert_eq!(sorted, vec![0, 1, 2, 3, 4]);
        assert!(MixtureSampler::new(&[1.0], &[0], 0).is_err());
        // The permutation is one: every item once, for sizes around powers of two.
        for n in [1usize, 2, 3, 4, 5, 7, 8, 9, 1000, 1023, 1024, 1025] {
            let mut seen: Vec<usize> = (0..n).map(|p| permuted(n, p, 42)).collect();
            seen.sort();
            assert_eq!(seen, (0..n).collect::<Vec<_>>(), "n = {n}");
        }
        assert_ne!(
            (0..100).map(|p| permuted(100, p, 1)).collect::<Vec<_>>(),
            (0..100).map(|p| permuted(100, p, 2)).collect::<Vec<_>>()
        );
        assert!(MixtureSampler::new(&[0.0, 0.0], &[1, 1], 0).is_err());
    }
}
