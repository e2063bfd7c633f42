//! Shared helpers of the cross-crate tests: where the fixtures are (`tests/fixtures`, or the folder
//! named by `GRASPMOLMO_FIXTURES`, with the layout of the reference fixture set) and JSON access.

use std::path::{Path, PathBuf};

/// The fixture root: `$GRASPMOLMO_FIXTURES` if set, else this crate's `fixtures/` folder.
pub fn fixtures_dir() -> PathBuf {
    match std::env::var_os("GRASPMOLMO_FIXTURES") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures"),
    }
}

/// A path inside the fixture root.
pub fn fixture(rel: impl AsRef<Path>) -> PathBuf {
    fixtures_dir().join(rel)
}

/// Reads a JSON file of the fixture set, panicking with the path on failure (tests only).
pub fn read_json(rel: impl AsRef<Path>) -> serde_json::Value {
    let path = fixture(rel);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

/// Maximum absolute difference of two equally long slices, relative to the reference's max-abs.
pub fn rel_max_diff(actual: &[f32], expected: &[f32]) -> (f32, f32) {
    assert_eq!(actual.len(), expected.len(), "length mismatch");
    let scale = expected
        .iter()
        .fold(0f32, |m, v| m.max(v.abs()))
        .max(f32::MIN_POSITIVE);
    let diff = actual.iter().zip(expected).fold(0f32, |m, (a, e)| {
        let d = (a - e).abs();
        if d.is_nan() {
            f32::INFINITY
        } else {
            m.max(d)
        }
    });
    (diff / scale, diff)
}

/// Asserts `actual` is within `tol` of `expected` relative to the reference's max-abs.
pub fn assert_close(what: &str, actual: &[f32], expected: &[f32], tol: f32) {
    let (rel, abs) = rel_max_diff(actual, expected);
    assert!(
        rel <= tol,
        "{what}: max |diff| {abs:e} is {rel:e} of the reference max-abs (tolerance {tol:e})"
    );
}
