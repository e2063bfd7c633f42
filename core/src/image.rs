//! Decoded RGB images (8 bits per channel, row-major HWC), from files, encoded bytes or raw buffers.

use std::path::Path;

use crate::{DataError, Result};

/// An RGB image as the Molmo processor takes it: `data[(y * width + x) * 3 + c]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps a raw RGB buffer, checking its length.
    pub fn from_raw(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(DataError::EmptyImage { width, height });
        }
        if width.checked_mul(height).and_then(|n| n.checked_mul(3)) != Some(data.len()) {
            return Err(DataError::RawSize {
                width,
                height,
                len: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Decodes a PNG or JPEG file. Grayscale, palette and 16-bit images are converted to RGB8 and
    /// alpha is dropped without compositing, as PIL's `convert("RGB")` does; no EXIF rotation.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| DataError::Read {
            path: path.into(),
            reason: e.to_string(),
        })?;
        Self::decode(&bytes).map_err(|e| match e {
            DataError::Image { reason, .. } => DataError::Image {
                path: path.into(),
                reason,
            },
            other => other,
        })
    }

    /// Decodes PNG or JPEG bytes.
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        let img = ::image::load_from_memory(bytes).map_err(|e| DataError::Image {
            path: "<memory>".into(),
            reason: e.to_string(),
        })?;
        let rgb = img.to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        Self::from_raw(w, h, rgb.into_raw())
    }

    /// Encodes the image as PNG bytes (write them atomically with the weights crate's `fsutil`).
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let mut out = std::io::Cursor::new(Vec::new());
        ::image::write_buffer_with_format(
            &mut out,
            &self.data,
            self.width as u32,
            self.height as u32,
            ::image::ExtendedColorType::Rgb8,
            ::image::ImageFormat::Png,
        )
        .map_err(|e| DataError::Image {
            path: "<png>".into(),
            reason: e.to_string(),
        })?;
        Ok(out.into_inner())
    }
}
