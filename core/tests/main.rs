//! Integration tests of graspmolmo-core: geometry conventions, point syntax, preprocessing, tokenizer against the reference fixtures (`tests/fixtures`, or the
//! folder named by `GRASPMOLMO_FIXTURES`; the helpers are `graspmolmo-tests`').
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test -p graspmolmo-core --test integration FILE::`.

mod geometry_conventions;
mod point_cases;
mod preprocess_cases;
mod preprocess_robustness;
mod tokenizer_cases;
