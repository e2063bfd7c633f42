//! The image cache of the PixMo sets: `graspmolmo-train fetch-images` downloads every image a
//! parquet set references into `<cache>/<sha[0..2]>/<sha256>` (content-addressed, the hash
//! checked), plus `<cache>/urls/<h[0..2]>/<h>` (h = sha256 of the URL) holding the content
//! hash, for sets that give no `image_sha256`. Parallel, with retries and back-off, resumable
//! (present files are kept), atomic; failures are reported, not fatal.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use crate::{Result, TrainError};

pub use graspmolmo_data::hash::sha256_hex;

/// Where the image of content hash `sha` lives.
pub fn content_path(cache: &Path, sha: &str) -> PathBuf {
    let sha = sha.to_ascii_lowercase();
    cache.join(&sha[..2.min(sha.len())]).join(sha)
}

fn url_record(cache: &Path, url: &str) -> PathBuf {
    let h = sha256_hex(url.as_bytes());
    cache.join("urls").join(&h[..2]).join(h)
}

/// The cached file of an image, if it was fetched: by its hash when the set gives one, else by
/// the URL's record.
pub fn lookup(cache: &Path, url: &str, sha: Option<&str>) -> Option<PathBuf> {
    let sha = match sha {
        Some(s) if s.len() == 64 => s.to_string(),
        _ => std::fs::read_to_string(url_record(cache, url))
            .ok()?
            .trim()
            .to_string(),
    };
    let p = content_path(cache, &sha);
    p.is_file().then_some(p)
}

/// One image to fetch.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct ImageRef {
    pub url: String,
    pub sha256: Option<String>,
}

/// Options of a fetch.
#[derive(Debug, Clone)]
pub struct FetchOptions {
    pub jobs: usize,
    /// Tries per URL (the first included); waits 0.5 s, 1 s, 2 s, ... between them.
    pub tries: usize,
    pub timeout: Duration,
    pub progress: bool,
}

impl Default for FetchOptions {
    fn default() -> Self {
        Self {
            jobs: 8,
            tries: 3,
            timeout: Duration::from_secs(60),
            progress: true,
        }
    }
}

/// What a fetch did; `failed` maps each URL that could not be cached to why.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FetchReport {
    pub images: usize,
    pub already_cached: usize,
    pub downloaded: usize,
    pub failed: BTreeMap<String, String>,
    /// URLs whose bytes did not have the set's sha256 (also in `failed`).
    pub hash_mismatch: Vec<String>,
}

enum Outcome {
    Cached,
    Downloaded,
    Failed(String, bool),
}

fn fetch_one(
    client: &graspmolmo_weights::http::HttpClient,
    cache: &Path,
    img: &ImageRef,
    opts: &FetchOptions,
) -> Outcome {
    if lookup(cache, &img.url, img.sha256.as_deref()).is_some() {
        return Outcome::Cached;
    }
    let mut last = String::new();
    for attempt in 0..opts.tries.max(1) {
        if attempt > 0 {
            std::thread::sleep(Duration::from_millis(500 << (attempt - 1).min(6)));
        }
        let agent = match client.agent_for(&img.url, opts.timeout) {
            Ok(a) => a,
            Err(e) => return Outcome::Failed(e.to_string(), false),
        };
        let bytes = match agent.get(&img.url).call() {
            Ok(r) => {
                let mut buf = Vec::new();
                match std::io::Read::read_to_end(&mut r.into_reader(), &mut buf) {
                    Ok(_) => buf,
                    Err(e) => {
                        last = format!("reading the body: {e}");
                        continue;
                    }
                }
            }
            // A 4xx other than 408/429 will not get better by retrying.
            Err(ureq::Error::Status(code, _))
                if (400..500).contains(&code) && code != 408 && code != 429 =>
            {
                last = format!("HTTP {code}");
                break;
            }
            Err(ureq::Error::Status(code, _)) => {
                last = format!("HTTP {code}");
                continue;
            }
            Err(e) => {
                last = e.to_string();
                continue;
            }
        };
        let got = sha256_hex(&bytes);
        if let Some(want) = &img.sha256 {
            if !want.eq_ignore_ascii_case(&got) {
                return Outcome::Failed(
                    format!(
                        "sha256 {got} of the {} bytes served, the set says {want}",
                        bytes.len()
                    ),
                    true,
                );
            }
        }
        let path = content_path(cache, &got);
        let write = || -> std::io::Result<()> {
            if let Some(d) = path.parent() {
                std::fs::create_dir_all(d)?;
            }
            graspmolmo_weights::fsutil::write_atomic(&path, &bytes)
                .map_err(std::io::Error::other)?;
            if img.sha256.is_none() {
                let rec = url_record(cache, &img.url);
                if let Some(d) = rec.parent() {
                    std::fs::create_dir_all(d)?;
                }
                graspmolmo_weights::fsutil::write_atomic(&rec, got.as_bytes())
                    .map_err(std::io::Error::other)?;
            }
            Ok(())
        };
        return match write() {
            Ok(()) => Outcome::Downloaded,
            Err(e) => Outcome::Failed(format!("cannot write {}: {e}", path.display()), false),
        };
    }
    Outcome::Failed(last, false)
}

/// Downloads every image of `images` that is not cached yet.
pub fn fetch(cache: &Path, images: &[ImageRef], opts: &FetchOptions) -> Result<FetchReport> {
    std::fs::create_dir_all(cache)
        .map_err(|e| TrainError::Config(format!("cannot create {}: {e}", cache.display())))?;
    let client = graspmolmo_weights::http::HttpClient::from_env()
        .map_err(|e| TrainError::Config(e.to_string()))?;
    let bar = if opts.progress {
        indicatif::ProgressBar::new(images.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} images [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let next = AtomicUsize::new(0);
    let report = Mutex::new(FetchReport {
        images: images.len(),
        ..Default::default()
    });
    std::thread::scope(|s| {
        for _ in 0..opts.jobs.clamp(1, 256) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(img) = images.get(i) else { break };
                let outcome = fetch_one(&client, cache, img, opts);
                if let Ok(mut r) = report.lock() {
                    match outcome {
                        Outcome::Cached => r.already_cached += 1,
                        Outcome::Downloaded => r.downloaded += 1,
                        Outcome::Failed(why, mismatch) => {
                            if mismatch {
                                r.hash_mismatch.push(img.url.clone());
                            }
                            r.failed.insert(img.url.clone(), why);
                        }
                    }
                    bar.set_message(format!("{} failed", r.failed.len()));
                }
                bar.inc(1);
            });
        }
    });
    bar.finish();
    let mut r = report
        .into_inner()
        .map_err(|_| TrainError::Config("a fetch thread panicked".into()))?;
    r.hash_mismatch.sort();
    Ok(r)
}

/// Every distinct (image_url, image_sha256) of a parquet set, read one row group at a time.
pub fn images_of(dir: &Path, split: Option<&str>) -> Result<Vec<ImageRef>> {
    use graspmolmo_data::datasets::parquet::{string_at, ParquetFiles};
    let files = ParquetFiles::open(dir, split)?;
    let mut seen = std::collections::BTreeSet::new();
    for g in 0..files.n_groups() {
        let b = files.read_group(g, &["image_url"], &["image_sha256"])?;
        let (Some(url), sha) = (
            b.column_by_name("image_url"),
            b.column_by_name("image_sha256"),
        ) else {
            continue;
        };
        for i in 0..b.num_rows() {
            if let Some(u) = string_at(url.as_ref(), i) {
                let s = sha.and_then(|s| string_at(s.as_ref(), i));
                seen.insert(ImageRef {
                    url: u,
                    sha256: s.map(|s| s.to_ascii_lowercase()),
                });
            }
        }
    }
    Ok(seen.into_iter().collect())
}
