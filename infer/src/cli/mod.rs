//! The `graspmolmo` subcommands, one module each: their clap arguments and what they run.
//! `main.rs` only parses, sets up logging and maps errors to exit codes.

use std::path::{Path, PathBuf};

use clap::ValueEnum;
use graspmolmo_data::{DepthImage, Intrinsics, RgbImage};
use graspmolmo_infer::InferError;
use graspmolmo_model::WeightFormat;

pub mod bench;
pub mod datagen;
pub mod eval;
pub mod generate;
pub mod inputs;
pub mod matching;
pub mod predict;
pub mod propose;
pub mod quantize;
pub mod robot;
pub mod ros2;
pub mod sample_scene;
pub mod serve;

/// Exit codes every subcommand shares (printed under `--help`).
pub const EXIT_CODES: &str = "Exit codes: 0 success, 1 failure, 2 bad input or a missing resource (file, tensor, field), 3 (predict, demo) the model's answer has no point.";

/// The weights' format on the command line: a float dtype, or a weight-only quantized decoder
/// (`q8`, `q4`; the rest in f32) made while loading or read from a `quantize` folder; `auto`
/// (the default) is the float format this CPU and build run fastest
/// ([`WeightFormat::auto`]: bf16 where oneDNN runs it natively, else bf16-f32).
#[derive(Clone, Copy, ValueEnum)]
pub enum DtypeArg {
    /// bf16 on CPUs with native bf16 products (AVX512-BF16/AMX) in a build with oneDNN, else
    /// bf16-f32 (the fastest format here; f32 for the reference's exact answer).
    Auto,
    /// Every tensor and every product in f32.
    F32,
    /// Weights and activations in bf16 (fast only where the CPU computes bf16 natively).
    Bf16,
    /// Weights and activations in f16.
    F16,
    /// The linear layers' matrices stored in bf16 and computed in f32 (half of f32's memory,
    /// f32 arithmetic; the rest in f32).
    Bf16F32,
    /// The decoder's matrices in 8-bit blocks (Q8_0), the rest in f32.
    Q8,
    /// The decoder's matrices in 4-bit blocks (Q4_K, else Q4_0; the LM head Q8_0), the rest in f32.
    Q4,
}

impl From<DtypeArg> for WeightFormat {
    /// `auto` resolved for this CPU (and logged); every other value is the format of its name
    /// ([`WeightFormat::parse`], which every value's name parses with: a unit test).
    fn from(d: DtypeArg) -> Self {
        if let DtypeArg::Auto = d {
            let (format, why) = WeightFormat::auto();
            tracing::info!("--dtype auto: {why}");
            return format;
        }
        d.to_possible_value()
            .and_then(|v| WeightFormat::parse(v.get_name()))
            .unwrap_or_else(|| unreachable!("every --dtype value but auto is a format's name"))
    }
}

/// An optional depth frame: `--depth` with `--intrinsics`, and `--depth-scale`.
#[derive(clap::Args, Clone)]
pub struct DepthArgs {
    /// Depth image: 16-bit PNG or [H, W] .npy (with --intrinsics).
    #[arg(long, requires = "intrinsics")]
    pub depth: Option<PathBuf>,
    /// Metres per depth unit (0.001 for millimetre PNGs).
    #[arg(long, default_value_t = 0.001)]
    pub depth_scale: f64,
    /// {"fx","fy","cx","cy"} or {"K": 3x3} JSON.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// Accept an 8-bit depth PNG, its 0-255 values as raw depth units (refused otherwise: an
    /// 8-bit image is almost always a visualisation).
    #[arg(long)]
    pub depth_8bit: bool,
}

/// Reads a depth file (`--depth-8bit` lets an 8-bit PNG through as raw values).
pub fn open_depth(path: &Path, scale: f64, raw_8bit: bool) -> anyhow::Result<DepthImage> {
    Ok(
        DepthImage::open_with(path, scale, graspmolmo_data::DepthOptions { raw_8bit })
            .map_err(InferError::from)?,
    )
}

impl DepthArgs {
    /// The intrinsics and the depth image, each when given.
    pub fn load(&self) -> anyhow::Result<(Option<Intrinsics>, Option<DepthImage>)> {
        let k = self
            .intrinsics
            .as_deref()
            .map(Intrinsics::from_file)
            .transpose()
            .map_err(InferError::from)?;
        let depth = match (&self.depth, &k) {
            (Some(d), Some(_)) => Some(open_depth(d, self.depth_scale, self.depth_8bit)?),
            (Some(_), None) => return Err(bad_arg("depth", "--depth needs --intrinsics".into())),
            (None, _) => None,
        };
        Ok((k, depth))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `--dtype` value is `auto` or the name of a weight format, and maps to it.
    #[test]
    fn every_dtype_value_names_its_format() {
        for d in DtypeArg::value_variants() {
            let name = d
                .to_possible_value()
                .expect("a value")
                .get_name()
                .to_string();
            match d {
                DtypeArg::Auto => assert_eq!(WeightFormat::from(*d), WeightFormat::auto().0),
                _ => {
                    let f = WeightFormat::parse(&name).unwrap_or_else(|| panic!("{name}"));
                    assert_eq!(WeightFormat::from(*d), f);
                    assert_eq!(f.name(), name);
                }
            }
        }
    }
}
