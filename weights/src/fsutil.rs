//! Atomic file writes (the implementation is `graspmolmo_core::fsutil`; here with the weights'
//! error type) and downloads streamed the same way, with a progress bar and a sha256 check.

use std::io::Write;
use std::path::Path;

use crate::{Result, WeightsError};

/// Writes `bytes` to `path` atomically (temp file in the same folder + fsync + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    graspmolmo_core::fsutil::write_atomic(path, bytes).map_err(|source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `path` atomically through `fill`, which gets a buffered writer on a temp file beside it
/// and the temp file's path (for its errors); the file is fsynced and renamed into place only
/// when `fill` succeeds, and removed otherwise.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::io::BufWriter<std::fs::File>, &Path) -> Result<()>,
) -> Result<()> {
    let tmp = graspmolmo_core::fsutil::temp_beside(path).map_err(|source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let result = (|| -> Result<()> {
        let io = |source| WeightsError::Io {
            path: tmp.clone(),
            source,
        };
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
        fill(&mut w, &tmp)?;
        let file = w.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        })
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Streams `reader` into `path` atomically, with a progress bar on stderr labelled `label`
/// (`len` bytes expected when known). With `sha256`, the content must hash to it (lower-case
/// hex) or nothing is written. Returns the number of bytes written.
pub fn download_to(
    mut reader: impl std::io::Read,
    path: &Path,
    len: Option<u64>,
    label: &str,
    sha256: Option<&str>,
) -> Result<u64> {
    use sha2::Digest;
    let io = |source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = graspmolmo_core::fsutil::temp_beside(path).map_err(io)?;
    let bar = indicatif::ProgressBar::new(len.unwrap_or(0));
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} {bar:40} {bytes}/{total_bytes} ({bytes_per_sec}, {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("downloading {label}"));
    let mut hasher = sha2::Sha256::new();
    let result = (|| -> std::io::Result<u64> {
        let mut out = std::fs::File::create(&tmp)?;
        let mut buf = vec![0u8; 1 << 16];
        let mut total = 0u64;
        loop {
            let n = reader.read(&mut buf)?;
            if n == 0 {
                break;
            }
            out.write_all(&buf[..n])?;
            hasher.update(&buf[..n]);
            total += n as u64;
            bar.inc(n as u64);
        }
        out.sync_all()?;
        Ok(total)
    })();
    bar.finish_and_clear();
    let total = match result {
        Ok(t) => t,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(io(e));
        }
    };
    if let Some(want) = len.filter(|&l| l != total) {
        let _ = std::fs::remove_file(&tmp);
        return Err(WeightsError::Fetch {
            what: label.to_string(),
            reason: format!("the connection closed after {total} of {want} bytes"),
        });
    }
    if let Some(want) = sha256 {
        let found = graspmolmo_core::hash::hex(&hasher.finalize());
        if found != want {
            let _ = std::fs::remove_file(&tmp);
            return Err(WeightsError::Checksum {
                path: path.to_path_buf(),
                expected: want.to_string(),
                found,
            });
        }
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A body that arrives in small pieces, so that concurrent downloads overlap.
    struct Slow<'a> {
        data: &'a [u8],
        at: usize,
    }

    impl std::io::Read for Slow<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            std::thread::sleep(std::time::Duration::from_millis(1));
            let n = buf.len().min(4096).min(self.data.len() - self.at);
            buf[..n].copy_from_slice(&self.data[self.at..self.at + n]);
            self.at += n;
            Ok(n)
        }
    }

    /// Eight downloads of one file into one cache path at once, and a ninth whose bytes are
    /// corrupt: one complete, verified file is left, and no temporary file.
    #[test]
    fn concurrent_downloads_of_one_file_leave_one_verified_copy() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("model.safetensors");
        let good: Vec<u8> = (0..200_000u32).map(|i| (i * 7 % 251) as u8).collect();
        let mut bad = good.clone();
        bad[100_000] ^= 1;
        let sha = graspmolmo_core::hash::sha256_hex(&good);
        let results: Vec<Result<u64>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..9)
                .map(|i| {
                    let (target, sha) = (&target, &sha);
                    let body = if i == 4 { &bad } else { &good };
                    s.spawn(move || {
                        download_to(
                            Slow { data: body, at: 0 },
                            target,
                            Some(body.len() as u64),
                            "test",
                            Some(sha),
                        )
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (i, r) in results.iter().enumerate() {
            match (i, r) {
                (4, Err(WeightsError::Checksum { .. })) => {}
                (4, other) => panic!("the corrupt download gave {other:?}"),
                (_, Ok(n)) => assert_eq!(*n, good.len() as u64),
                (_, Err(e)) => panic!("download {i} failed: {e}"),
            }
        }
        assert_eq!(std::fs::read(&target).unwrap(), good);
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(left, vec!["model.safetensors".to_string()], "{left:?}");
    }
}
