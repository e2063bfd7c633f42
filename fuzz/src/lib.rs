//! Shared pieces of the fuzz targets (docs/fuzzing.md): a scratch folder for parsers that read
//! files, and the panic policy.
//!
//! Policy: a panic whose location is in this project's code is a bug and aborts (libFuzzer keeps
//! the input as a crash). A panic inside a third-party reader (a location under Cargo's registry,
//! e.g. the HDF5 or parquet crates) is allowed to unwind, because our code catches it at the
//! boundary and returns a typed error; if it escapes to the target, libfuzzer-sys aborts anyway,
//! so an unguarded third-party panic is still found. `GRASPMOLMO_FUZZ_VERBOSE=1` prints each
//! third-party panic (for replaying a finding).

use std::path::{Path, PathBuf};
use std::sync::Once;

static HOOK: Once = Once::new();

/// Installs the panic policy above (once per process; call it first in every target).
pub fn init() {
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let third_party = match info.location().map(|l| l.file()) {
                Some(f) if f.contains("/.cargo/registry/") => true,
                // A panic of the standard library (capacity overflow, `unwrap` on `None`)
                // belongs to its first caller outside it and outside this hook.
                Some(f) if f.starts_with("/rustc/") => {
                    let caller = first_caller();
                    if std::env::var_os("GRASPMOLMO_FUZZ_VERBOSE").is_some() {
                        eprintln!("standard-library panic called from {caller:?}");
                    }
                    caller.is_some_and(|f| f.contains("/.cargo/registry/"))
                }
                _ => false,
            };
            if !third_party {
                default(info);
                std::process::abort();
            }
            if std::env::var_os("GRASPMOLMO_FUZZ_VERBOSE").is_some() {
                eprintln!("third-party panic (unwinding to our guard): {info}");
            }
        }));
        // Keep caches the parsers write (the tar index) out of the user's home.
        std::env::set_var("GRASPMOLMO_CACHE", root().join("cache"));
    });
}

/// The source file of the innermost frame of this thread's stack that is neither the standard
/// library nor this file.
fn first_caller() -> Option<String> {
    let trace = std::backtrace::Backtrace::force_capture().to_string();
    trace
        .lines()
        .filter_map(|l| l.trim().strip_prefix("at "))
        .find(|p| !p.starts_with("/rustc/") && !p.trim_start_matches("./").starts_with(file!()))
        .map(str::to_string)
}

/// This process's scratch root (on tmpfs when there is one).
fn root() -> PathBuf {
    let base = if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    base.join(format!("graspmolmo-fuzz-{}", std::process::id()))
}

/// An empty folder `name` under the scratch root (emptied on every call).
pub fn fresh_dir(name: &str) -> PathBuf {
    let dir = root().join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("the fuzz scratch folder can be made");
    dir
}

/// The input split at its first byte: a selector (which parser) and the rest.
pub fn select(data: &[u8], n: u8) -> Option<(u8, &[u8])> {
    let (&first, rest) = data.split_first()?;
    Some((first % n, rest))
}
