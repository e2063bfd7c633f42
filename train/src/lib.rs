//! The trainer (fine-tuning Molmo on a weighted data mixture, checkpoints, resume).
//! Not implemented yet: this crate only holds its place in the workspace layout.
