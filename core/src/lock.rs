//! Folder locks: a process writing into a folder that another process must not write into at the
//! same time (a training run, the data generator's output, a quantized copy) holds
//! `<folder>/.graspmolmo.lock` for its lifetime: an exclusive advisory lock on the file (`flock`,
//! released by the kernel when the process ends, however it ends), and in the file the holder's
//! PID, host, command and start time. A second process is refused with that holder. A lock left
//! by a killed process is stale: the kernel released it, the file still names the dead holder,
//! and the next process takes it over (and says whose it was). A clean exit empties the file.
//! The file itself is never removed, so two waiting processes can never lock two different files.

use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file's name inside the locked folder.
pub const LOCK_FILE: &str = ".graspmolmo.lock";

/// Who holds (or last held) a folder's lock.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LockHolder {
    pub pid: u32,
    pub host: String,
    pub command: String,
    /// Seconds since the Unix epoch.
    pub started: u64,
}

impl std::fmt::Display for LockHolder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (PID {} on host {}, started at {} s since the epoch)",
            self.command, self.pid, self.host, self.started
        )
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{} is in use by {holder}: wait for it to finish, or use another folder", folder.display())]
    Held { folder: PathBuf, holder: LockHolder },
    #[error("{} is locked by another process (its lock file {} names no holder yet)", folder.display(), file.display())]
    HeldUnnamed { folder: PathBuf, file: PathBuf },
    #[error("cannot lock {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// A held folder lock; dropping it releases the folder.
#[derive(Debug)]
pub struct FolderLock {
    file: std::fs::File,
    path: PathBuf,
    /// The holder this lock took over from a process that ended without releasing it.
    pub took_over: Option<LockHolder>,
}

/// This machine's name (`/proc/sys/kernel/hostname`, `$HOSTNAME`, or `localhost`).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok().filter(|s| !s.is_empty()))
        .unwrap_or_else(|| "localhost".into())
}

impl FolderLock {
    /// Locks `folder` (created if missing) for `command` (what the holder runs, e.g.
    /// `graspmolmo-train`), or says who holds it.
    pub fn acquire(folder: &Path, command: &str) -> Result<Self, LockError> {
        std::fs::create_dir_all(folder).map_err(|source| LockError::Io {
            path: folder.to_path_buf(),
            source,
        })?;
        Self::lock(folder, folder.join(LOCK_FILE), command)
    }

    /// Locks `target`, a folder or file that does not exist yet (a quantized copy written
    /// elsewhere and renamed into place), through `.<name>.lock` beside it.
    pub fn acquire_beside(target: &Path, command: &str) -> Result<Self, LockError> {
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        std::fs::create_dir_all(parent).map_err(|source| LockError::Io {
            path: parent.to_path_buf(),
            source,
        })?;
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self::lock(target, parent.join(format!(".{name}.lock")), command)
    }

    fn lock(folder: &Path, path: PathBuf, command: &str) -> Result<Self, LockError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| LockError::Io { path, source }
        };
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        let mut text = String::new();
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let _ = file.read_to_string(&mut text);
                return Err(match serde_json::from_str::<LockHolder>(&text) {
                    Ok(holder) => LockError::Held {
                        folder: folder.to_path_buf(),
                        holder,
                    },
                    Err(_) => LockError::HeldUnnamed {
                        folder: folder.to_path_buf(),
                        file: path,
                    },
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
        file.read_to_string(&mut text).map_err(io(&path))?;
        let took_over = serde_json::from_str::<LockHolder>(&text).ok();
        let me = LockHolder {
            pid: std::process::id(),
            host: host_name(),
            command: command.to_string(),
            started: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        };
        let json = serde_json::to_string(&me).map_err(|e| io(&path)(std::io::Error::other(e)))?;
        (|| {
            file.set_len(0)?;
            file.rewind()?;
            file.write_all(json.as_bytes())?;
            file.sync_all()
        })()
        .map_err(io(&path))?;
        Ok(Self {
            file,
            path,
            took_over,
        })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for FolderLock {
    fn drop(&mut self) {
        // Empty: the next holder sees a clean release, not a stale lock. The flock goes with
        // the file handle.
        let _ = self.file.set_len(0);
        let _ = self.file.unlock();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_by_name_and_a_released_lock_is_clean() {
        let dir = tempfile::tempdir().unwrap();
        let a = FolderLock::acquire(dir.path(), "first").unwrap();
        assert!(a.took_over.is_none());
        let e = FolderLock::acquire(dir.path(), "second").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("in use by first")
                && msg.contains(&format!("PID {}", std::process::id()))
                && msg.contains(&host_name()),
            "{msg}"
        );
        drop(a);
        let b = FolderLock::acquire(dir.path(), "second").unwrap();
        assert!(b.took_over.is_none(), "a clean release is not stale");
    }

    #[test]
    fn a_target_not_yet_written_is_locked_beside_it() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("model-q4");
        let _a = FolderLock::acquire_beside(&target, "graspmolmo quantize").unwrap();
        assert!(!target.exists());
        let e = FolderLock::acquire_beside(&target, "graspmolmo quantize").unwrap_err();
        assert!(
            e.to_string()
                .contains("model-q4 is in use by graspmolmo quantize"),
            "{e}"
        );
    }

    #[test]
    fn a_lock_left_by_a_dead_process_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let dead = LockHolder {
            pid: 999_999,
            host: "elsewhere".into(),
            command: "graspmolmo-train".into(),
            started: 1,
        };
        // What a killed holder leaves: its record, and no flock (the kernel dropped it).
        std::fs::write(
            dir.path().join(LOCK_FILE),
            serde_json::to_string(&dead).unwrap(),
        )
        .unwrap();
        let l = FolderLock::acquire(dir.path(), "graspmolmo-train").unwrap();
        assert_eq!(l.took_over, Some(dead));
    }
}
