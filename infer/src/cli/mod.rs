//! The `graspmolmo` subcommands, one module each: their clap arguments and what they run.
//! `main.rs` only parses, sets up logging and maps errors to exit codes.

use std::path::Path;

use candle_core::DType;
use clap::ValueEnum;
use graspmolmo_data::RgbImage;
use graspmolmo_infer::InferError;

pub mod bench;
pub mod generate;
pub mod inputs;
pub mod matching;
pub mod predict;
pub mod propose;
pub mod robot;
pub mod sample_scene;

/// Exit codes every subcommand shares (printed under `--help`).
pub const EXIT_CODES: &str = "Exit codes: 0 success, 1 failure, 2 bad input or a missing resource (file, tensor, field), 3 (predict, demo) the model's answer has no point.";

/// The weights' dtype on the command line.
#[derive(Clone, Copy, ValueEnum)]
pub enum DtypeArg {
    F32,
    Bf16,
    F16,
}

impl From<DtypeArg> for DType {
    fn from(d: DtypeArg) -> Self {
        match d {
            DtypeArg::F32 => DType::F32,
            DtypeArg::Bf16 => DType::BF16,
            DtypeArg::F16 => DType::F16,
        }
    }
}

/// An RGB image, with the typed error (exit 2) naming the file.
pub fn open_image(path: &Path) -> anyhow::Result<RgbImage> {
    Ok(RgbImage::open(path).map_err(InferError::from)?)
}

/// A bad-argument error (exit 2) naming the argument.
pub fn bad_arg(what: &'static str, why: String) -> anyhow::Error {
    InferError::Argument { what, why }.into()
}

/// A comma-separated list of finite numbers (negative ones too: the flag takes hyphen values).
pub fn parse_numbers(s: &str) -> Result<Vec<f64>, String> {
    s.split(',')
        .map(|t| {
            let v = t
                .trim()
                .parse::<f64>()
                .map_err(|e| format!("{:?}: {e}", t.trim()))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!("{:?} is not a finite number", t.trim()))
            }
        })
        .collect()
}

/// A pixel `U,V` (column, row).
pub fn parse_pixel(s: &str) -> Result<[f64; 2], String> {
    match parse_numbers(s)?.as_slice() {
        [u, v] => Ok([*u, *v]),
        other => Err(format!("expected U,V (two numbers), got {}", other.len())),
    }
}
