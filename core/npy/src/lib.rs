//! A small reader and writer for NumPy `.npy` files of little-endian floats.
//!
//! Only what vlaps exchanges with Python is supported: C-order arrays of
//! `<f4` or `<f8`, format versions 1.0 to 3.0. Anything else is refused with
//! an error that says what the file holds and what was expected.

use std::fmt;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

const MAGIC: &[u8] = b"\x93NUMPY";

/// A float array read from a `.npy` file, widened to f64.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f64>,
    /// The element type as stored in the file (`<f4` or `<f8`).
    pub dtype: String,
}

#[derive(Debug)]
pub struct NpyError {
    pub path: PathBuf,
    pub message: String,
}

impl fmt::Display for NpyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

impl std::error::Error for NpyError {}

pub fn read(path: &Path) -> Result<Array, NpyError> {
    let error = |message: String| NpyError { path: path.to_path_buf(), message };
    let bytes = fs::read(path).map_err(|e| error(format!("cannot read .npy file: {e}")))?;
    parse(&bytes).map_err(error)
}

/// Parses the bytes of a `.npy` file.
pub fn parse(bytes: &[u8]) -> Result<Array, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not a .npy file (missing the \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let data_start = header_start + header_len;
    let header = bytes.get(header_start..data_start).ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let dtype = header_value(header, "descr")?.trim_matches(|c| c == '\'' || c == '"').to_string();
    if header_value(header, "fortran_order")? != "False" {
        return Err("Fortran-order arrays are not supported; save with np.ascontiguousarray".into());
    }
    let shape = parse_shape(header_value(header, "shape")?)?;
    let width = match dtype.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(format!("element type {other} is not supported; expected float32 (<f4) or float64 (<f8)")),
    };
    let payload = &bytes[data_start..];
    // Checked: a shape whose product wraps around must not pass for a small one.
    let needed = shape.iter().try_fold(width, |n: usize, &d| n.checked_mul(d));
    if needed != Some(payload.len()) {
        return Err(match needed {
            Some(needed) => {
                format!("shape {shape:?} needs {needed} bytes of {dtype} data but the file holds {}", payload.len())
            }
            None => format!("shape {shape:?} is too large to be held (the file holds {} bytes of data)", payload.len()),
        });
    }
    let data = if width == 4 {
        payload.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64).collect()
    } else {
        payload.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect()
    };
    Ok(Array { shape, data, dtype })
}

/// The text after `'key':` up to the next top-level comma of the header dict.
fn header_value<'a>(header: &'a str, key: &str) -> Result<&'a str, String> {
    let pattern = format!("'{key}':");
    let start = header.find(&pattern).ok_or_else(|| format!("the .npy header has no '{key}'"))? + pattern.len();
    let rest = header[start..].trim_start();
    let end = if rest.starts_with('(') { rest.find(')').map(|i| i + 1) } else { rest.find([',', '}']) }
        .ok_or_else(|| format!("malformed '{key}' in the .npy header"))?;
    Ok(rest[..end].trim())
}

fn parse_shape(text: &str) -> Result<Vec<usize>, String> {
    text.trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| format!("malformed shape {text} in the .npy header")))
        .collect()
}

/// Element type to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F64,
}

/// Encodes a C-order array as `.npy` (format 1.0).
pub fn encode(shape: &[usize], data: &[f64], dtype: Dtype) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len(), "shape does not match data length");
    let descr = match dtype {
        Dtype::F32 => "<f4",
        Dtype::F64 => "<f8",
    };
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so the data starts on a 64-byte boundary, as NumPy does.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        match dtype {
            Dtype::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
            Dtype::F64 => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    out
}

pub fn write(path: &Path, shape: &[usize], data: &[f64], dtype: Dtype) -> Result<(), NpyError> {
    let bytes = encode(shape, data, dtype);
    fs::File::create(path)
        .and_then(|mut f| f.write_all(&bytes))
        .map_err(|e| NpyError { path: path.to_path_buf(), message: format!("cannot write .npy file: {e}") })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_both_float_widths() {
        let data: Vec<f64> = (0..24).map(|i| i as f64 * 0.5 - 3.0).collect();
        for dtype in [Dtype::F32, Dtype::F64] {
            let array = parse(&encode(&[2, 3, 4], &data, dtype)).unwrap();
            assert_eq!(array.shape, vec![2, 3, 4]);
            assert_eq!(array.data, data);
        }
    }

    #[test]
    fn a_shape_whose_product_wraps_around_is_refused() {
        // (2^62 + 64) x 4 x 2 float32 wraps to 2,048 bytes in 64 bits.
        let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 4, 2), }}", (1u64 << 62) + 64);
        let padded = format!("{header:<127}\n");
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(padded.len() as u16).to_le_bytes());
        bytes.extend_from_slice(padded.as_bytes());
        bytes.extend_from_slice(&[0u8; 2048]);
        let error = parse(&bytes).unwrap_err();
        assert!(error.contains("too large to be held"), "{error}");
    }

    #[test]
    fn reads_numpy_written_header() {
        // Bytes as written by numpy 1.26 for np.arange(3, dtype=np.float32).
        let mut bytes = b"\x93NUMPY\x01\x00v\x00".to_vec();
        let mut header = "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }".to_string();
        header.push_str(&" ".repeat(118 - header.len() - 1));
        header.push('\n');
        bytes.extend_from_slice(header.as_bytes());
        for v in [0f32, 1.0, 2.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let array = parse(&bytes).unwrap();
        assert_eq!(array.shape, vec![3]);
        assert_eq!(array.data, vec![0.0, 1.0, 2.0]);
        assert_eq!(array.dtype, "<f4");
    }

    #[test]
    fn refuses_other_dtypes_and_short_data() {
        let mut bytes = encode(&[2], &[1.0, 2.0], Dtype::F64);
        let mut other = bytes.clone();
        let at = other.windows(3).position(|w| w == b"<f8").unwrap();
        other[at + 1] = b'i';
        let err = parse(&other).unwrap_err();
        assert!(err.contains("<i8") && err.contains("float32"), "{err}");
        bytes.truncate(bytes.len() - 3);
        let err = parse(&bytes).unwrap_err();
        assert!(err.contains("needs 16 bytes"), "{err}");
        assert!(parse(b"hello world").unwrap_err().contains("not a .npy"));
    }
}
