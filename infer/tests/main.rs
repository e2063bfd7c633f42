//! Integration tests of graspmolmo-infer: the `graspmolmo` binary and the library end to end
//! (each module's header says what it checks and against which reference).
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test --test integration FILE::`.

mod cli;
mod datagen;
mod downloads;
mod eval;
mod execute;
mod fr3_sim;
mod predict;
mod propose;
mod ros2;
mod serve;

/// The `graspmolmo` binary this crate built, for the modules' command-line tests.
fn bin() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_graspmolmo"))
}
