//! Typed numeric arrays as VTK files store them (binary in either byte order, or text),
//! with the small helpers both VTK readers share.

use crate::IoError;
use std::borrow::Cow;
use std::path::Path;

/// Refuses a file with nothing but white space in it.
pub(crate) fn check_nonempty(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    if bytes.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(IoError::parse(path, None, "the file is empty"));
    }
    Ok(())
}

/// 1-based line number of a byte offset.
pub(crate) fn line_of(bytes: &[u8], pos: usize) -> usize {
    1 + bytes[..pos.min(bytes.len())].iter().filter(|&&b| b == b'\n').count()
}

// ---------------------------------------------------------------------------------------
// Typed numeric arrays decoded from a file.
// ---------------------------------------------------------------------------------------

/// VTK scalar types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl DType {
    pub(crate) fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 => 1,
            DType::I16 | DType::U16 => 2,
            DType::I32 | DType::U32 | DType::F32 => 4,
            DType::I64 | DType::U64 | DType::F64 => 8,
        }
    }
    pub(crate) fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64)
    }
    pub(crate) fn from_xml(s: &str) -> Option<DType> {
        Some(match s {
            "Int8" | "Char" => DType::I8,
            "UInt8" | "UChar" => DType::U8,
            "Int16" => DType::I16,
            "UInt16" => DType::U16,
            "Int32" => DType::I32,
            "UInt32" => DType::U32,
            "Int64" => DType::I64,
            "UInt64" => DType::U64,
            "Float32" => DType::F32,
            "Float64" => DType::F64,
            _ => return None,
        })
    }
}

/// Values of one array: binary bytes in the file's byte order, or parsed text.
pub(crate) enum Values<'a> {
    Bin { ty: DType, big_endian: bool, bytes: Cow<'a, [u8]> },
    F64(Vec<f64>),
    I64(Vec<i64>),
}

macro_rules! each_value {
    ($bytes:expr, $big:expr, $t:ty, $f:expr) => {{
        const N: usize = std::mem::size_of::<$t>();
        let mut f = $f;
        for (k, c) in $bytes.chunks_exact(N).enumerate() {
            let a: [u8; N] = c.try_into().unwrap();
            let v = if $big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) };
            f(k, v)?;
        }
    }};
}

impl Values<'_> {
    /// Number of scalar values.
    pub(crate) fn len(&self) -> usize {
        match self {
            Values::Bin { ty, bytes, .. } => bytes.len() / ty.size(),
            Values::F64(v) => v.len(),
            Values::I64(v) => v.len(),
        }
    }

    /// All values as f64.
    pub(crate) fn to_f64(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.len());
        let r: Result<(), ()> = (|| {
            match self {
                Values::F64(v) => out.extend_from_slice(v),
                Values::I64(v) => out.extend(v.iter().map(|&x| x as f64)),
                Values::Bin { ty, big_endian, bytes } => {
                    let big = *big_endian;
                    let mut push = |_: usize, x: f64| -> Result<(), ()> {
                        out.push(x);
                        Ok(())
                    };
                    match ty {
                        DType::F64 => each_value!(bytes, big, f64, |k, v: f64| push(k, v)),
                        DType::F32 => each_value!(bytes, big, f32, |k, v: f32| push(k, v as f64)),
                        DType::I8 => each_value!(bytes, big, i8, |k, v: i8| push(k, v as f64)),
                        DType::U8 => each_value!(bytes, big, u8, |k, v: u8| push(k, v as f64)),
                        DType::I16 => each_value!(bytes, big, i16, |k, v: i16| push(k, v as f64)),
                        DType::U16 => each_value!(bytes, big, u16, |k, v: u16| push(k, v as f64)),
                        DType::I32 => each_value!(bytes, big, i32, |k, v: i32| push(k, v as f64)),
                        DType::U32 => each_value!(bytes, big, u32, |k, v: u32| push(k, v as f64)),
                        DType::I64 => each_value!(bytes, big, i64, |k, v: i64| push(k, v as f64)),
                        DType::U64 => each_value!(bytes, big, u64, |k, v: u64| push(k, v as f64)),
                    }
                }
            }
            Ok(())
        })();
        debug_assert!(r.is_ok());
        out
    }

    /// Maps every value, as an integer, through `f`. A float that is not an integer, or an
    /// unsigned value above `i64::MAX`, is an error naming its position.
    pub(crate) fn map_i64<T, E>(
        &self,
        bad: impl Fn(String) -> E,
        mut f: impl FnMut(usize, i64) -> Result<T, E>,
    ) -> Result<Vec<T>, E> {
        let mut out = Vec::with_capacity(self.len());
        let mut put = |k: usize, v: i64| -> Result<(), E> {
            out.push(f(k, v)?);
            Ok(())
        };
        let from_f = |k: usize, x: f64| -> Result<i64, E> {
            if x.fract() == 0.0 && x.abs() < 9.0e18 {
                Ok(x as i64)
            } else {
                Err(bad(format!("value {k} ({x}) is not an integer")))
            }
        };
        let from_u = |k: usize, x: u64| -> Result<i64, E> {
            i64::try_from(x).map_err(|_| bad(format!("value {k} ({x}) is too large")))
        };
        match self {
            Values::I64(v) => {
                for (k, &x) in v.iter().enumerate() {
                    put(k, x)?;
                }
            }
            Values::F64(v) => {
                for (k, &x) in v.iter().enumerate() {
                    put(k, from_f(k, x)?)?;
                }
            }
            Values::Bin { ty, big_endian, bytes } => {
                let big = *big_endian;
                match ty {
                    DType::I8 => each_value!(bytes, big, i8, |k, v: i8| put(k, v as i64)),
                    DType::U8 => each_value!(bytes, big, u8, |k, v: u8| put(k, v as i64)),
                    DType::I16 => each_value!(bytes, big, i16, |k, v: i16| put(k, v as i64)),
                    DType::U16 => each_value!(bytes, big, u16, |k, v: u16| put(k, v as i64)),
                    DType::I32 => each_value!(bytes, big, i32, |k, v: i32| put(k, v as i64)),
                    DType::U32 => each_value!(bytes, big, u32, |k, v: u32| put(k, v as i64)),
                    DType::I64 => each_value!(bytes, big, i64, |k, v: i64| put(k, v)),
                    DType::U64 => each_value!(bytes, big, u64, |k, v: u64| put(k, from_u(k, v)?)),
                    DType::F32 => each_value!(bytes, big, f32, |k, v: f32| put(k, from_f(k, v as f64)?)),
                    DType::F64 => each_value!(bytes, big, f64, |k, v: f64| put(k, from_f(k, v)?)),
                }
            }
        }
        Ok(out)
    }
}

/// Parses whitespace-separated numbers of type `ty`; `what` names the array in messages.
pub(crate) fn parse_ascii_values(text: &[u8], ty: DType, expect: Option<usize>) -> Result<Values<'static>, String> {
    let cap = expect.unwrap_or(0).min(text.len() / 2 + 1);
    let tokens = text.split(|c| c.is_ascii_whitespace()).filter(|t| !t.is_empty());
    if ty.is_float() {
        let mut v = Vec::with_capacity(cap);
        for (k, t) in tokens.enumerate() {
            let s = std::str::from_utf8(t).map_err(|_| format!("value {k} is not a number"))?;
            v.push(s.parse::<f64>().map_err(|_| format!("value {k} ({s:?}) is not a number"))?);
        }
        Ok(Values::F64(v))
    } else {
        let mut v = Vec::with_capacity(cap);
        for (k, t) in tokens.enumerate() {
            let x = match std::str::from_utf8(t).ok().and_then(|s| s.parse::<i64>().ok()) {
                Some(x) => x,
                None => return Err(format!("value {k} ({:?}) is not an integer", String::from_utf8_lossy(t))),
            };
            v.push(x);
        }
        Ok(Values::I64(v))
    }
}
