//! Reading NumPy `.npy` arrays (C order; float, integer and bool dtypes) into f64, with errors that
//! name the file and what was expected; and writing f64 arrays back.

use std::path::Path;

use crate::{DataError, Result};

/// A C-order array of any numeric dtype, widened to f64.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
    /// The stored dtype, as NumPy writes it (for example `<f4`).
    pub dtype: String,
}

fn err(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::Npy {
        path: path.into(),
        reason: reason.into(),
    }
}

impl NpyArray {
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| DataError::Read {
            path: path.into(),
            reason: e.to_string(),
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses `.npy` bytes; `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        Self::parse(bytes).map_err(|reason| err(path, reason))
    }

    fn parse(bytes: &[u8]) -> std::result::Result<Self, String> {
        let npy = npyz::NpyFile::new(bytes).map_err(|e| format!("not a .npy file: {e}"))?;
        if npy.order() == npyz::Order::Fortran {
            return Err(
                "Fortran-order arrays are not supported; save with np.ascontiguousarray".into(),
            );
        }
        let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
        let dtype = npy.dtype().descr();
        let io = |e: std::io::Error| format!("truncated or corrupt data: {e}");
        let dtype = dtype.trim_matches(['\'', '"']).to_string();
        let data: Vec<f64> = match dtype.trim_start_matches(['<', '>', '|', '=']) {
            "f8" => npy.into_vec::<f64>().map_err(io)?,
            "f4" => npy
                .into_vec::<f32>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "u2" => npy
                .into_vec::<u16>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "i2" => npy
                .into_vec::<i16>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "i4" => npy
                .into_vec::<i32>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "u4" => npy
                .into_vec::<u32>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "i8" => npy
                .into_vec::<i64>()
                .map_err(io)?
                .into_iter()
                .map(|v| v as f64)
                .collect(),
            "u1" => npy
                .into_vec::<u8>()
                .map_err(io)?
                .into_iter()
                .map(f64::from)
                .collect(),
            "b1" => npy
                .into_vec::<bool>()
                .map_err(io)?
                .into_iter()
                .map(|b| f64::from(u8::from(b)))
                .collect(),
            other => {
                return Err(format!(
                    "dtype {other} is not supported (float, integer or bool arrays are)"
                ))
            }
        };
        if data.len() != shape.iter().product::<usize>() {
            return Err(format!("holds {} values for shape {shape:?}", data.len()));
        }
        Ok(Self { shape, data, dtype })
    }

    /// Checks the shape against a pattern (`None` = any size), naming `what` on mismatch.
    pub fn expect_shape(&self, path: &Path, what: &str, pattern: &[Option<usize>]) -> Result<()> {
        let ok = self.shape.len() == pattern.len()
            && self
                .shape
                .iter()
                .zip(pattern)
                .all(|(s, p)| p.is_none_or(|p| p == *s));
        if ok {
            Ok(())
        } else {
            let want: Vec<String> = pattern
                .iter()
                .map(|p| p.map_or("N".into(), |v| v.to_string()))
                .collect();
            Err(err(
                path,
                format!(
                    "{what} must have shape [{}], found {:?}",
                    want.join(", "),
                    self.shape
                ),
            ))
        }
    }
}

/// Encodes an f64 C-order array as `.npy` bytes (`<f8`); `path` only names errors.
pub fn encode_f64(path: &Path, shape: &[usize], data: &[f64]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let shape64: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::<f64>::new()
            .default_dtype()
            .shape(&shape64)
            .writer(&mut out)
            .begin_nd()
            .map_err(|e| err(path, e.to_string()))?;
        w.extend(data.iter().copied())
            .map_err(|e| err(path, e.to_string()))?;
        w.finish().map_err(|e| err(path, e.to_string()))?;
    }
    Ok(out)
}
