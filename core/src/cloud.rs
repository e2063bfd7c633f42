//! Depth images and point clouds in the OpenCV camera frame: back-projection of z-depth with
//! invalid pixels dropped (GraspMolmo's `depth_to_pc`), and reading depth and clouds from files.

use std::path::Path;

use crate::geometry::Intrinsics;
use crate::npy::NpyArray;
use crate::{DataError, Result};

/// Z-depth in metres, row-major; 0, negative and NaN mean "no depth".
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// Points in the camera frame (metres), with the pixel each came from when back-projected.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    pub points: Vec<[f64; 3]>,
    /// (u, v) of each point for clouds made from depth; empty otherwise.
    pub pixels: Vec<[u32; 2]>,
}

/// An RGB-D frame: colour and depth of the same size, and the intrinsics of both.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    pub rgb: crate::RgbImage,
    pub depth: DepthImage,
    pub intrinsics: Intrinsics,
}

impl RgbdFrame {
    /// Checks that colour and depth have the same size.
    pub fn new(rgb: crate::RgbImage, depth: DepthImage, intrinsics: Intrinsics) -> Result<Self> {
        if (rgb.width, rgb.height) != (depth.width, depth.height) {
            return Err(DataError::SizeMismatch {
                rgb: (rgb.width, rgb.height),
                depth: (depth.width, depth.height),
            });
        }
        Ok(Self {
            rgb,
            depth,
            intrinsics,
        })
    }

    /// The frame's cloud (valid depth only), in the camera frame.
    pub fn cloud(&self) -> PointCloud {
        self.depth.to_cloud(&self.intrinsics)
    }
}

/// How depth files are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DepthOptions {
    /// Accept an 8-bit PNG, its 0-255 values taken as raw depth units (times the scale). Off by
    /// default: an 8-bit "depth" image is almost always a visualisation, so it is refused.
    pub raw_8bit: bool,
}

impl DepthImage {
    /// Reads a 16-bit PNG (values times `scale` metres, e.g. 0.001 for millimetres) or a float
    /// `.npy` of shape [H, W] (metres, times `scale`). 8-bit PNGs are refused.
    pub fn open(path: impl AsRef<Path>, scale: f64) -> Result<Self> {
        Self::open_with(path, scale, DepthOptions::default())
    }

    /// [`open`](Self::open) with options (8-bit PNGs as raw values).
    pub fn open_with(path: impl AsRef<Path>, scale: f64, opts: DepthOptions) -> Result<Self> {
        let path = path.as_ref();
        let is_npy = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let (width, height, data) = if is_npy {
            let a = NpyArray::read(path)?;
            a.expect_shape(path, "a depth image", &[None, None])?;
            (
                a.shape[1],
                a.shape[0],
                a.data.iter().map(|&v| (v * scale) as f32).collect(),
            )
        } else {
            let bytes = std::fs::read(path).map_err(|e| DataError::Read {
                path: path.into(),
                reason: e.to_string(),
            })?;
            let d = Self::decode_png_with(&bytes, scale, opts).map_err(|e| match e {
                DataError::Image { reason, .. } => DataError::Image {
                    path: path.into(),
                    reason,
                },
                DataError::EightBitDepth { .. } => DataError::EightBitDepth { path: path.into() },
                other => other,
            })?;
            (d.width, d.height, d.data)
        };
        if width == 0 || height == 0 {
            return Err(DataError::EmptyImage { width, height });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Decodes depth bytes: a float `.npy` [H, W] (recognised by its magic; metres times `scale`)
    /// or a 16-bit PNG as in [`decode_png_with`](Self::decode_png_with). `name` labels errors.
    pub fn decode(bytes: &[u8], scale: f64, opts: DepthOptions, name: &str) -> Result<Self> {
        let path = Path::new(name);
        let d = if bytes.starts_with(b"\x93NUMPY") {
            let a = NpyArray::from_bytes(bytes, path)?;
            a.expect_shape(path, "a depth image", &[None, None])?;
            Self {
                width: a.shape[1],
                height: a.shape[0],
                data: a.data.iter().map(|&v| (v * scale) as f32).collect(),
            }
        } else {
            Self::decode_png_with(bytes, scale, opts).map_err(|e| match e {
                DataError::Image { reason, .. } => DataError::Image {
                    path: path.into(),
                    reason,
                },
                DataError::EightBitDepth { .. } => DataError::EightBitDepth { path: path.into() },
                other => other,
            })?
        };
        if d.width == 0 || d.height == 0 {
            return Err(DataError::EmptyImage {
                width: d.width,
                height: d.height,
            });
        }
        Ok(d)
    }

    /// Decodes a single-channel 16-bit PNG whose values times `scale` are metres; 8-bit PNGs are
    /// refused.
    pub fn decode_png(bytes: &[u8], scale: f64) -> Result<Self> {
        Self::decode_png_with(bytes, scale, DepthOptions::default())
    }

    /// [`decode_png`](Self::decode_png) with options. An accepted 8-bit PNG keeps its values
    /// (0-255, never widened to 16 bits, which would multiply them by 257).
    pub fn decode_png_with(bytes: &[u8], scale: f64, opts: DepthOptions) -> Result<Self> {
        let err = |reason: String| DataError::Image {
            path: "<depth png>".into(),
            reason,
        };
        let img = ::image::load_from_memory(bytes).map_err(|e| err(e.to_string()))?;
        let (width, height) = (img.width() as usize, img.height() as usize);
        let values: Vec<u16> = match img {
            ::image::DynamicImage::ImageLuma16(g) => g.into_raw(),
            ::image::DynamicImage::ImageLumaA16(_) => img.to_luma16().into_raw(),
            ::image::DynamicImage::ImageLuma8(_) | ::image::DynamicImage::ImageLumaA8(_) => {
                if !opts.raw_8bit {
                    return Err(DataError::EightBitDepth {
                        path: "<depth png>".into(),
                    });
                }
                img.to_luma8()
                    .into_raw()
                    .into_iter()
                    .map(u16::from)
                    .collect()
            }
            other => {
                return Err(err(format!(
                    "a depth PNG must be single-channel 16-bit, found {:?}",
                    other.color()
                )))
            }
        };
        if width == 0 || height == 0 {
            return Err(DataError::EmptyImage { width, height });
        }
        Ok(Self::from_u16(width, height, values, scale))
    }

    /// Raw 16-bit depth units (row-major, `width * height` of them) times `scale` metres, the
    /// conversion every 16-bit source shares (PNG files, the ROS node's 16UC1 images).
    pub fn from_u16(
        width: usize,
        height: usize,
        values: impl IntoIterator<Item = u16>,
        scale: f64,
    ) -> Self {
        Self {
            width,
            height,
            data: values
                .into_iter()
                .map(|v| (v as f64 * scale) as f32)
                .collect(),
        }
    }

    /// `depth_to_pc`: every pixel with depth > 0 (NaN dropped; +inf kept as the reference keeps it),
    /// in row-major order, back-projected with `K`.
    pub fn to_cloud(&self, k: &Intrinsics) -> PointCloud {
        let mut cloud = PointCloud::default();
        for v in 0..self.height {
            for u in 0..self.width {
                let d = self.data[v * self.width + u];
                if d > 0.0 {
                    cloud.points.push(k.back_project(u as f64, v as f64, d));
                    cloud.pixels.push([u as u32, v as u32]);
                }
            }
        }
        cloud
    }
}

impl PointCloud {
    /// Which points of this depth cloud lie on `mask` (an image of the depth image's size,
    /// non-zero = object), one flag per point from its pixel; `None` when `mask` is not
    /// `depth_size` (width, height) and so cannot be read per point.
    pub fn points_on_mask(
        &self,
        mask: &crate::RgbImage,
        depth_size: (usize, usize),
    ) -> Option<Vec<bool>> {
        if (mask.width, mask.height) != depth_size {
            return None;
        }
        Some(
            self.pixels
                .iter()
                .map(|&[u, v]| {
                    let i = (v as usize * mask.width + u as usize) * 3;
                    mask.data
                        .get(i..i + 3)
                        .is_some_and(|px| px.iter().any(|&c| c > 0))
                })
                .collect(),
        )
    }

    /// The cloud with every coordinate rounded to f32, as the reference's `get_grasp_points`
    /// casts it (`.float()`) before matching: grasp points taken from it equal the reference's
    /// to the last bit.
    pub fn rounded_to_f32(&self) -> PointCloud {
        PointCloud {
            points: self
                .points
                .iter()
                .map(|p| p.map(|v| v as f32 as f64))
                .collect(),
            pixels: self.pixels.clone(),
        }
    }

    /// Reads an [N, 3] or [H, W, 3] `.npy` (camera frame, metres); H x W x 3 clouds are flattened.
    pub fn from_npy(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let a = NpyArray::read(path)?;
        if a.shape.len() == 3 {
            a.expect_shape(path, "a cloud", &[None, None, Some(3)])?;
        } else {
            a.expect_shape(path, "a cloud", &[None, Some(3)])?;
        }
        Ok(Self {
            points: a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            pixels: vec![],
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_on_mask_reads_each_point_at_its_pixel() {
        // 4x3 depth with two holes (no return): the cloud has 10 points.
        let mut data = vec![0.5f32; 12];
        data[1] = 0.0;
        data[6] = 0.0;
        let depth = DepthImage {
            width: 4,
            height: 3,
            data,
        };
        let k = Intrinsics::new(100.0, 100.0, 2.0, 1.5).unwrap();
        let cloud = depth.to_cloud(&k);
        assert_eq!(cloud.pixels.len(), 10);
        let mut mask = crate::RgbImage {
            width: 4,
            height: 3,
            data: vec![0; 36],
        };
        for (u, v) in [(2usize, 0usize), (3, 2), (2, 1)] {
            // (2, 1) is a hole: no point reads it.
            mask.data[(v * 4 + u) * 3 + 1] = 7;
        }
        let on = cloud.points_on_mask(&mask, (4, 3)).unwrap();
        let want: Vec<bool> = cloud
            .pixels
            .iter()
            .map(|&[u, v]| matches!((u, v), (2, 0) | (3, 2)))
            .collect();
        assert_eq!(on, want);
        assert_eq!(on.iter().filter(|&&b| b).count(), 2);
        assert_eq!(cloud.points_on_mask(&mask, (3, 4)), None);
    }
}
