//! A small reader and writer of the safetensors format (public spec:
//! <https://github.com/huggingface/safetensors>): an 8-byte little-endian header length `N`,
//! `N` bytes of JSON `{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__":
//! {string: string}}`, then the raw little-endian tensor bytes, offsets relative to the end of
//! the header.
//!
//! Only what a segmentation model needs: tensors are read as `f32` (F32, F64, F16 and BF16 are
//! converted), written as F32 with keys sorted and the header padded to 8 bytes, so the same
//! weights always give the same bytes.

use std::collections::BTreeMap;

/// One tensor: shape and values (C order, last axis fastest).
#[derive(Clone, Debug, PartialEq)]
pub struct TensorF32 {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

/// The content of a safetensors file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SafeTensors {
    /// Tensors by name.
    pub tensors: BTreeMap<String, TensorF32>,
    /// The `__metadata__` strings.
    pub metadata: BTreeMap<String, String>,
}

/// Largest header accepted (the spec's limit is 100 MB).
const MAX_HEADER: u64 = 100_000_000;

fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) & 1) as u32;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = if exp == 0 {
        if frac == 0 {
            sign << 31
        } else {
            // subnormal: normalise
            let mut e = 127 - 15 + 1;
            let mut f = frac;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            (sign << 31) | ((e as u32) << 23) | ((f & 0x3ff) << 13)
        }
    } else if exp == 31 {
        (sign << 31) | (0xff << 23) | (frac << 13)
    } else {
        (sign << 31) | ((exp + 127 - 15) << 23) | (frac << 13)
    };
    f32::from_bits(bits)
}

impl SafeTensors {
    /// Parses the bytes of a safetensors file. The error says what is wrong and where.
    pub fn parse(bytes: &[u8]) -> Result<SafeTensors, String> {
        if bytes.len() < 8 {
            return Err(format!("{} bytes: too short for a safetensors file (8-byte header length)", bytes.len()));
        }
        let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
        if n > MAX_HEADER || 8 + n > bytes.len() as u64 {
            return Err(format!(
                "header length {n} does not fit the file ({} bytes): not a safetensors file or truncated",
                bytes.len()
            ));
        }
        let header = &bytes[8..8 + n as usize];
        let data = &bytes[8 + n as usize..];
        let json: serde_json::Value =
            serde_json::from_slice(header).map_err(|e| format!("header is not valid JSON: {e}"))?;
        let obj = json.as_object().ok_or("header is not a JSON object")?;
        let mut out = SafeTensors::default();
        for (name, v) in obj {
            if name == "__metadata__" {
                if let Some(m) = v.as_object() {
                    for (k, s) in m {
                        out.metadata.insert(k.clone(), s.as_str().map(str::to_string).unwrap_or_else(|| s.to_string()));
                    }
                }
                continue;
            }
            let field = |f: &str| v.get(f).ok_or_else(|| format!("tensor {name:?}: header entry has no {f:?}"));
            let dtype = field("dtype")?.as_str().ok_or_else(|| format!("tensor {name:?}: dtype is not a string"))?;
            let shape: Vec<usize> = field("shape")?
                .as_array()
                .ok_or_else(|| format!("tensor {name:?}: shape is not an array"))?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<_>>()
                .ok_or_else(|| format!("tensor {name:?}: shape entries must be non-negative integers"))?;
            let offs = field("data_offsets")?
                .as_array()
                .filter(|a| a.len() == 2)
                .and_then(|a| Some([a[0].as_u64()? as usize, a[1].as_u64()? as usize]))
                .ok_or_else(|| format!("tensor {name:?}: data_offsets must be [begin, end]"))?;
            let count: usize = shape.iter().product();
            let size = match dtype {
                "F32" => 4,
                "F64" => 8,
                "F16" | "BF16" => 2,
                other => {
                    return Err(format!(
                        "tensor {name:?}: dtype {other} is not supported for weights (use F32, F64, F16 or BF16)"
                    ))
                }
            };
            if offs[0] > offs[1] || offs[1] > data.len() || offs[1] - offs[0] != count * size {
                return Err(format!(
                    "tensor {name:?}: data_offsets {offs:?} do not hold {count} {dtype} values within the {}-byte data section",
                    data.len()
                ));
            }
            let raw = &data[offs[0]..offs[1]];
            let values: Vec<f32> = match dtype {
                "F32" => raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect(),
                "F64" => raw.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32).collect(),
                "F16" => raw.chunks_exact(2).map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect(),
                _ => raw
                    .chunks_exact(2)
                    .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
                    .collect(),
            };
            out.tensors.insert(name.clone(), TensorF32 { shape, data: values });
        }
        Ok(out)
    }

    /// The bytes of the file: F32 tensors, keys sorted, header padded with spaces to a
    /// multiple of 8 bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut header = serde_json::Map::new();
        if !self.metadata.is_empty() {
            let m: serde_json::Map<String, serde_json::Value> =
                self.metadata.iter().map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone()))).collect();
            header.insert("__metadata__".into(), serde_json::Value::Object(m));
        }
        let mut offset = 0usize;
        for (name, t) in &self.tensors {
            let end = offset + 4 * t.data.len();
            header.insert(
                name.clone(),
                serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [offset, end]}),
            );
            offset = end;
        }
        let mut h = serde_json::to_vec(&serde_json::Value::Object(header)).expect("JSON of strings and numbers");
        while !h.len().is_multiple_of(8) {
            h.push(b' ');
        }
        let mut out = Vec::with_capacity(8 + h.len() + offset);
        out.extend_from_slice(&(h.len() as u64).to_le_bytes());
        out.extend_from_slice(&h);
        for t in self.tensors.values() {
            for v in &t.data {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_tensors_and_metadata() {
        let mut st = SafeTensors::default();
        st.tensors
            .insert("b.weight".into(), TensorF32 { shape: vec![2, 3], data: vec![1.0, -2.0, 3.5, 0.0, 1e-8, 7.0] });
        st.tensors.insert("a".into(), TensorF32 { shape: vec![1], data: vec![42.0] });
        st.metadata.insert("format".into(), "x".into());
        let bytes = st.to_bytes();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(n % 8, 0);
        assert_eq!(SafeTensors::parse(&bytes).unwrap(), st);
        assert_eq!(bytes, SafeTensors::parse(&bytes).unwrap().to_bytes(), "deterministic bytes");
    }

    #[test]
    fn half_precision_and_f64_convert() {
        // 1.0 (0x3c00), -2.0 (0xc000), 65504 (0x7bff), smallest subnormal 2^-24 (0x0001)
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        let header = br#"{"x":{"dtype":"BF16","shape":[2],"data_offsets":[0,4]},"y":{"dtype":"F64","shape":[1],"data_offsets":[4,12]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header);
        bytes.extend_from_slice(&0x3f80u16.to_le_bytes()); // bf16 1.0
        bytes.extend_from_slice(&0xc040u16.to_le_bytes()); // bf16 -3.0
        bytes.extend_from_slice(&0.25f64.to_le_bytes());
        let st = SafeTensors::parse(&bytes).unwrap();
        assert_eq!(st.tensors["x"].data, vec![1.0, -3.0]);
        assert_eq!(st.tensors["y"].data, vec![0.25]);
    }

    #[test]
    fn corrupt_files_give_messages() {
        assert!(SafeTensors::parse(b"abc").unwrap_err().contains("too short"));
        let mut bytes = 1000u64.to_le_bytes().to_vec();
        bytes.extend_from_slice(b"{}");
        assert!(SafeTensors::parse(&bytes).unwrap_err().contains("does not fit"));
        let header = br#"{"x":{"dtype":"F32","shape":[4],"data_offsets":[0,8]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header);
        bytes.extend_from_slice(&[0u8; 8]);
        let e = SafeTensors::parse(&bytes).unwrap_err();
        assert!(e.contains("\"x\"") && e.contains("data_offsets"), "{e}");
        let header = br#"{"x":{"dtype":"I64","shape":[1],"data_offsets":[0,8]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header);
        bytes.extend_from_slice(&[0u8; 8]);
        assert!(SafeTensors::parse(&bytes).unwrap_err().contains("I64"));
    }
}
