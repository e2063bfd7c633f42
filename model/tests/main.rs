//! Integration tests of graspmolmo-model: Molmo (f32 parity, weight formats, errors, the 7B tree) and Contact-GraspNet against the reference fixtures (`tests/fixtures`, or the
//! folder named by `GRASPMOLMO_FIXTURES`; the helpers are `graspmolmo-tests`').
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test -p graspmolmo-model --test integration FILE::`.

mod cgn_parity;
mod molmo_7b_tree;
mod molmo_errors;
mod molmo_formats;
mod molmo_parity;
