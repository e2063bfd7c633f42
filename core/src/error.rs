//! Errors of reading and preparing inputs; each names the file, field or value at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("cannot decode image {path}: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("image has zero size ({width}x{height})")]
    EmptyImage { width: usize, height: usize },
    #[error("raw RGB buffer has {len} bytes, expected {width}x{height}x3 = {}", width * height * 3)]
    RawSize {
        width: usize,
        height: usize,
        len: usize,
    },
    #[error("tokenizer {path}: {reason}")]
    Tokenizer { path: PathBuf, reason: String },
    #[error("tokenizer {path} lacks the special token {token}")]
    MissingSpecialToken { path: PathBuf, token: String },
    #[error("tokenization failed: {0}")]
    Encode(String),
    #[error("the prompt contains the image token {token:?}, which only the image block may hold")]
    ImageTokenInPrompt { token: String },
    #[error("empty {what}")]
    Empty { what: &'static str },
    #[error("RGB is {}x{} but depth is {}x{}: they must be the same size", rgb.0, rgb.1, depth.0, depth.1)]
    SizeMismatch {
        rgb: (usize, usize),
        depth: (usize, usize),
    },
    #[error("invalid intrinsics: {0}")]
    Intrinsics(String),
    #[error("{path}: {reason}")]
    Npy { path: PathBuf, reason: String },
    #[error("depth image {path} is an 8-bit PNG, which is almost always a visualisation, not a measurement (its 0-255 values would be read as depth units); a depth input must be a single-channel 16-bit PNG (values times --depth-scale, e.g. millimetres with 0.001) or an [H, W] float .npy; to read the 8-bit values as raw depth units anyway, pass --depth-8bit")]
    EightBitDepth { path: PathBuf },
    #[error("{path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error("preprocessor config {path}: {reason}")]
    ProcessorConfig { path: PathBuf, reason: String },
    /// Data generation: an asset or a grasp set that cannot be built.
    #[error("data generation: {0}")]
    Datagen(String),
}
