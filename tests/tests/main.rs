//! Cross-crate tests against the reference fixtures (`tests/fixtures`, or the folder named by
//! `GRASPMOLMO_FIXTURES`).
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test --test integration FILE::`.

mod cgn_parity;
mod datasets;
mod geometry_conventions;
mod grasp_match_cases;
mod grasp_match_properties;
mod https;
mod molmo_7b_tree;
mod molmo_errors;
mod molmo_formats;
mod molmo_parity;
mod point_cases;
mod preprocess_cases;
mod preprocess_robustness;
mod tokenizer_cases;
