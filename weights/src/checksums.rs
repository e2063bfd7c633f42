//! A model folder's own checksums: `checksums.json` lists the sha256 of each of its files, as
//! the trainer writes it into every checkpoint. Loading a folder that has one checks every file
//! it lists first, so a flipped byte or a truncated copy is found by name before any tensor is
//! read; folders without one (Hugging Face snapshots, whose files the hub's own hashes cover)
//! load as before.

use std::collections::BTreeMap;
use std::path::Path;

use graspmolmo_core::hash::sha256_file;

use crate::WeightsError;

/// The file, inside the model folder.
pub const CHECKSUMS_FILE: &str = "checksums.json";

/// `checksums.json`: file name (relative to the folder) to sha256 in hex.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Checksums {
    pub sha256: BTreeMap<String, String>,
}

fn read_err(path: &Path) -> impl FnOnce(std::io::Error) -> WeightsError + '_ {
    move |source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Hashes every regular file of `dir` (but `checksums.json` itself) and writes `checksums.json`
/// atomically; returns what it wrote.
pub fn write(dir: &Path) -> Result<Checksums, WeightsError> {
    let mut sums = Checksums::default();
    for e in std::fs::read_dir(dir).map_err(read_err(dir))? {
        let e = e.map_err(read_err(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name == CHECKSUMS_FILE || !e.file_type().map_err(read_err(dir))?.is_file() {
            continue;
        }
        let path = e.path();
        let hash = sha256_file(&path).map_err(read_err(&path))?;
        sums.sha256.insert(name, hash);
    }
    let path = dir.join(CHECKSUMS_FILE);
    let json = serde_json::to_vec_pretty(&sums).map_err(|e| WeightsError::Io {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    crate::fsutil::write_atomic(&path, &json)?;
    Ok(sums)
}

/// Checks `dir`'s files against its `checksums.json`: `Ok(false)` when it has none, `Ok(true)`
/// when every listed file is there with its recorded sha256, else an error naming the first
/// file that differs or is missing.
pub fn verify(dir: &Path) -> Result<bool, WeightsError> {
    let path = dir.join(CHECKSUMS_FILE);
    if !path.is_file() {
        return Ok(false);
    }
    let text = std::fs::read_to_string(&path).map_err(read_err(&path))?;
    let sums: Checksums = serde_json::from_str(&text).map_err(|e| WeightsError::Io {
        path: path.clone(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })?;
    for (name, expected) in &sums.sha256 {
        let file = dir.join(name);
        let found = sha256_file(&file).map_err(read_err(&file))?;
        if &found != expected {
            return Err(WeightsError::Checksum {
                path: file,
                expected: expected.clone(),
                found,
            });
        }
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flipped_byte_is_found_by_name_and_a_folder_without_checksums_passes() {
        let dir = tempfile::tempdir().unwrap();
        assert!(!verify(dir.path()).unwrap());
        std::fs::write(dir.path().join("config.json"), b"{}").unwrap();
        std::fs::write(dir.path().join("model.safetensors"), [7u8; 4096]).unwrap();
        let sums = write(dir.path()).unwrap();
        assert_eq!(sums.sha256.len(), 2);
        assert!(verify(dir.path()).unwrap());
        let mut bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
        bytes[1234] ^= 0x10;
        std::fs::write(dir.path().join("model.safetensors"), bytes).unwrap();
        let e = verify(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("model.safetensors") && e.contains("sha256 is"),
            "{e}"
        );
        std::fs::remove_file(dir.path().join("model.safetensors")).unwrap();
        let e = verify(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("cannot read") && e.contains("model.safetensors"),
            "{e}"
        );
    }
}
