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

/// The most a valid header nests: the dict, a structured dtype's list and tuples, a shape.
const MAX_HEADER_NESTING: usize = 4;

/// Checks the header's frame before the dict is parsed: magic, version, a length inside the
/// file, and brackets nested no deeper than a NumPy header's (the dict parser behind `npyz`
/// takes exponential time on deeply nested brackets, so they are refused here).
fn check_header(bytes: &[u8]) -> std::result::Result<(), String> {
    let not_npy = || "not a .npy file: no \\x93NUMPY magic".to_string();
    let rest = bytes.strip_prefix(b"\x93NUMPY").ok_or_else(not_npy)?;
    let (len, start): (usize, usize) = match rest {
        [1, _, a, b, ..] => (u16::from_le_bytes([*a, *b]) as usize, 10),
        [2 | 3, _, a, b, c, d, ..] => (u32::from_le_bytes([*a, *b, *c, *d]) as usize, 12),
        [1..=3, ..] => return Err("truncated: the file ends inside the header's length".into()),
        [v, ..] => return Err(format!("not a .npy file: unknown format version {v}")),
        [] => return Err("truncated: the file ends after the magic".into()),
    };
    let header = bytes
        .get(start..start.saturating_add(len))
        .ok_or_else(|| format!("truncated: the header of {len} bytes goes past the file's end"))?;
    let (mut depth, mut quote) = (0usize, None);
    for &c in header {
        match (quote, c) {
            (Some(q), _) if c == q => quote = None,
            (Some(_), _) => {}
            (None, b'\'' | b'"') => quote = Some(c),
            (None, b'{' | b'[' | b'(') => {
                depth += 1;
                if depth > MAX_HEADER_NESTING {
                    return Err(format!(
                        "malformed header: brackets nested deeper than {MAX_HEADER_NESTING}"
                    ));
                }
            }
            (None, b'}' | b']' | b')') => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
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
        check_header(bytes)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Inputs the fuzz targets found (docs/fuzzing.md), kept in `fuzz/regressions/`.
    fn regression(path: &str) -> Vec<u8> {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fuzz/regressions")
            .join(path);
        std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    }

    #[test]
    fn deeply_nested_header_brackets_are_refused_before_the_dict_parser() {
        // Found by the `npy` target: `{{{{...` in the header made the parser behind npyz take
        // exponential time (a 10 s timeout at 200 bytes).
        let t = std::time::Instant::now();
        let e = NpyArray::from_bytes(&regression("npy/timeout-ac892ace0a0d"), Path::new("x.npy"))
            .unwrap_err();
        assert!(e.to_string().contains("nested deeper"), "{e}");
        // Found by the `image` target: the same in a depth `.npy` (after its selector byte).
        let depth = regression("image/timeout-14a43d0207ee");
        let e =
            crate::DepthImage::decode(&depth[1..], 0.001, Default::default(), "d.npy").unwrap_err();
        assert!(e.to_string().contains("nested deeper"), "{e}");
        assert!(t.elapsed().as_secs() < 5, "took {:?}", t.elapsed());
    }

    #[test]
    fn header_frames_are_checked() {
        let e = |b: &[u8]| {
            NpyArray::from_bytes(b, Path::new("x.npy"))
                .unwrap_err()
                .to_string()
        };
        assert!(e(b"PK\x03\x04").contains("magic"));
        assert!(e(b"\x93NUMPY\x07\x00").contains("version 7"));
        assert!(e(b"\x93NUMPY\x01").contains("truncated"));
        assert!(e(b"\x93NUMPY\x01\x00\xff\x00{'descr'").contains("past the file's end"));
        // A structured dtype nests four deep and passes the frame check (then is refused as
        // unsupported, not as malformed).
        let h = "{'descr': [('x', '<f4', (2,))], 'fortran_order': False, 'shape': (1,), }";
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        assert!(!e(&b).contains("nested"), "{}", e(&b));
    }
}
