//! Integration tests of graspmolmo-predict: the grasp matcher (reference cases and properties) against the reference fixtures (`tests/fixtures`, or the
//! folder named by `GRASPMOLMO_FIXTURES`; the helpers are `graspmolmo-tests`').
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test -p graspmolmo-predict --test integration FILE::`.

mod grasp_match_cases;
mod grasp_match_properties;
