//! Where each member of a set of tar shards lives: a one-time scan of the headers (seeking over
//! the contents) maps member base names to (tar, byte range), so a member is then read with one
//! seek. The map is cached as JSON, written atomically beside the data, or in graspmolmo's cache
//! folder when the data folder is read-only; it is rebuilt when any tar's size or mtime changes.

use std::collections::HashMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{DataError, Result};

/// Name of the cache file beside the data.
pub const INDEX_FILE: &str = ".graspmolmo-tar-index.json";

/// One member: its tar (relative to the root), and the byte range of its content there.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TarMember {
    pub tar: PathBuf,
    pub offset: u64,
    pub size: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct TarStamp {
    path: PathBuf,
    size: u64,
    mtime_ns: u128,
}

#[derive(Debug, Serialize, Deserialize)]
struct CacheFile {
    version: u32,
    tars: Vec<TarStamp>,
    members: HashMap<String, TarMember>,
}

/// The members of every `*.tar` under the given folders of a root.
#[derive(Debug, Clone)]
pub struct TarIndex {
    root: PathBuf,
    members: HashMap<String, TarMember>,
    /// Where the index was read from or written to (`None` when it could not be written).
    pub cache_path: Option<PathBuf>,
}

fn stamps(root: &Path, dirs: &[&str]) -> Result<Vec<TarStamp>> {
    let mut out = Vec::new();
    for d in dirs {
        let dir = root.join(d);
        if !dir.is_dir() {
            continue;
        }
        let entries = std::fs::read_dir(&dir).map_err(|e| DataError::Read {
            path: dir.clone(),
            reason: e.to_string(),
        })?;
        for e in entries.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "tar") && p.is_file() {
                let meta = e.metadata().map_err(|err| DataError::Read {
                    path: p.clone(),
                    reason: err.to_string(),
                })?;
                let mtime_ns = meta
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .map_or(0, |d| d.as_nanos());
                out.push(TarStamp {
                    path: Path::new(d).join(e.file_name()),
                    size: meta.len(),
                    mtime_ns,
                });
            }
        }
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

/// The cache file for a root that cannot hold it: `<cache>/datasets/<hash of the path>.json`.
fn fallback_cache(root: &Path) -> PathBuf {
    use std::hash::{Hash, Hasher};
    let canon = std::fs::canonicalize(root).unwrap_or_else(|_| root.to_path_buf());
    let mut h = std::collections::hash_map::DefaultHasher::new();
    canon.hash(&mut h);
    crate::fsutil::cache_root()
        .join("datasets")
        .join(format!("tar-index-{:016x}.json", h.finish()))
}

/// Every member of one tar, as (base name, member); `Err` names the tar.
fn scan_tar(root: &Path, rel: &Path) -> Result<Vec<(String, TarMember)>> {
    let path = root.join(rel);
    let bad = |reason: String| DataError::Dataset {
        path: path.clone(),
        reason,
    };
    let file = std::fs::File::open(&path).map_err(|e| DataError::Read {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    let mut archive = tar::Archive::new(file);
    let mut out = Vec::new();
    let entries = archive
        .entries_with_seek()
        .map_err(|e| bad(format!("not a tar archive: {e}")))?;
    for entry in entries {
        let entry = entry.map_err(|e| bad(format!("not a tar archive (or truncated): {e}")))?;
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let name = entry
            .path()
            .map_err(|e| bad(format!("a member has a bad name: {e}")))?
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if name.is_empty() {
            continue;
        }
        out.push((
            name,
            TarMember {
                tar: rel.to_path_buf(),
                offset: entry.raw_file_position(),
                size: entry.size(),
            },
        ));
    }
    Ok(out)
}

impl TarIndex {
    /// The index of every `*.tar` directly under `dirs` of `root`: the cached one when it matches
    /// the tars on disk, else a fresh scan (then cached). Duplicate member names keep the first
    /// tar in path order and are logged.
    pub fn open(root: &Path, dirs: &[&str]) -> Result<Self> {
        let now = stamps(root, dirs)?;
        let beside = root.join(INDEX_FILE);
        let fallback = fallback_cache(root);
        for candidate in [&beside, &fallback] {
            if let Ok(text) = std::fs::read_to_string(candidate) {
                if let Ok(c) = serde_json::from_str::<CacheFile>(&text) {
                    if c.version == 1 && c.tars == now {
                        return Ok(Self {
                            root: root.to_path_buf(),
                            members: c.members,
                            cache_path: Some(candidate.clone()),
                        });
                    }
                }
            }
        }
        let mut members = HashMap::new();
        for stamp in &now {
            tracing::info!("indexing {}", root.join(&stamp.path).display());
            for (name, m) in scan_tar(root, &stamp.path)? {
                if let Some(prev) = members.get(&name) {
                    let prev: &TarMember = prev;
                    tracing::warn!(
                        "{name} is in both {} and {}; using the first",
                        prev.tar.display(),
                        m.tar.display()
                    );
                    continue;
                }
                members.insert(name, m);
            }
        }
        let cache = CacheFile {
            version: 1,
            tars: now,
            members,
        };
        let json = serde_json::to_vec(&cache).map_err(|e| DataError::Dataset {
            path: beside.clone(),
            reason: e.to_string(),
        })?;
        let mut cache_path = None;
        for candidate in [&beside, &fallback] {
            if let Some(dir) = candidate.parent() {
                let _ = std::fs::create_dir_all(dir);
            }
            if crate::fsutil::write_atomic(candidate, &json).is_ok() {
                cache_path = Some(candidate.clone());
                break;
            }
        }
        if cache_path.is_none() {
            tracing::warn!(
                "cannot write the tar index beside the data or to {}; it will be rebuilt next time",
                fallback.display()
            );
        }
        Ok(Self {
            root: root.to_path_buf(),
            members: cache.members,
            cache_path,
        })
    }

    pub fn get(&self, name: &str) -> Option<&TarMember> {
        self.members.get(name)
    }

    /// Every member, in no particular order.
    pub fn members(&self) -> impl Iterator<Item = (&str, &TarMember)> {
        self.members.iter().map(|(n, m)| (n.as_str(), m))
    }

    pub fn len(&self) -> usize {
        self.members.len()
    }

    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// The content of a member (one seek and one read).
    pub fn read(&self, m: &TarMember) -> std::io::Result<Vec<u8>> {
        let mut f = std::fs::File::open(self.root.join(&m.tar))?;
        // The size comes from a tar header (or the cached index): check it against the file
        // before allocating for it, so a corrupt header is an error, not a huge allocation.
        let len = f.metadata()?.len();
        let available = len.saturating_sub(m.offset);
        if m.size > available {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!(
                    "the tar ends {available} bytes into a {}-byte member",
                    m.size
                ),
            ));
        }
        f.seek(SeekFrom::Start(m.offset))?;
        let mut buf = Vec::with_capacity(m.size as usize);
        f.take(m.size).read_to_end(&mut buf)?;
        if (buf.len() as u64) < m.size {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!(
                    "the tar ends {} bytes into a {}-byte member",
                    buf.len(),
                    m.size
                ),
            ));
        }
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_member_larger_than_its_tar_is_an_error_before_any_allocation() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("shards")).unwrap();
        let mut b = tar::Builder::new(Vec::new());
        let mut h = tar::Header::new_ustar();
        h.set_size(5);
        h.set_cksum();
        b.append_data(&mut h, "a.txt", &b"hello"[..]).unwrap();
        std::fs::write(root.join("shards/s.tar"), b.into_inner().unwrap()).unwrap();
        let index = TarIndex::open(root, &["shards"]).unwrap();
        let m = index.get("a.txt").unwrap().clone();
        assert_eq!(index.read(&m).unwrap(), b"hello");
        assert_eq!(index.members().count(), 1);
        // A header (or a stale cached index) claiming 1 TiB: refused by the file's length.
        let huge = TarMember { size: 1 << 40, ..m };
        let e = index.read(&huge).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::UnexpectedEof);
        assert!(e.to_string().contains("1099511627776-byte member"), "{e}");
    }
}
