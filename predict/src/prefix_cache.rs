//! Prefix reuse across calls (docs/models.md, "Prefix reuse"): the decoder's run over BOS and a
//! frame's image block, kept for the next tasks about the same frame (a service asked twice
//! about one frame, a ROS node answering several tasks per frame, an evaluation's rows that share
//! a view), so that they skip the vision encoding and that part of the prefill. Keyed by the
//! frame's pixels (sha256 of its size and RGB bytes), bounded in bytes, the least recently used
//! entry leaving first.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use graspmolmo_core::RgbImage;
use graspmolmo_model::Prefix;

/// A frame's prefix and the size of the image its points are relative to.
#[derive(Debug)]
pub struct FramePrefix {
    pub prefix: Prefix,
    pub image_size: (usize, usize),
}

/// The frame key: sha256 of width, height and the RGB bytes.
pub type FrameKey = [u8; 32];

#[derive(Debug)]
struct Entry {
    key: FrameKey,
    value: Arc<FramePrefix>,
    bytes: usize,
}

/// What the cache holds and how it served (the service's metrics).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PrefixCacheStats {
    pub entries: usize,
    pub bytes: usize,
    pub budget_bytes: usize,
    pub hits: u64,
    pub misses: u64,
}

/// Frames' prefixes, at most `budget` bytes of keys and values in all (0: nothing is kept).
#[derive(Debug)]
pub struct PrefixCache {
    budget: usize,
    /// Least recently used first.
    entries: Mutex<Vec<Entry>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl Default for PrefixCache {
    fn default() -> Self {
        Self::new(Self::DEFAULT_BYTES)
    }
}

impl PrefixCache {
    /// 256 MiB: a few frames of the 7B (about 57 KB per prefix token in bf16, 115 KB in f32,
    /// and 600-1,200 tokens in an image block).
    pub const DEFAULT_BYTES: usize = 256 << 20;

    pub fn new(budget_bytes: usize) -> Self {
        Self {
            budget: budget_bytes,
            entries: Mutex::new(Vec::new()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    pub fn key(rgb: &RgbImage) -> FrameKey {
        graspmolmo_core::hash::sha256_of(&[
            &(rgb.width as u64).to_le_bytes(),
            &(rgb.height as u64).to_le_bytes(),
            &rgb.data,
        ])
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Entry>> {
        // A panic elsewhere while holding the lock leaves the list whole (every change is one
        // push or remove), so the entries stay usable.
        self.entries.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The frame's prefix, marked as used most recently; counts a hit or a miss.
    pub fn get(&self, key: &FrameKey) -> Option<Arc<FramePrefix>> {
        let mut entries = self.lock();
        match entries.iter().position(|e| &e.key == key) {
            Some(i) => {
                let e = entries.remove(i);
                let value = e.value.clone();
                entries.push(e);
                self.hits.fetch_add(1, Ordering::Relaxed);
                Some(value)
            }
            None => {
                self.misses.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Keeps `value` for `key` (replacing one there), then drops the least recently used entries
    /// until the budget holds; a prefix larger than the budget is returned but not kept.
    pub fn insert(&self, key: FrameKey, value: FramePrefix) -> Arc<FramePrefix> {
        let bytes = value.prefix.bytes();
        let value = Arc::new(value);
        if bytes > self.budget {
            return value;
        }
        let mut entries = self.lock();
        entries.retain(|e| e.key != key);
        let mut held: usize = entries.iter().map(|e| e.bytes).sum();
        while held + bytes > self.budget && !entries.is_empty() {
            held -= entries.remove(0).bytes;
        }
        entries.push(Entry {
            key,
            value: value.clone(),
            bytes,
        });
        value
    }

    pub fn stats(&self) -> PrefixCacheStats {
        let entries = self.lock();
        PrefixCacheStats {
            entries: entries.len(),
            bytes: entries.iter().map(|e| e.bytes).sum(),
            budget_bytes: self.budget,
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
        }
    }
}
