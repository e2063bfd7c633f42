//! Integration tests of graspmolmo-train: the trainer against the reference step, its data
//! sources, checkpoints, LoRA and distributed runs.
//! One test binary for this crate (each file below is a module), so the suite links once per
//! crate instead of once per file; run one file's tests with `cargo test --test integration FILE::`.

mod datasets;
mod distributed;
mod lora;
mod parity;
mod pixmo;
mod plan;
mod run;

/// The `graspmolmo-train` binary this crate built, for the modules' command-line tests.
fn bin() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
}
