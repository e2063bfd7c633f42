//! Cross-crate tests (the dataset readers with the matcher) against the reference fixtures
//! (`tests/fixtures`, or the folder named by `GRASPMOLMO_FIXTURES`); each crate's own tests are
//! in its `tests/` folder.
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test --test integration FILE::`.

mod datasets;
