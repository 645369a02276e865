//! openpi's frames: msgpack maps with str keys, numpy arrays as maps with
//! **bin** keys (`__ndarray__`, `data`, `dtype`, `shape`), as its
//! `msgpack_numpy.py` packs them. Websocket messages carry one frame each; on
//! a pipe, each frame is preceded by its length (`write_frame`, `read_frame`).

use std::io::{Read, Write};

pub use rmpv::Value;

/// The element types requests carry and responses may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    F32,
    F64,
}

impl Dtype {
    /// numpy's `dtype.str`.
    pub fn numpy(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }

    /// `"float32"` and `"float64"`, as configs name them.
    pub fn parse_float(name: &str) -> Option<Dtype> {
        match name {
            "float32" => Some(Dtype::F32),
            "float64" => Some(Dtype::F64),
            _ => None,
        }
    }
}

/// A numpy array for a request: shape, dtype and C-order little-endian bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl Array {
    pub fn u8(shape: Vec<usize>, data: Vec<u8>) -> Array {
        Array { dtype: Dtype::U8, shape, data }
    }

    /// Floats stored as `dtype` (float32 or float64).
    pub fn floats(dtype: Dtype, shape: Vec<usize>, values: &[f64]) -> Array {
        let data = match dtype {
            Dtype::F32 => values.iter().flat_map(|&v| (v as f32).to_le_bytes()).collect(),
            Dtype::F64 => values.iter().flat_map(|&v| v.to_le_bytes()).collect(),
            Dtype::U8 => values.iter().map(|&v| v as u8).collect(),
        };
        Array { dtype, shape, data }
    }

    /// "u8 [224, 224, 3]": how error messages describe what was sent.
    pub fn describe(&self) -> String {
        let name = match self.dtype {
            Dtype::U8 => "uint8",
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
        };
        format!("{name} {:?}", self.shape)
    }

    pub fn to_value(&self) -> Value {
        let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
        Value::Map(vec![
            (key("__ndarray__"), Value::Boolean(true)),
            (key("data"), Value::Binary(self.data.clone())),
            (key("dtype"), Value::String(self.dtype.numpy().into())),
            (key("shape"), Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect())),
        ])
    }
}

/// A value of a request map.
#[derive(Debug, Clone, PartialEq)]
pub enum Field {
    Array(Array),
    Text(String),
    Texts(Vec<String>),
    Int(i64),
    Bool(bool),
    Map(Vec<(String, Field)>),
}

impl Field {
    fn to_value(&self) -> Value {
        match self {
            Field::Array(a) => a.to_value(),
            Field::Text(t) => Value::String(t.as_str().into()),
            Field::Texts(ts) => Value::Array(ts.iter().map(|t| Value::String(t.as_str().into())).collect()),
            Field::Int(i) => Value::from(*i),
            Field::Bool(b) => Value::Boolean(*b),
            Field::Map(fields) => map_value(fields),
        }
    }
}

fn map_value(fields: &[(String, Field)]) -> Value {
    Value::Map(fields.iter().map(|(key, field)| (Value::String(key.as_str().into()), field.to_value())).collect())
}

/// A request: str keys in the order given.
pub fn encode_request(fields: &[(String, Field)]) -> Vec<u8> {
    let mut bytes = Vec::new();
    rmpv::encode::write_value(&mut bytes, &map_value(fields)).expect("writing to a Vec cannot fail");
    bytes
}

/// Frames above this size are refused, so a corrupt length cannot allocate without bound.
pub const MAX_FRAME_BYTES: usize = 1 << 30;

/// Writes one frame to a pipe: its length as a little-endian u32, then the bytes.
pub fn write_frame(out: &mut impl Write, frame: &[u8]) -> std::io::Result<()> {
    let len = u32::try_from(frame.len()).ok().filter(|&n| n as usize <= MAX_FRAME_BYTES);
    let len = len.ok_or_else(|| std::io::Error::other(format!("a frame of {} bytes is too large", frame.len())))?;
    out.write_all(&len.to_le_bytes())?;
    out.write_all(frame)?;
    out.flush()
}

/// Reads one frame written by `write_frame`; `None` at a clean end of the stream.
pub fn read_frame(input: &mut impl Read) -> std::io::Result<Option<Vec<u8>>> {
    let mut len = [0u8; 4];
    match input.read_exact(&mut len) {
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        other => other?,
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME_BYTES {
        return Err(std::io::Error::other(format!(
            "a frame announces {len} bytes, more than the {MAX_FRAME_BYTES} allowed"
        )));
    }
    // Grown as the bytes arrive, so that a length alone allocates nothing.
    let mut frame = Vec::new();
    input.take(len as u64).read_to_end(&mut frame)?;
    if frame.len() < len {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("a frame of {len} bytes ended after {}", frame.len()),
        ));
    }
    Ok(Some(frame))
}

/// One frame, decoded.
pub fn decode(bytes: &[u8]) -> Result<Value, String> {
    let mut reader = bytes;
    let value = rmpv::decode::read_value(&mut reader).map_err(|e| format!("not msgpack: {e}"))?;
    if !reader.is_empty() {
        return Err(format!("{} bytes after the msgpack value", reader.len()));
    }
    Ok(value)
}

/// The entry `key` of a map, whether the key was packed as str or as bin.
pub fn entry<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find_map(|(k, v)| {
        let matches = match k {
            Value::String(s) => s.as_str() == Some(key),
            Value::Binary(b) => b.as_slice() == key.as_bytes(),
            _ => false,
        };
        matches.then_some(v)
    })
}

/// A decoded numpy array, its values widened to f64.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub shape: Vec<usize>,
    pub values: Vec<f64>,
}

/// The numpy array packed in `value`.
pub fn decode_array(value: &Value) -> Result<Decoded, String> {
    if entry(value, "__ndarray__").and_then(Value::as_bool) != Some(true) {
        return Err(format!(
            "expected a numpy array ({{__ndarray__: true, data, dtype, shape}}), found {}",
            summarize(value)
        ));
    }
    let dtype = entry(value, "dtype").and_then(Value::as_str).ok_or("the array has no str `dtype`")?;
    let data = match entry(value, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => return Err("the array has no bin `data`".into()),
    };
    let shape = entry(value, "shape")
        .and_then(Value::as_array)
        .ok_or("the array has no `shape` list")?
        .iter()
        .map(|d| d.as_u64().map(|d| d as usize).ok_or("the array's shape holds a non-integer"))
        .collect::<Result<Vec<usize>, _>>()?;
    let (size, read): (usize, fn(&[u8]) -> f64) = match dtype {
        "<f4" => (4, |b| f32::from_le_bytes(b.try_into().unwrap()) as f64),
        ">f4" => (4, |b| f32::from_be_bytes(b.try_into().unwrap()) as f64),
        "<f8" => (8, |b| f64::from_le_bytes(b.try_into().unwrap())),
        ">f8" => (8, |b| f64::from_be_bytes(b.try_into().unwrap())),
        "<f2" => (2, |b| half_to_f64(u16::from_le_bytes(b.try_into().unwrap()))),
        "<i4" => (4, |b| i32::from_le_bytes(b.try_into().unwrap()) as f64),
        "<i8" => (8, |b| i64::from_le_bytes(b.try_into().unwrap()) as f64),
        "|u1" => (1, |b| b[0] as f64),
        other => return Err(format!("unsupported dtype \"{other}\" (expected <f4, <f8, <f2, <i4, <i8 or |u1)")),
    };
    // Checked: a hostile shape whose product wraps around must not pass for a small one.
    let bytes = shape.iter().try_fold(size, |n, &d| n.checked_mul(d));
    if bytes != Some(data.len()) {
        return Err(match bytes {
            Some(bytes) => {
                format!("the array of shape {shape:?} and dtype {dtype} holds {} bytes, expected {bytes}", data.len())
            }
            None => format!("the array's shape {shape:?} is too large to be held ({} bytes of data)", data.len()),
        });
    }
    Ok(Decoded { shape, values: data.chunks_exact(size).map(read).collect() })
}

/// IEEE half precision, which JAX policies may return.
fn half_to_f64(bits: u16) -> f64 {
    let sign = if bits & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exponent = ((bits >> 10) & 0x1f) as i32;
    let fraction = (bits & 0x3ff) as f64;
    sign * match exponent {
        0 => fraction * 2f64.powi(-24),
        31 if fraction == 0.0 => f64::INFINITY,
        31 => f64::NAN,
        e => (1.0 + fraction / 1024.0) * 2f64.powi(e - 15),
    }
}

/// A short description of a value for error messages (keys of a map, type otherwise).
pub fn summarize(value: &Value) -> String {
    match value {
        Value::Map(entries) => {
            let keys: Vec<String> = entries
                .iter()
                .map(|(k, _)| match k {
                    Value::String(s) => format!("\"{}\"", s.as_str().unwrap_or("?")),
                    Value::Binary(b) => format!("b\"{}\"", String::from_utf8_lossy(b)),
                    other => other.to_string(),
                })
                .collect();
            format!("a map with keys [{}]", keys.join(", "))
        }
        Value::Nil => "nil".into(),
        Value::Boolean(_) => "a bool".into(),
        Value::Integer(_) | Value::F32(_) | Value::F64(_) => "a number".into(),
        Value::String(_) => "a str".into(),
        Value::Binary(b) => format!("{} bytes of bin", b.len()),
        Value::Array(a) => format!("a list of {}", a.len()),
        Value::Ext(..) => "an ext value".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_are_packed_as_openpi_packs_them() {
        // Bytes from openpi_client.msgpack_numpy.packb({"a": np.zeros(2, "<f4")}).
        let expected = "81a16184c40b5f5f6e6461727261795f5fc3c40464617461c4080000000000000000c4056474797065a33c6634c40573686170659102";
        let bytes = encode_request(&[("a".into(), Field::Array(Array::floats(Dtype::F32, vec![2], &[0.0, 0.0])))]);
        let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, expected);
    }

    #[test]
    fn arrays_round_trip_and_bad_ones_are_named() {
        let array = Array::floats(Dtype::F64, vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        let decoded = decode_array(
            &decode(&encode_request(&[("x".into(), Field::Array(array))])).unwrap().as_map().unwrap()[0].1,
        )
        .unwrap();
        assert_eq!(decoded, Decoded { shape: vec![2, 3], values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5] });
        let mut short = Array::floats(Dtype::F32, vec![3], &[1.0, 2.0, 3.0]).to_value();
        if let Value::Map(entries) = &mut short {
            entries[1].1 = Value::Binary(vec![0; 8]);
        }
        assert!(decode_array(&short).unwrap_err().contains("holds 8 bytes, expected 12"));
        assert!(decode_array(&Value::from(3)).unwrap_err().contains("expected a numpy array"));
    }

    #[test]
    fn a_shape_whose_product_wraps_around_is_refused() {
        for shape in [vec![4, (1 << 62) + 2], vec![(1 << 62) + 4, 2]] {
            let mut array = Array::floats(Dtype::F32, vec![2], &[1.0, 2.0]).to_value();
            if let Value::Map(entries) = &mut array {
                entries[3].1 = Value::Array(shape.iter().map(|&d: &usize| Value::from(d as u64)).collect());
            }
            let error = decode_array(&array).unwrap_err();
            assert!(error.contains("too large to be held") || error.contains("expected"), "{shape:?}: {error}");
        }
    }

    #[test]
    fn frames_round_trip_on_a_pipe_and_a_cut_one_is_an_error() {
        let frame = encode_request(&[(
            "state".into(),
            Field::Map(vec![("qpos".into(), Field::Array(Array::floats(Dtype::F64, vec![1], &[0.5])))]),
        )]);
        let mut pipe = Vec::new();
        write_frame(&mut pipe, &frame).unwrap();
        write_frame(&mut pipe, b"").unwrap();
        let mut reader = pipe.as_slice();
        assert_eq!(read_frame(&mut reader).unwrap(), Some(frame.clone()));
        assert_eq!(read_frame(&mut reader).unwrap(), Some(Vec::new()));
        assert_eq!(read_frame(&mut reader).unwrap(), None);
        let state = entry(&decode(&frame).unwrap(), "state").cloned().unwrap();
        assert_eq!(decode_array(entry(&state, "qpos").unwrap()).unwrap().values, vec![0.5]);
        let cut = &pipe[..frame.len()];
        assert!(read_frame(&mut &cut[..]).is_err());
    }

    #[test]
    fn half_floats_decode() {
        assert_eq!(half_to_f64(0x3c00), 1.0);
        assert_eq!(half_to_f64(0xc000), -2.0);
        assert_eq!(half_to_f64(0x3555), 0.333251953125);
    }
}
